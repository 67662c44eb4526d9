"""The auxiliary losses of fine-tuning, in one registry: name -> head, partner pairs, loss.

The paper fine-tunes L_PL on the (anchor, easy) pair plus one auxiliary loss on
the CamNet partners it names (partner columns: 0 easy, 1 medium, 2 hard):

| name | head (outputs) | partners | loss |
| --- | --- | --- | --- |
| PA  | predicted angular distance (1) | easy, medium | || alpha_hat - alpha ||_1 |
| PF  | predicted frustum distances (2) | easy, medium, hard | || d1_hat - d1 ||_1 + || d2_hat - d2 ||_1 |
| EA  | - | easy, medium | || alpha - ||phi(a) - phi(b)||_2 ||_1 |
| EF  | - | easy, medium, hard | || d1 - ||phi(a) - phi(b)|| ||_1 + || d2 - ... ||_1 |
| ATL | - | easy (pos), medium (neg) | [m + ||phi(a) - phi(e)|| - ||phi(a) - phi(m)||]_+ |
| FTL | - | easy (pos), hard (neg) | [m + ||phi(a) - phi(e)|| - ||phi(a) - phi(h)||]_+ |

Over several partners the loss is the mean of the per-pair losses. The model
(``DistilledModel``), the fine-tuning step, the config validation and the
command line all read this table.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

from distillpose_jax import losses


@dataclasses.dataclass(frozen=True)
class AuxLoss:
    name: str
    head_outputs: int  # 0: no head (the loss acts on the descriptors); 1: angle; 2: bilateral frustum distances
    partners: tuple[int, ...]  # CamNet partner columns the loss uses
    loss: Callable  # (f_anchor, f_partners (B, 3, D), preds [per partner] | None, batch, margin, mask) -> scalar
    description: str


def _mean(xs):
    return sum(xs) / len(xs)


def _pa(fa, fp, preds, batch, margin, mask, cols):
    return _mean([losses.predicted_angle_loss(p[:, 0], batch["alpha"][:, j], mask) for p, j in zip(preds, cols)])


def _pf(fa, fp, preds, batch, margin, mask, cols):
    return _mean([losses.predicted_frustum_loss(p, batch["d1"][:, j], batch["d2"][:, j], mask) for p, j in zip(preds, cols)])


def _ea(fa, fp, preds, batch, margin, mask, cols):
    return _mean([losses.enforced_angle_loss(fa, fp[:, j], batch["alpha"][:, j], mask) for j in cols])


def _ef(fa, fp, preds, batch, margin, mask, cols):
    return _mean([losses.enforced_frustum_loss(fa, fp[:, j], batch["d1"][:, j], batch["d2"][:, j], mask) for j in cols])


def _triplet(fa, fp, preds, batch, margin, mask, cols):
    pos, neg = cols
    return losses.triplet_loss(fa, fp[:, pos], fp[:, neg], margin, mask)


AUX_LOSSES: dict[str, AuxLoss] = {a.name: a for a in (
    AuxLoss("PA", 1, (0, 1), _pa, "predicted angular distance"),
    AuxLoss("PF", 2, (0, 1, 2), _pf, "predicted bilateral frustum distances"),
    AuxLoss("EA", 0, (0, 1), _ea, "enforced angular distance on the descriptors"),
    AuxLoss("EF", 0, (0, 1, 2), _ef, "enforced frustum distances on the descriptors"),
    AuxLoss("ATL", 0, (0, 1), _triplet, "angle-based triplet (easy positive, medium negative)"),
    AuxLoss("FTL", 0, (0, 2), _triplet, "frustum-based triplet (easy positive, hard negative)"),
)}
AUX_NAMES = tuple(AUX_LOSSES)


def get(name: str) -> AuxLoss:
    """The registry entry of ``name``; a ValueError names the valid choices."""
    if name not in AUX_LOSSES:
        raise ValueError(f"unknown auxiliary loss {name!r}; choose one of {', '.join(AUX_NAMES)}")
    return AUX_LOSSES[name]


def aux_loss(name: str, f_anchor, f_partners, preds, batch, margin: float, mask):
    """The registered loss ``name`` on a batch of quadruplet descriptors (and head predictions, if any)."""
    spec = get(name)
    return spec.loss(f_anchor, f_partners, preds, batch, margin, mask, spec.partners)
