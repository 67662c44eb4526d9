"""The paper's two tables (and the threshold table) in Markdown, with the paper's averages beside ours."""

from __future__ import annotations

from distillpose_jax import row_names
from distillpose_jax.eval.metrics import THRESHOLDS, RowResult
from distillpose_jax.eval.paper import paper_value


def _cell(v: dict, units: str = "m") -> str:
    """'0.18m, 8.79°' (the paper's two decimals in metres); in a capture's own units three significant digits, so
    that a PnP row of 0.0105 units is not '0.01 units'."""
    t = v["t_median_m"]
    return (f"{t:.2f}m" if units == "m" else f"{t:.3g} {units}") + f", {v['r_median_deg']:.2f}°"


def _table(title: str, header: list[str], rows: list[list[str]]) -> list[str]:
    """A bold title and a Markdown table."""
    return [f"**{title}**\n", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + \
        ["| " + " | ".join(cells) + " |" for cells in rows]


def markdown_tables(rows: list[RowResult], with_paper: bool, units: str = "m") -> str:
    """``units``: the poses' unit, "m" or "units" (a capture of unknown scale: translations in its own units, the
    centimetre thresholds then in those units too, and said so)."""
    scenes = list(rows[0].scenes) if rows else []
    out = [] if units == "m" else ["Translations are in the capture's own units (its scale is unknown), not metres; "
                                   "so are the thresholds' 'cm'.\n"]
    for part, title in (("retrieval", "Information Retrieval Median Localization Error"),
                        ("regression", "Pose Regression Median Localization Error")):
        header = ["Row"] + scenes + ["Average"] + (["Paper average"] if with_paper else [])
        out.append(f"**{title}**\n")
        out.append("| " + " | ".join(header) + " |")
        out.append("|" + "---|" * len(header))
        for r in rows:
            cells = [r.name] + [_cell(r.scenes[s][part], units) for s in scenes] + [_cell(r.average()[part], units)]
            if with_paper:
                pv = paper_value(part, row_names.paper_row(r.name), "average")
                cells.append(f"{pv[0]:.2f}m, {pv[1]:.2f}°" if pv else "-")
            out.append("| " + " | ".join(cells) + " |")
        out.append("")
    out += _table("Pose regression: fraction of queries within thresholds (mean over scenes)",
                  ["Row"] + [k.replace("_", " / ") for k in THRESHOLDS],
                  [[r.name] + [f"{100 * r.average()['thresholds'][k]:.1f}%" for k in THRESHOLDS] for r in rows])
    out.append("")

    def gain(r):
        g = r.average()["head_gain"]
        return [r.name, f"{100 * g['better_fraction']:.0f}%", f"{100 * g['t_better_fraction']:.0f}%",
                f"{100 * g['r_better_fraction']:.0f}%", f"{g['median_delta_t_m']:+.3f} {units}", f"{g['median_delta_r_deg']:+.2f}°"]

    out += _table("Head gain: what the relative-pose head does to the retrieved neighbour's pose (mean over scenes)",
                  ["Row", "better (t/0.1 m + r/10°)", "t better", "r better", "median Δt", "median Δr"], [gain(r) for r in rows])

    def ranking(r):
        c = r.average()["confidence"]
        return [r.name, f"{c['t_median_m']:.3f} {units}, {c['r_median_deg']:.2f}°",
                f"{c['t_median_all_m']:.3f} {units}, {c['r_median_all_deg']:.2f}°"]

    ranked = [r for r in rows if "confidence" in r.average()]
    if ranked:
        out.append("")
        out += _table("Confidence: median error of the 80 % most confident queries against all (mean over scenes)",
                      ["Row", "80 % most confident", "all"], [ranking(r) for r in ranked])
    return "\n".join(out) + "\n"
