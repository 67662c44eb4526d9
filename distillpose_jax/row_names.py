"""The names of the evaluation's rows, in one place: the paper's rows, this project's extra rows and the floor.

A row's name is what the tables, the JSON report, the plots and TensorBoard tags show, and how a row of ours
meets the paper's (``paper_row``). The paper's names are its Table 1's ('NN-Net', 'L4 (PL)' .. 'L1 (PL)',
'L1 (PL+PA+H)', ...); ours that are not the paper's method say so: '(ours)', '(floor)', ', half step', ', PnP on
database depth'. No package imports: training (a workdir's run name), inference (a model's name) and evaluation
all name rows here.
"""

from __future__ import annotations

NNNET = "NN-Net (ours)"  # our NN-Net baseline; the paper's table calls its own 'NN-Net'
PAPER_NNNET = "NN-Net"
THUMBNAIL = "Thumbnail (floor)"  # a 32x24 thumbnail's nearest database frame: the floor every row must beat
DISTILLED = "L1 (distilled)"  # stage 1 distilled, before fine-tuning
PL_FINETUNED = "L1 (PL, fine-tuned)"  # plain PL fine-tuning; the paper's 'L1 (PL)' is the pretrained first head

# What a PnP row's 3-D points are (``GeometryIndex.point_kind`` and the scenes' files say which)
DEPTH_POINTS = "database depth"
TRIANGULATED_POINTS = "triangulated points"
MIXED_POINTS = "depth and triangulated points"


def pretrained(layer: int) -> str:
    """The pretrained layerwise model's head ``layer``: 'L4 (PL)' .. 'L1 (PL)' (the paper's rows)."""
    return f"L{layer} (PL)"


def finetuned(variant: str | None) -> str:
    """A fine-tuned run: 'L1 (PL+PA+H)' for the variant 'PL+PA+H'; None (no auxiliary loss) is ``PL_FINETUNED``."""
    return PL_FINETUNED if variant is None else f"L1 ({variant})"


def points(depth: bool, triangulated: bool) -> str:
    """The PnP row's points: ``DEPTH_POINTS``, ``TRIANGULATED_POINTS`` or, with both, ``MIXED_POINTS``."""
    return MIXED_POINTS if depth and triangulated else DEPTH_POINTS if depth else TRIANGULATED_POINTS


def variant(name: str, head_step: float = 1.0, gate: float | None = None, top_k: int = 1,
            pnp_points: str | None = None, pnp_notes: tuple[str, ...] = ()) -> str:
    """A row's extra variant: 'L1 (PL+PA+H)' -> 'L1 (PL+PA+H), top-10 fusion' / ', half step' / ', step 0.3' /
    ', gated' / ', PnP on database depth' (``pnp_points``; ``pnp_notes``, the PnP settings other than the
    default, follow in brackets)."""
    parts = [name]
    if top_k != 1:
        parts.append(f"top-{top_k} fusion")
    if head_step != 1.0:
        parts.append("half step" if head_step == 0.5 else f"step {head_step:g}")
    if gate is not None:
        parts.append("gated")
    if pnp_points is not None:
        parts.append(f"PnP on {pnp_points}" + (f" ({', '.join(pnp_notes)})" if pnp_notes else ""))
    return ", ".join(parts)


def ensemble(names: list[str]) -> str:
    """'L1 (PL+PA+H), ensemble of 3' for three members of one name; 'ensemble of 2: L1 (PL), L1 (PL+PA+H)'."""
    distinct = list(dict.fromkeys(names))
    return (f"{distinct[0]}, ensemble of {len(names)}" if len(distinct) == 1
            else f"ensemble of {len(names)}: {', '.join(distinct)}")


def paper_row(name: str) -> str:
    """The paper's name for one of our rows (its table's key); rows the paper has not keep their own name."""
    return PAPER_NNNET if name == NNNET else name
