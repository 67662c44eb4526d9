"""The geometric path's settings, in one place: ``PnPSettings`` (each field chosen on fold a of the development
recording, docs/results.md), the values left None set by the database's points (``BY_POINTS``), and the guided
rounds' text form for flags and row names. No JAX: the config and the commands check them too.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from distillpose_jax import row_names
from distillpose_jax.errors import LocalizeError
from distillpose_jax.pnp.features import N_FEATURES

SENSOR_ANGLE = 180  # the ``angles`` entry of a point lifted with depth: no triangulation angle limits it

# The RANSAC of ``pose_from_points``: "usac" (OpenCV's USAC framework: uniform samples, MSAC score, no local
# optimisation) or "classic" (``cv2.solvePnPRansac``'s own loop, the default before 2026-12-24). On fold a at the gap,
# ten draws, USAC 95.3 / 91.5 % within 10 cm / 10 deg with / without depth against 94.9 / 92.8 %, in 3.5 against
# 5.3 / 8.9 ms of RANSAC a query; USAC's local optimisation took 14 ms (docs/results.md, "USAC").
RANSAC_METHODS = ("usac", "classic")
# Matches by projection after the last solve (``guided_pose``): (radius px at 640 px wide, most Hamming bits) per
# round, ORB-SLAM's relocalization values, on the points of the database frames nearest the solved pose; chosen on
# fold a among three rounds and 1 / 2 / the solve's frames (docs/results.md, "Matches by projection").
GUIDED_ROUNDS = ((10, 100), (3, 64))
GUIDED_FRAMES = 2
MAX_COUNT = 100_000  # any count setting (features, frames, inliers): beyond it OpenCV's C ints overflow


def parse_guided_rounds(text: str) -> tuple:
    """``PnPSettings.guided_rounds`` from a flag's 'RADIUS:BITS,RADIUS:BITS' ('10:100,3:64'), or 'none'."""
    if text.strip().lower() == "none":
        return ()
    try:
        rounds = tuple((float(r), int(b)) for r, b in (part.split(":") for part in text.split(",")))
    except ValueError:
        raise LocalizeError(f"PnP guided rounds must be 'RADIUS:BITS,...' (e.g. '10:100,3:64') or 'none', got {text!r}") from None
    return tuple((int(r) if r.is_integer() else r, b) for r, b in rounds)


def format_guided_rounds(rounds) -> str:
    """'10:100,3:64' (or 'none'): ``parse_guided_rounds``'s inverse, for row names and help."""
    return ",".join(f"{r:g}:{b}" for r, b in rounds) or "none"


# The settings left None, by the database's points. Triangulated frames hold about half the points, and less
# certain ones (a median 806 a frame on fold a against 1,496 with depth): more frames at once and a lower bar. Chosen on
# fold a without depth at --gap 30 (within 10 cm / 10 deg): (candidates, min_inliers) (3, 30) 61 %, (4, 20) 68 %,
# (5, 20) 69 %, (6, 20) 71 %, (5, 30) 65 %; without the gap 84 % for (3, 30) and (5, 20); the fewest candidates
# within 2 points of the best, as each costs about 4 ms a query. The second pass's frames as many as the first's:
# 10 won on fold a without depth (72 / 89 % at the gap / plain against 69 / 84 for 5; 8: 67 / 90, 15: 62 / 90) and
# did not hold on b, c, d (74 / 94 / 83 % at the gap against 81 / 87 / 84; b without the gap 81 against 86 %), so
# it stays an option (docs/results.md, "How each setting was chosen").
BY_POINTS = {row_names.DEPTH_POINTS: {"candidates": 3, "min_inliers": 30, "second_candidates": 3},
             "triangulated": {"candidates": 5, "min_inliers": 20, "second_candidates": 5}}


@dataclasses.dataclass(frozen=True)
class PnPSettings:
    """The geometric path's settings, in one place (each chosen on fold a, docs/results.md).

    ``retrieval``: ``"bow"`` (the database's bag of words) or ``"descriptor"`` (the model's nearest neighbours, the
    row before the bag of words); ``candidates``: frames matched at once; ``second_pass``: match again the
    ``second_candidates`` frames nearest the first pose; ``min_inliers``: under this the head's pose is kept;
    ``candidates``, ``min_inliers`` and ``second_candidates`` left None follow the database's points
    (``BY_POINTS``, ``for_points``); ``query_features``:
    the query's ORB keypoints (the database keeps 2,000 a frame): on fold a 1,000 took 18 / 16 ms a query against
    24 / 23 ms for 2,000, at 89 / 97 % within 10 cm / 10 deg against 95 / 97 % (with and without the gap);
    ``min_angle_deg``: each solve first uses only the points whose rays meet at least this wide (triangulated
    points from narrow rays are the least certain in depth), all of them where those give under ``min_inliers``
    (0: all at once); ``ransac_seed``: None solves the matches in their own order (OpenCV's RANSAC draws from a
    fixed seed, so the order is its draw); an integer shuffles them by that seed first, for measuring how much a
    figure owes to the draw: on fold a at the gap with depth five draws gave 85-95 % within 10 cm / 10 deg
    (docs/results.md, "RANSAC's draw"); ``ransac``: which RANSAC solves (``RANSAC_METHODS``); ``correction_frames``:
    a pose solved on adjusted, triangulated points is in their map's frame, which one similarity leaves a few
    centimetres and degrees off the given poses along the walk: the pose is moved by the mean correction of this
    many database frames nearest it (``to_given_frame``; 0: not moved). Without depth at the gap on the development
    recording, five RANSAC draws each, 20 against none: fold a (tuning) 91.8 against 92.4 % within 10 cm / 10 deg
    with its medians 0.048 m, 1.73 deg against 0.052 m, 2.02 deg; b / c / d 81.4 / 90.4 / 96.8 against 70.2 / 90.0 /
    95.8 % (docs/results.md, "The map's frame"); ``guided_rounds``: the rounds of matches by projection after the
    last solve, (radius px at 640 px wide, most Hamming bits) each (``guided_pose``; () : none), on the points of
    the ``guided_frames`` database frames nearest the solved pose."""

    retrieval: str = "bow"
    candidates: int | None = None
    second_pass: bool = True
    min_inliers: int | None = None
    query_features: int = N_FEATURES
    min_angle_deg: int = 12
    second_candidates: int | None = None
    ransac_seed: int | None = None
    correction_frames: int = 20
    guided_rounds: tuple = GUIDED_ROUNDS
    guided_frames: int = GUIDED_FRAMES
    ransac: str = RANSAC_METHODS[0]

    def check(self) -> "PnPSettings":
        if self.retrieval not in ("bow", "descriptor"):
            raise LocalizeError(f"PnP retrieval must be 'bow' or 'descriptor', got {self.retrieval!r}")
        if self.ransac not in RANSAC_METHODS:
            raise LocalizeError(f"PnP ransac must be one of {', '.join(RANSAC_METHODS)}, got {self.ransac!r}")
        v = self.ransac_seed
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0):
            raise LocalizeError(f"PnP ransac_seed must be None or an integer >= 0, got {v!r}")
        v = self.correction_frames
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= v <= MAX_COUNT:
            raise LocalizeError(f"PnP correction_frames must be an integer in [0, {MAX_COUNT}], got {v!r}")
        rounds = self.guided_rounds
        if not isinstance(rounds, (tuple, list)) or not all(
                isinstance(r, (tuple, list)) and len(r) == 2 and all(isinstance(v, (int, float, np.integer)) and
                                                                     not isinstance(v, bool) for v in r)
                and r[0] > 0 and 0 <= r[1] <= 256 for r in rounds):
            raise LocalizeError(f"PnP guided_rounds must be (radius px > 0, Hamming bits in [0, 256]) pairs, got {rounds!r}")
        for name in ("candidates", "min_inliers", "query_features", "second_candidates", "guided_frames"):
            v = getattr(self, name)
            if v is None and name != "query_features":
                continue
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise LocalizeError(f"PnP {name} must be an integer >= 1, got {v!r}")
            if v > MAX_COUNT:
                raise LocalizeError(f"PnP {name} must be at most {MAX_COUNT}, got {v!r}")
        v = self.min_angle_deg
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= v <= SENSOR_ANGLE:
            raise LocalizeError(f"PnP min_angle_deg must be an integer in [0, {SENSOR_ANGLE}], got {v!r}")
        return self

    def for_points(self, point_kind: str) -> "PnPSettings":
        """These settings with those left None set for a database whose points are ``point_kind``
        (``GeometryIndex.point_kind``): sensor depth, or any triangulated points."""
        chosen = BY_POINTS[row_names.DEPTH_POINTS if point_kind == row_names.DEPTH_POINTS else "triangulated"]
        return dataclasses.replace(self, **{k: v for k, v in chosen.items() if getattr(self, k) is None})
