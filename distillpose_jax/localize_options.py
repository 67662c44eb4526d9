"""How a query is localized beyond the paper's default: the method and the extra variants, checked in one place.

``localize``, ``Localizer``, ``bin/localize``, ``bin/evaluate`` and the config's ``localize`` group all take these
(the config holds the values of its extra rows). Each checks them with ``LocalizeOptions.check``, naming the
values as its user wrote them (``head_step``, ``--head-step``, ``localize.head_step``). The PnP path's own
settings (``pnp.solve.PnPSettings``) ride along as ``pnp``. One object from where a user gives the
values to where they are used: the commands, the evaluation's rows and the study build a ``LocalizeOptions``
and hand it on (``Localizer(model, db)(query, options)``, ``eval.evaluate.evaluate_model``); only the notebook
API (``localize``, ``localize_batch``, ``localize_ensemble``) takes the values as keywords and builds it. No
package imports but the errors, so the config can check too.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import typing

from distillpose_jax.infra.errors import LocalizeError

if typing.TYPE_CHECKING:
    from distillpose_jax.pnp.settings import PnPSettings

FIELDS = ("method", "head_step", "gate", "top_k", "refine", "pnp")
API_NAMES = {k: k for k in FIELDS} | {"pnp": "refine_settings"}
FLAG_NAMES = {k: "--" + k.replace("_", "-") for k in FIELDS} | {"pnp": "--pnp-*"}
CONFIG_NAMES = {k: f"localize.{k}" for k in FIELDS}
METHODS = ("distillpose", "nnnet")
REFINES = (None, "pnp")


@dataclasses.dataclass(frozen=True)
class LocalizeOptions:
    """``method``: 'distillpose' (the paper's: one neighbour, its head) or 'nnnet' (NN-Net's 5 neighbours and
    pose filtering); the extra variants of 'distillpose', not the paper's method: ``head_step`` in [0, 1] applies
    that fraction of the head's relative pose, ``gate`` in [0, 1] keeps the neighbour's pose where the confidence
    is below it, ``top_k`` >= 1 averages the poses the head gives from the k nearest frames, ``refine='pnp'``
    localizes by PnP on the database's 3-D points, with the PnP settings ``pnp`` (``pnp.solve.PnPSettings``;
    None: their defaults)."""

    method: str = "distillpose"
    head_step: float = 1.0
    gate: float | None = None
    top_k: int = 1
    refine: str | None = None
    pnp: "PnPSettings | None" = None

    def check(self, names: dict[str, str] = API_NAMES, error: type[Exception] = LocalizeError) -> "LocalizeOptions":
        """These options, or ``error`` naming the first bad value by ``names``; ``head_step`` and ``gate`` as floats."""
        if self.method not in METHODS:
            raise error(f"{names['method']} must be 'distillpose' or 'nnnet', got {self.method!r}")
        if self.refine not in REFINES:
            raise error(f"{names['refine']} must be None or 'pnp', got {self.refine!r}")
        for name in ("head_step", "gate"):
            v = getattr(self, name)
            if name == "gate" and v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not (math.isfinite(v) and 0.0 <= v <= 1.0):
                shown = v if isinstance(v, numbers.Real) else repr(v)  # '0.5', a string, is not a number
                raise error(f"{names[name]} must be in [0, 1]{' (a confidence)' if name == 'gate' else ''}, got {shown}")
        v = self.top_k
        if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
            raise error(f"{names['top_k']} must be an integer >= 1, got {v!r}")
        if self.method == "nnnet" and self.variants():
            raise error(f"{names['head_step']}, {names['gate']}, {names['top_k']} and {names['refine']} are variants of "
                        f"{names['method']} 'distillpose', not of NN-Net's filtering")
        return dataclasses.replace(self, head_step=float(self.head_step), top_k=int(self.top_k),
                                   gate=None if self.gate is None else float(self.gate),
                                   pnp=None if self.pnp is None else self.pnp.check())

    def variants(self) -> list[str]:
        """The extra variants these options ask for (none: the paper's method)."""
        return [name for name, on in (("head_step", self.head_step != 1.0), ("gate", self.gate is not None),
                                      ("top_k", self.top_k != 1), ("refine", bool(self.refine))) if on]

    def settings_text(self) -> list[str]:
        """'head_step=0.5', 'refine=pnp', ...: the values other than the paper's, as an evaluation's row labels
        (and its results' sources) record them."""
        return [f"{k}={getattr(self, k)}" for k in self.variants()] + ([] if self.pnp is None else [f"refine_settings={self.pnp!r}"])


# The extra variants' command-line flags, declared once: (field, flag, argparse keywords, what it does, its row's name).
VARIANT_FLAGS = (
    ("head_step", "--head-step", {"type": float, "metavar": "S"},
     "applies fraction S in [0, 1] of the head's relative pose (0.5: half the step; not the paper's method)", "half step"),
    ("gate", "--gate", {"type": float, "metavar": "C"},
     "keeps the neighbour's pose where the confidence is below C in [0, 1] (not the paper's method)", "gated"),
    ("top_k", "--top-k", {"type": int, "metavar": "K"},
     "applies the head to the K nearest database frames and averages the K poses (not the paper's method)",
     "top-K fusion"),
    ("refine", "--refine", {"choices": ["pnp"]},
     "PnP on the database's 3-D points (depth, or triangulated where the frames have none): ORB matches against the "
     "frames its bag of words retrieves, then against those nearest that pose; the head's pose where under the "
     "minimum inliers (a change of method, not the paper's)", "PnP on database depth"),
)


def add_variant_flags(ap, extra_rows: bool = False) -> None:
    """``--head-step``, ``--gate``, ``--top-k`` and ``--refine`` on the parser ``ap``: for ``bin/localize`` the
    variant to localize with (defaults: the paper's method), for ``bin/evaluate`` (``extra_rows``) each an extra
    row per --finetune workdir (default: none)."""
    defaults = LocalizeOptions()
    for field, flag, kw, what, row in VARIANT_FLAGS:
        if extra_rows:
            ap.add_argument(flag, default=None, help=f"extra row per --finetune workdir, '<row>, {row}': {what}", **kw)
        else:
            default = getattr(defaults, field)
            ap.add_argument(flag, default=default, help=what + ("" if default is None else f"; default {default}"), **kw)
