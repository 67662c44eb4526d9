"""The interactive 3-D view (``eval.scene3d``): one self-contained HTML file, opened and read back."""

import base64
import json
import re

import numpy as np
import pytest

from distillpose_jax.eval import scene3d

pytest.importorskip("plotly", reason="plotly is in the test and viz extras")


def _figure(html: str) -> tuple[list, dict]:
    """The traces and layout the file hands to Plotly.newPlot (what a browser draws)."""
    call = html[html.index("Plotly.newPlot("):]
    decoder = json.JSONDecoder()
    rest = call[call.index("[", call.index(",")):]
    traces, end = decoder.raw_decode(rest)
    layout, _ = decoder.raw_decode(rest[end:].lstrip(", "))
    return traces, layout


def _values(v) -> np.ndarray:
    """A trace's array as the file holds it: a list, or plotly's typed base64 form ({'dtype', 'bdata'})."""
    if isinstance(v, dict):
        return np.frombuffer(base64.b64decode(v["bdata"]), np.dtype(v["dtype"]))
    return np.asarray(v)


def test_scene_html_is_one_offline_file_with_every_camera_point_and_photo(tmp_path):
    rng = np.random.default_rng(0)
    db_t = rng.normal(size=(12, 3))
    db_q = np.tile([1.0, 0, 0, 0], (12, 1))
    points = rng.normal(size=(50_000, 3))
    photos = [("a.jpg", db_t[3] + 0.01, db_q[3], 3, "PnP, 120 inliers"), ("b.jpg", db_t[7], db_q[7], 7, "NOT LOCALIZED")]
    path = scene3d.scene_html(tmp_path / "scene.html", db_t, db_q, points, photos, "units", "fox: 2 photos")
    html = path.read_text()
    assert not re.search(r"<script[^>]+src=", html), "the library must be inside the file, not fetched"
    assert "plotly.js" in html or "Plotly" in html[:200_000]
    traces, layout = _figure(html)
    names = [t["name"] for t in traces]
    assert names == ["3-D points (a sample)", "database cameras", "database viewing directions", "localized photos",
                     "their viewing directions", "to the retrieved frame"]
    assert len(_values(traces[0]["x"])) == scene3d.POINTS and len(_values(traces[1]["x"])) == 12
    np.testing.assert_allclose(_values(traces[1]["z"]), db_t[:, 2], rtol=1e-6)
    assert traces[3]["text"] == ["a.jpg: PnP, 120 inliers", "b.jpg: NOT LOCALIZED"]
    assert layout["scene"]["xaxis"]["title"]["text"] == "x (capture units)"
    assert layout["title"]["text"] == "fox: 2 photos"


def test_scene_html_in_metres_without_points_or_photos(tmp_path):
    html = scene3d.scene_html(tmp_path / "s.html", np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (2, 1)), None, [], "m",
                              "empty").read_text()
    traces, layout = _figure(html)
    assert [t["name"] for t in traces] == ["database cameras", "database viewing directions"]
    assert layout["scene"]["zaxis"]["title"]["text"] == "z (m)"
