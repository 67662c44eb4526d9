"""An interactive 3-D view of a database and its localized photos, as one self-contained HTML file.

Plotly (the ``viz`` extra) draws the database's cameras with their viewing directions, a sample of its 3-D points,
and every localized photo with a line to the frame it retrieved; the plotly.js library is written into the file,
so it opens in a browser without network access. ``bin/localize --pictures DIR`` writes ``DIR/scene.html`` with it
where plotly is installed, and says how to get it where it is not.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from distillpose_jax import poses
from distillpose_jax.infra import atomic

POINTS = 20_000  # the 3-D points drawn at most (a fixed sample): a browser stays responsive


def available() -> bool:
    try:
        import plotly  # noqa: F401
    except ImportError:
        return False
    return True


def scene_html(path: Path, db_t: np.ndarray, db_q: np.ndarray, points: np.ndarray | None, localized, units: str,
               title: str) -> Path:
    """``localized``: (name, t, q, retrieved index, state) per photo. Returns ``path``, written whole."""
    import plotly.graph_objects as go

    db_t, db_q = np.asarray(db_t, np.float64), np.asarray(db_q, np.float64)
    spread = float(np.ptp(db_t, axis=0).max()) or 1.0
    arrow = 0.05 * spread
    unit = "m" if units == "m" else "capture units"
    traces = []
    if points is not None and len(points):
        pick = np.random.default_rng(0).choice(len(points), min(POINTS, len(points)), replace=False)
        p = np.asarray(points, np.float64)[np.sort(pick)]
        traces.append(go.Scatter3d(x=p[:, 0], y=p[:, 1], z=p[:, 2], mode="markers", name="3-D points (a sample)",
                                   marker={"size": 1, "color": "rgb(180,180,180)"}, hoverinfo="skip"))
    traces.append(go.Scatter3d(x=db_t[:, 0], y=db_t[:, 1], z=db_t[:, 2], mode="markers", name="database cameras",
                               marker={"size": 2, "color": "rgb(90,90,90)"}))
    traces.append(_directions(db_t, db_q, arrow, "database viewing directions", "rgb(120,120,120)"))
    if localized:
        t = np.array([x[1] for x in localized], np.float64)
        q = np.array([x[2] for x in localized], np.float64)
        text = [f"{name}: {state}" for name, _, _, _, state in localized]
        traces.append(go.Scatter3d(x=t[:, 0], y=t[:, 1], z=t[:, 2], mode="markers", name="localized photos",
                                   text=text, hoverinfo="text", marker={"size": 5, "color": "rgb(214,39,40)"}))
        traces.append(_directions(t, q, 2 * arrow, "their viewing directions", "rgb(214,39,40)"))
        link = np.full((3 * len(t), 3), np.nan)
        link[0::3], link[1::3] = t, db_t[[x[3] for x in localized]]
        traces.append(go.Scatter3d(x=link[:, 0], y=link[:, 1], z=link[:, 2], mode="lines", name="to the retrieved frame",
                                   line={"color": "rgb(31,119,180)", "width": 2}, hoverinfo="skip"))
    fig = go.Figure(traces)
    fig.update_layout(title=title, scene={"aspectmode": "data", "xaxis_title": f"x ({unit})",
                                          "yaxis_title": f"y ({unit})", "zaxis_title": f"z ({unit})"},
                      legend={"itemsizing": "constant"}, margin={"l": 0, "r": 0, "t": 40, "b": 0})
    return atomic.write_text(path, fig.to_html(include_plotlyjs=True, full_html=True))


def _directions(t: np.ndarray, q: np.ndarray, length: float, name: str, color: str):
    """Each camera's optical axis (its z) as a short line, one trace for all (segments split by gaps)."""
    import plotly.graph_objects as go

    seg = np.full((3 * len(t), 3), np.nan)
    seg[0::3] = t
    seg[1::3] = t + length * np.stack([poses.rotation_of_quaternion(qq)[:, 2] for qq in q]) if len(t) else t
    return go.Scatter3d(x=seg[:, 0], y=seg[:, 1], z=seg[:, 2], mode="lines", name=name, hoverinfo="skip",
                        line={"color": color, "width": 2})
