"""The paper's two tables (and the threshold table) in Markdown, with the paper's averages beside ours."""

from __future__ import annotations

from typing import TYPE_CHECKING

from distillpose_jax.eval.paper import paper_value

THRESHOLDS = {"5cm_5deg": (0.05, 5.0), "10cm_10deg": (0.10, 10.0), "25cm_10deg": (0.25, 10.0)}

if TYPE_CHECKING:  # the row type lives in evaluate, which imports this module
    from distillpose_jax.eval.evaluate import RowResult


def _cell(v: dict) -> str:
    return f"{v['t_median_m']:.2f}m, {v['r_median_deg']:.2f}°"


def markdown_tables(rows: list[RowResult], with_paper: bool) -> str:
    scenes = list(rows[0].scenes) if rows else []
    out = []
    for part, title in (("retrieval", "Information Retrieval Median Localization Error"),
                        ("regression", "Pose Regression Median Localization Error")):
        header = ["Row"] + scenes + ["Average"] + (["Paper average"] if with_paper else [])
        out.append(f"**{title}**\n")
        out.append("| " + " | ".join(header) + " |")
        out.append("|" + "---|" * len(header))
        for r in rows:
            cells = [r.name] + [_cell(r.scenes[s][part]) for s in scenes] + [_cell(r.average()[part])]
            if with_paper:
                pv = paper_value(part, r.name.replace("NN-Net (ours)", "NN-Net"), "average")
                cells.append(f"{pv[0]:.2f}m, {pv[1]:.2f}°" if pv else "-")
            out.append("| " + " | ".join(cells) + " |")
        out.append("")
    th = ["Row"] + [k.replace("_", " / ") for k in THRESHOLDS]
    out.append("**Pose regression: fraction of queries within thresholds (mean over scenes)**\n")
    out.append("| " + " | ".join(th) + " |")
    out.append("|" + "---|" * len(th))
    for r in rows:
        a = r.average()["thresholds"]
        out.append("| " + " | ".join([r.name] + [f"{100 * a[k]:.1f}%" for k in THRESHOLDS]) + " |")
    out.append("")
    out.append("**Head gain: what the relative-pose head does to the retrieved neighbour's pose (mean over scenes)**\n")
    out.append("| Row | better (t/0.1 m + r/10°) | t better | r better | median Δt | median Δr |")
    out.append("|---|---|---|---|---|---|")
    for r in rows:
        g = r.average()["head_gain"]
        out.append(f"| {r.name} | {100 * g['better_fraction']:.0f}% | {100 * g['t_better_fraction']:.0f}% | "
                   f"{100 * g['r_better_fraction']:.0f}% | {g['median_delta_t_m']:+.3f} m | {g['median_delta_r_deg']:+.2f}° |")
    ranked = [r for r in rows if "confidence" in r.average()]
    if ranked:
        out.append("")
        out.append("**Confidence: median error of the 80 % most confident queries against all (mean over scenes)**\n")
        out.append("| Row | 80 % most confident | all |")
        out.append("|---|---|---|")
        for r in ranked:
            c = r.average()["confidence"]
            out.append(f"| {r.name} | {c['t_median_m']:.3f} m, {c['r_median_deg']:.2f}° | "
                       f"{c['t_median_all_m']:.3f} m, {c['r_median_all_deg']:.2f}° |")
    return "\n".join(out) + "\n"
