"""The geometric path's settings, in one place: ``PnPSettings`` (each field chosen on fold a of the development
recording, docs/results.md), the values left None set by the database's points (``BY_POINTS``), and the guided
rounds' text form for flags and row names. No JAX: the config and the commands check them too.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from distillpose_jax import row_names
from distillpose_jax.infra.errors import LocalizeError
from distillpose_jax.pnp.features import N_FEATURES

SENSOR_ANGLE = 180  # the ``angles`` entry of a point lifted with depth: no triangulation angle limits it

# The RANSAC of ``pose_from_points``: "usac" (OpenCV's USAC framework: uniform samples, MSAC score, no local
# optimisation) or "classic" (``cv2.solvePnPRansac``'s own loop with AP3P). Why USAC: as accurate, in less time
# (docs/history.md, "USAC").
RANSAC_METHODS = ("usac", "classic")
# Matches by projection after the last solve (``guided_pose``): (radius px at 640 px wide, most Hamming bits) per
# round, ORB-SLAM's relocalization values, on the points of the ``GUIDED_FRAMES`` database frames nearest the solved
# pose (docs/history.md, "Matches by projection").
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


# The settings left None, by the database's points. Triangulated frames hold fewer points, and less certain ones,
# than frames lifted with depth: more frames at once and a lower bar (docs/history.md, "Triangulated databases").
BY_POINTS = {row_names.DEPTH_POINTS: {"candidates": 3, "min_inliers": 30, "second_candidates": 3},
             "triangulated": {"candidates": 5, "min_inliers": 20, "second_candidates": 5}}


def _option(default, flag: str, help: str, label, metavar: str | None = None, kind=None, choices=None):
    """A ``PnPSettings`` field with its command-line flag (``FLAG_PREFIX`` + ``flag``), help text, and ``label``
    (value -> the words a row name adds where the value is not the default): each setting said once, beside it."""
    return dataclasses.field(default=default, metadata={"flag": flag, "help": help, "label": label, "metavar": metavar,
                                                        "kind": kind, "choices": choices})


def _by_points(name: str) -> str:
    return "default by the database's points: " + ", ".join(f"{v[name]} with {kind}" for kind, v in BY_POINTS.items())


@dataclasses.dataclass(frozen=True)
class PnPSettings:
    """The geometric path's settings (``pnp.solve``), each chosen on fold a of the development recording
    (docs/history.md, "How each setting was chosen"). ``candidates``, ``min_inliers`` and ``second_candidates``
    left None follow the database's points (``BY_POINTS``, ``for_points``). Each field carries its flag, help and
    row label (``add_flags``, ``from_flags``, ``labels``)."""

    retrieval: str = _option("bow", "retrieval", "retrieval: the database's bag of words, or the model's nearest "
                             "frames (default bow)", lambda v: f"{v} retrieval", choices=("bow", "descriptor"))
    candidates: int | None = _option(None, "candidates", "database frames matched at once ({by_points})",
                                     lambda v: f"{v} candidates", "K", int)
    second_pass: bool = _option(True, "one-pass", "no second pass against the frames nearest the first pose",
                                lambda v: "one pass", kind=bool)
    min_inliers: int | None = _option(None, "min-inliers", "under N inliers the pose is not PnP's ({by_points})",
                                      lambda v: f"{v} inliers", "N", int)
    query_features: int = _option(N_FEATURES, "query-features", "the query's ORB keypoints (default {default}; 1000 "
                                  "is faster and less accurate)", lambda v: f"{v} query keypoints", "N", int)
    min_angle_deg: int = _option(12, "min-angle", "each solve starts with the triangulated points whose rays meet at "
                                 "DEG or wider, all only where those give too few inliers (default {default}; 0: all "
                                 "at once)", lambda v: f"{v} deg first", "DEG", int)
    second_candidates: int | None = _option(None, "second-candidates", "the frames nearest the first pose the second "
                                            "pass matches ({by_points})", lambda v: f"{v} nearest again", "K", int)
    ransac_seed: int | None = _option(None, "ransac-seed", "shuffle the matches by S before RANSAC: another draw of "
                                      "the same solve (default: their order)", lambda v: f"RANSAC draw {v}", "S", int)
    correction_frames: int = _option(20, "correction-frames", "a pose solved on adjusted, triangulated points is "
                                     "moved to the given poses' frame by its K nearest database frames (default "
                                     "{default}; 0: not moved)",
                                     lambda v: f"{v} frames' correction" if v else "no correction", "K", int)
    guided_rounds: tuple = _option(GUIDED_ROUNDS, "guided-rounds", "after the last solve, each round matches the "
                                   "points by projection within R px (at 640 px wide) and B Hamming bits and refines "
                                   "the pose on them (default {default}; none: not done)",
                                   lambda v: f"guided {format_guided_rounds(v)}", "R:B,...", parse_guided_rounds)
    guided_frames: int = _option(GUIDED_FRAMES, "guided-frames", "the matches by projection use the K database frames "
                                 "nearest the solved pose (default {default})", lambda v: f"guided on {v} frames",
                                 "K", int)
    group_frames: int = _option(0, "group-frames", "the bag of words' best K frames ranked by their scores summed "
                                "over those of them near each by pose (ORB-SLAM's covisibility groups; default "
                                "{default}: by their own score)", lambda v: f"{v} frames grouped", "K", int)
    ransac: str = _option(RANSAC_METHODS[0], "ransac", "PnP's RANSAC: OpenCV's USAC or its classic loop (default "
                          "{default})", lambda v: f"{v} RANSAC", choices=RANSAC_METHODS)

    def check(self) -> "PnPSettings":
        if self.retrieval not in ("bow", "descriptor"):
            raise LocalizeError(f"PnP retrieval must be 'bow' or 'descriptor', got {self.retrieval!r}")
        if self.ransac not in RANSAC_METHODS:
            raise LocalizeError(f"PnP ransac must be one of {', '.join(RANSAC_METHODS)}, got {self.ransac!r}")
        v = self.ransac_seed
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0):
            raise LocalizeError(f"PnP ransac_seed must be None or an integer >= 0, got {v!r}")
        v = self.group_frames
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= v <= MAX_COUNT:
            raise LocalizeError(f"PnP group_frames must be an integer in [0, {MAX_COUNT}], got {v!r}")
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


FLAG_PREFIX = "--pnp-"  # the commands' flags; a research tool may add them under another prefix
# The order a row name lists its settings in (as rows have been named since the settings were added).
LABEL_ORDER = ("retrieval", "candidates", "second_pass", "second_candidates", "min_inliers", "query_features",
               "min_angle_deg", "ransac_seed", "correction_frames", "guided_rounds", "guided_frames", "ransac", "group_frames")


def _dest(prefix: str, f: dataclasses.Field) -> str:
    return (prefix + f.metadata["flag"]).lstrip("-").replace("-", "_")


def _shown(f: dataclasses.Field) -> str:
    return format_guided_rounds(f.default) if f.name == "guided_rounds" else str(f.default)


def add_flags(ap, prefix: str = FLAG_PREFIX, exclude=()) -> None:
    """Every setting's flag on the parser ``ap`` (``--pnp-candidates K``, ...), its help from the field; a flag not
    given leaves the setting at its default (``from_flags``)."""
    for f in dataclasses.fields(PnPSettings):
        if f.name in exclude:
            continue
        m = f.metadata
        help_text = m["help"].format(default=_shown(f), by_points=_by_points(f.name) if f.name in BY_POINTS["triangulated"] else "")
        if m["kind"] is bool:
            ap.add_argument(prefix + m["flag"], dest=_dest(prefix, f), action="store_true", help=help_text)
        else:
            ap.add_argument(prefix + m["flag"], dest=_dest(prefix, f), default=None, metavar=m["metavar"],
                            choices=m["choices"], type=None if m["kind"] is parse_guided_rounds else m["kind"],
                            help=help_text)


def from_flags(args, prefix: str = FLAG_PREFIX, base: PnPSettings | None = None, exclude=()) -> PnPSettings:
    """The settings the flags of ``add_flags`` gave (by keyword, over ``base``), checked."""
    given = {}
    for f in dataclasses.fields(PnPSettings):
        if f.name in exclude:
            continue
        v = getattr(args, _dest(prefix, f), None)
        if v is None or (f.metadata["kind"] is bool and not v):
            continue
        given[f.name] = (not v if f.metadata["kind"] is bool else
                         parse_guided_rounds(v) if f.metadata["kind"] is parse_guided_rounds else v)
    return dataclasses.replace(base or PnPSettings(), **given).check()


def labels(settings: PnPSettings) -> tuple[str, ...]:
    """The words a row name adds for the settings other than the defaults, in ``LABEL_ORDER``."""
    default, fields = PnPSettings(), {f.name: f for f in dataclasses.fields(PnPSettings)}
    return tuple(fields[name].metadata["label"](getattr(settings, name)) for name in LABEL_ORDER
                 if getattr(settings, name) != getattr(default, name))
