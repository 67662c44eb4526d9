"""Reports of an evaluation: the Markdown tables, the JSON (schema in ``eval.metrics``), the plots and
TensorBoard events."""

from __future__ import annotations

import re
from pathlib import Path

import cv2

from distillpose_jax.infra import atomic
from distillpose_jax.infra.events import summary_writer
from distillpose_jax.data.sevenscenes import SCENES, Scene
from distillpose_jax.eval.metrics import RowResult
from distillpose_jax.eval.plots import plot_cdfs, plot_head_scatter, plot_rejection, plot_trajectories, trajectory_rows
from distillpose_jax.eval.tables import markdown_tables
from distillpose_jax.inference.confidence import MIN_CALIBRATION, calibration_note


def is_seven_scenes(scenes: dict[str, Scene]) -> bool:
    """7-Scenes' own scenes in its own layout (a capture imported as 'office' has its intrinsics.json and is not)."""
    return bool(scenes) and set(scenes) <= set(SCENES) and all(sc.seven_scenes_layout for sc in scenes.values())


def scene_units(scenes: dict[str, Scene]) -> str:
    """"m" where every scene's poses are in metres, else "units"."""
    return "m" if all(sc.units == "m" for sc in scenes.values()) else "units"


def row_tag(name: str) -> str:
    """A row's TensorBoard tag prefix: 'L1 (PL+PA+H)' -> 'L1_PL_PA_H' (tags allow only word characters, - . /)."""
    return re.sub(r"[^\w.-]+", "_", name).strip("_")


def write_tensorboard(rows: list[RowResult], tb_dir: str | Path, plot_dir: str | Path | None = None, step: int = 0) -> None:
    """Every row's averaged medians, threshold fractions and head gain as scalars (tags ``row_tag(name)/...``),
    and the plots as images (``plots/<file stem>``)."""
    with summary_writer(str(tb_dir)) as w:
        for r in rows:
            a, tag = r.average(), row_tag(r.name)
            for part in ("retrieval", "regression"):
                w.add_scalar(f"{tag}/{part}_t_median_m", a[part]["t_median_m"], step)
                w.add_scalar(f"{tag}/{part}_r_median_deg", a[part]["r_median_deg"], step)
            for k, v in a["thresholds"].items():
                w.add_scalar(f"{tag}/within_{k}", v, step)
            for k, v in a["head_gain"].items():
                w.add_scalar(f"{tag}/head_gain/{k}", v, step)
        for png in sorted(Path(plot_dir).glob("*.png")) if plot_dir else []:
            img = cv2.imread(str(png), cv2.IMREAD_COLOR)
            w.add_image(f"plots/{png.stem}", img[..., ::-1].copy(), step, dataformats="HWC")


PLOTS = "evaluate --plots"  # the command a plots folder's mark names
PLOT_FILES = re.compile(r"^(error_cdf|head_scatter|error_vs_rejection|trajectory_.+)\.png$")


def report_file(name: str) -> bool:
    """Whether a file name is one a report writes into its plots folder (``PLOT_FILES``)."""
    return bool(PLOT_FILES.match(name))


def check_plot_folder(plot_dir: str) -> Path:
    """The plots' folder where a report may replace it (``atomic.check_output_folder``: a previous report's, or
    a folder of only its PNGs), else one line naming it; the command checks it before evaluating."""
    return atomic.check_output_folder(Path(plot_dir), PLOTS, owned=report_file)


def write_report(rows: list[RowResult], scenes: dict[str, Scene], root: str, json_path: str | None = None,
                 plot_dir: str | None = None, tb_dir: str | None = None, sources: dict | None = None) -> str:
    """The Markdown tables (returned; the paper's averages beside ours on 7-Scenes), and with the paths given,
    the JSON (with ``sources``, what the rows came from: ``eval.rows.evaluation_sources``), the plots and
    TensorBoard events."""
    md = markdown_tables(rows, with_paper=is_seven_scenes(scenes), units=scene_units(scenes))
    small = [f"{name} ({len(sc.train)})" for name, sc in scenes.items() if calibration_note(len(sc.train))]
    if small:
        md += (f"\nThe confidence of {', '.join(small)} is calibrated on fewer than {MIN_CALIBRATION} database frames: "
               "its ranking still holds, its values say little.\n")
    # The JSON and the plots are one report, all or nothing: the plots are drawn in a folder beside --plots, and
    # the JSON's commit and the folder's rename happen together (``atomic.whole_folder``'s ``commit_with``).
    def write_json():
        doc = {"dataset": str(root), "scenes": list(rows[0].scenes) if rows else [], "rows": [r.to_json() for r in rows]}
        if sources is not None:
            doc["sources"] = sources
        atomic.write_json(json_path, doc, indent=1)

    if plot_dir:
        with atomic.whole_folder(Path(plot_dir), PLOTS, owned=report_file,
                                 commit_with=write_json if json_path else None) as partial:
            plot_cdfs(rows, partial / "error_cdf.png", scene_units(scenes))
            plot_head_scatter(rows, partial / "head_scatter.png")
            plot_rejection(rows, partial / "error_vs_rejection.png")
            plot_trajectories(trajectory_rows(rows), scenes, partial)
    elif json_path:
        write_json()
    if tb_dir:
        write_tensorboard(rows, tb_dir, plot_dir)
    return md
