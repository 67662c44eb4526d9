"""Geometry after retrieval: the query's camera by PnP against database frames' 3-D points (an extra variant).

Not the paper's method, and named as such (``refine='pnp'``, the rows "..., PnP on database depth" and "..., PnP on
triangulated points"). The paper regresses the relative pose with its head; here

1. the database keeps, per frame, its ORB keypoints, their words and, where a keypoint has one, its world point,
   lifted with depth or triangulated from the poses (``pnp.index``);
2. a query's ``candidates`` best frames by the bag of words are matched with it (Lowe's ratio test) and every
   match with a point enters one RANSAC PnP (``cv2.solvePnPRansac`` with OpenCV's USAC, P3P minimal sets,
   Levenberg-Marquardt on the inliers);
3. with that pose, the ``second_candidates`` database frames nearest to it by pose (the ground-truth neighbour score
   ``poses.pose_score``) are matched and solved again (the pose graph widens retrieval to the frames that see
   what the query sees), and the second pose is kept where it has the inliers;
4. the points of the ``guided_frames`` database frames nearest the last pose are projected with it and matched
   where they land (``guided_pose``, ORB-SLAM's search by projection), and the pose refined on those matches;
5. under ``min_inliers`` inliers the pose stays the head's: the variant falls back to the paper's answer where
   geometry has nothing to say. ``Pose.inliers`` is the trust signal.

Why: on frames the recipe was not tuned on the head's relative pose does not improve its neighbour, while the
frames that see the same surfaces put the query within centimetres; the paper's descriptor does not find those
frames where the database lacks the query's own viewpoint, a bag of binary words does (the figures:
docs/results.md, "The accurate path"; how each setting was chosen: docs/history.md, "How each setting was chosen").
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import cv2
import numpy as np

from distillpose_jax.data.cameras import CaptureCamera, Intrinsics
from distillpose_jax.poses import pose_score, quaternion_of_rotation_vector, rotation_of_quaternion
from distillpose_jax.infra.errors import LocalizeError
from distillpose_jax.pnp import features, triangulation
from distillpose_jax.pnp.features import keypoints, ratio_matches
from distillpose_jax.pnp.settings import (  # noqa: F401 (the settings, named here too)
    BY_POINTS,
    GUIDED_FRAMES,
    GUIDED_ROUNDS,
    MAX_COUNT,
    RANSAC_METHODS,
    PnPSettings,
    format_guided_rounds,
    parse_guided_rounds,
)
from distillpose_jax.pnp.index import (  # noqa: F401 (the database side, named here too)
    DEPTH,
    FORMAT,
    MIN_POINTS,
    NONE,
    SENSOR_ANGLE,
    TRIANGULATED,
    GeometryIndex,
    build_geometry,
    lift,
)

REPROJECTION_PX = 8.0  # RANSAC threshold at 640 px wide, scaled with the query's width
ITERATIONS = 1000
CONFIDENCE = 0.99  # RANSAC stops once it has this probability of an all-inlier sample (OpenCV's default)
ASPECT_TOLERANCE = 0.01  # a query's width / height against its camera's


def to_given_frame(t: np.ndarray, q: np.ndarray, corrections: np.ndarray, near: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The camera-to-world pose (t, q), solved in the frame of the database's points, in the given poses' frame:
    each of the database frames ``near`` has ``C = T_given T_map^-1`` (``GeometryIndex.corrections``), and the
    pose becomes ``C T``, averaged: the centres' mean and the chordal mean of the rotations ``C_R``. Why: the one
    similarity that puts an adjusted map back onto the given poses leaves it bent against them along the walk,
    and the queries are judged by poses of the given kind (docs/history.md, "The map's frame")."""
    c = corrections[np.asarray(near)]
    centres = np.einsum("kij,j->ki", c[:, :3, :3], np.asarray(t, np.float64)) + c[:, :3, 3]
    mean = triangulation.nearest_rotation(np.sum(c[:, :3, :3], 0))
    rvec = cv2.Rodrigues(mean @ rotation_of_quaternion(q))[0][:, 0]
    return centres.mean(0), quaternion_of_rotation_vector(rvec)


def pose_from_points(world: np.ndarray, pixels: np.ndarray, K: np.ndarray, reprojection_px: float = REPROJECTION_PX,
                     ransac_seed: int | None = None, ransac: str = RANSAC_METHODS[0]
                     ) -> tuple[int, np.ndarray | None, np.ndarray | None]:
    """(inliers, t, q): the camera-to-world pose of a camera seeing the world points (M, 3) at ``pixels`` (M, 2)
    by RANSAC PnP (P3P minimal sets, then Levenberg-Marquardt on the inliers), or (0, None, None). ``ransac``
    ("usac" or "classic", ``RANSAC_METHODS``): OpenCV's USAC (uniform samples scored by MSAC, no local
    optimisation) or its classic loop with AP3P (as accurate as EPnP there, and faster). Both at most ``ITERATIONS``
    samples, stopping at ``CONFIDENCE``. ``ransac_seed``: ``PnPSettings.ransac_seed``."""
    if len(world) < 6:
        return 0, None, None
    obj, img = np.asarray(world, np.float64), np.asarray(pixels, np.float64)
    if ransac_seed is not None:
        order = np.random.default_rng((ransac_seed, len(obj))).permutation(len(obj))
        obj, img = obj[order], img[order]
    if ransac == "usac":
        params = cv2.UsacParams()
        params.threshold, params.maxIterations, params.confidence = reprojection_px, ITERATIONS, CONFIDENCE
        params.loMethod = cv2.LOCAL_OPTIM_NULL
        # USAC's camera matrix is an input-output argument: a copy keeps the caller's K as it was
        found, _, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, np.array(K, np.float64), None, params=params)
    else:
        found, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, None, iterationsCount=ITERATIONS,
                                                    reprojectionError=reprojection_px, confidence=CONFIDENCE,
                                                    flags=cv2.SOLVEPNP_AP3P)
    if not found or inl is None or len(inl) < 6:
        return 0, None, None
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl[:, 0]], img[inl[:, 0]], K, None, rvec, tvec)
    return _camera_to_world(len(inl), rvec, tvec)


def _camera_to_world(inliers: int, rvec: np.ndarray, tvec: np.ndarray) -> tuple[int, np.ndarray | None, np.ndarray | None]:
    """(inliers, t, q) of OpenCV's world-to-camera (rvec, tvec), the camera-to-world pose being its inverse;
    (0, None, None) where it is not finite."""
    r_wc = cv2.Rodrigues(rvec)[0]
    t = -r_wc.T @ tvec[:, 0]
    q = quaternion_of_rotation_vector(-rvec[:, 0])  # camera -> world: the inverse rotation
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
        return 0, None, None
    return inliers, t, q


def world_to_camera(t: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) (3, 3), (3,) of the world-to-camera map x_cam = R x_world + t of the camera-to-world pose (t, q):
    ``_camera_to_world``'s inverse, for projecting with a pose."""
    r_wc = rotation_of_quaternion(q).T
    return r_wc, -r_wc @ np.asarray(t, np.float64)


def project(world: np.ndarray, t: np.ndarray, q: np.ndarray, camera: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """(pixels (M, 2), depth (M,)) of world points (M, 3) in the pinhole ``camera`` at the camera-to-world pose
    (t, q); pixels of points behind the camera are not meaningful (their depth says so)."""
    r_wc, t_wc = world_to_camera(t, q)
    cam = np.asarray(world, np.float64) @ r_wc.T + t_wc
    with np.errstate(divide="ignore", invalid="ignore"):
        return cam[:, :2] / cam[:, 2:3] * [camera.fx, camera.fy] + [camera.cx, camera.cy], cam[:, 2]


def pose_from_guess(world: np.ndarray, pixels: np.ndarray, K: np.ndarray, t: np.ndarray, q: np.ndarray,
                    reprojection_px: float = REPROJECTION_PX) -> tuple[int, np.ndarray | None, np.ndarray | None]:
    """(inliers, t, q): the camera-to-world pose (t, q) refined on the matches (world (M, 3), pixels (M, 2)) it
    already explains: twice the matches within ``reprojection_px`` under the pose, then Levenberg-Marquardt on
    them; the inliers counted under the final pose. No RANSAC: the pose is the hypothesis (0, None, None where
    fewer than 6 matches are within the threshold)."""
    obj, img = np.asarray(world, np.float64).reshape(-1, 3), np.asarray(pixels, np.float64).reshape(-1, 2)
    r_wc, t_wc = world_to_camera(t, q)
    rvec, tvec = cv2.Rodrigues(r_wc)[0], t_wc.reshape(3, 1)

    def explained(rvec, tvec):
        return np.linalg.norm(cv2.projectPoints(obj, rvec, tvec, K, None)[0][:, 0] - img, axis=1) < reprojection_px

    for _ in range(2):
        inl = explained(rvec, tvec)
        if inl.sum() < 6:
            return 0, None, None
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
    n = int(explained(rvec, tvec).sum())
    return (0, None, None) if n < 6 else _camera_to_world(n, rvec, tvec)


def guided_pose(uv_q: np.ndarray, desc_q, index: GeometryIndex, frames: Sequence[int], camera: Intrinsics,
                found: tuple, reprojection_px: float = REPROJECTION_PX, rounds=GUIDED_ROUNDS,
                min_inliers: int = 1) -> tuple:
    """``found`` (inliers, t, q), a pose of the query, refined by matches by projection to the database ``frames``:
    each round projects the frames' points with the pose, matches each to the query keypoint within the round's
    radius whose descriptor is nearest (``features.projection_matches``, at most the round's Hamming bits) and
    refines the pose on those (``pose_from_guess``). Returns the last round's pose where it has at least
    ``min_inliers`` and at least ``found``'s inliers, else ``found``. Why: the solve's matches passed Lowe's ratio
    test against whole frames, which refuses a keypoint whose second-best match is near (repeated texture, a
    viewpoint the database lacks); where the pose says a point must be, its keypoint is found without that test,
    and the pose rests on more of the image (ORB-SLAM's relocalization, ``SearchByProjection``; docs/history.md,
    "Matches by projection")."""
    if found[0] < min_inliers or not rounds or not len(frames):
        return found
    idx = np.concatenate([np.arange(index.offsets[j], index.offsets[j + 1]) for j in dict.fromkeys(int(f) for f in frames)])
    idx = idx[index.valid[idx]]
    world, desc = index.points[idx].astype(np.float64), index.descriptors[idx]
    scale = camera.width / 640.0
    best = found
    for radius, max_hamming in rounds:
        uv, z = project(world, best[1], best[2], camera)
        front = z > 1e-9
        uv = uv[front]
        inside = (uv[:, 0] >= -0.5) & (uv[:, 0] < camera.width - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < camera.height - 0.5)
        seen, uv = np.flatnonzero(front)[inside], uv[inside]
        m = features.projection_matches(uv_q, desc_q, uv, desc[seen], radius * scale, max_hamming)
        again = pose_from_guess(world[seen[m[:, 1]]], uv_q[m[:, 0]], camera.K, best[1], best[2], reprojection_px)
        if again[0] < min_inliers:
            break
        best = again
    return best if best[0] >= found[0] else found


def solve_pnp(uv_q: np.ndarray, desc_q, index: GeometryIndex, frames: Sequence[int], K: np.ndarray,
              reprojection_px: float = REPROJECTION_PX, words_q=None, cache=None, min_angle_deg: int = 0,
              min_inliers: int = 1, ransac_seed: int | None = None, ransac: str = RANSAC_METHODS[0]
              ) -> tuple[int, np.ndarray | None, np.ndarray | None]:
    """(inliers, t, q) of the query's camera-to-world pose from its matches to the given database frames'
    keypoints with points, all in one PnP; (0, None, None) where PnP finds no pose. With the query's vocabulary
    ``words_q`` a query descriptor meets only the frame's descriptors of its own first-level node
    (``features.node_matches``): more accurate than all against all (``ratio_matches``) in a third of the time.
    ``cache``: a dict of frames already matched with this query. With ``min_angle_deg`` the points whose rays meet
    at least that wide are solved first, and all of them only where those give under ``min_inliers``: wide rays
    alone miss poses, all points at once let uncertain ones in (docs/history.md, "How each setting was chosen")."""
    frames = [int(j) for j in frames]
    todo = [j for j in dict.fromkeys(frames) if cache is None or j not in cache]
    if words_q is None:
        found = [ratio_matches(desc_q, index.frame(j)[0]) for j in todo]
    else:  # within the vocabulary's first-level nodes (64), as ORB-SLAM matches within DBoW2's nodes
        found = features.node_matches(desc_q, words_q // index.node_size, index.nodes, todo)
    done = {} if cache is None else cache
    for j, m in zip(todo, found):
        _, p, v, ang = index.frame(j)
        m = m[v[m[:, 1]]] if len(m) else m
        done[j] = (p[m[:, 1]], uv_q[m[:, 0]], ang[m[:, 1]])
    if not frames:
        return 0, None, None
    world, pixels, angles = (np.concatenate(x) for x in zip(*(done[j] for j in frames)))
    wide = angles >= min_angle_deg
    if not wide.all():
        found = pose_from_points(world[wide], pixels[wide], K, reprojection_px, ransac_seed, ransac)
        if found[0] >= min_inliers:
            return found
    return pose_from_points(world, pixels, K, reprojection_px, ransac_seed, ransac)


def smallest(values: np.ndarray, k: int) -> np.ndarray:
    """The indices of the k smallest ``values``, exactly as ``np.argsort(values, kind="stable")[:k]`` gives them
    (ties by index), without sorting all of them: a partition finds the k-th value, and only the values up to it
    (its ties included) are sorted. Why: on a database of tens of thousands of frames a full sort of every frame's
    score, several times a query, costs more than the scores (docs/benchmarks.md, "The geometric path at scale")."""
    values = np.asarray(values)
    if k >= len(values) or 4 * k >= len(values):
        return np.argsort(values, kind="stable")[:k]
    kth = values[np.argpartition(values, k - 1)[:k]].max()
    upto = np.flatnonzero(values <= kth)
    return upto[np.argsort(values[upto], kind="stable")][:k]


# Database frames this near each other by pose see the same surfaces (room scale, in the poses' units as
# ``poses.pose_score`` is): a group of ``ranked_by_bow``.
GROUP_M, GROUP_DEG = 0.5, 30.0


def ranked_by_bow(scores: np.ndarray, k: int, db_t: np.ndarray, db_q: np.ndarray, group_frames: int = 0) -> np.ndarray:
    """The k database frames the bag of words ranks first, from every frame's ``scores`` (N,): by their own score,
    or with ``group_frames`` M > 0 the best M by score ranked by their group's score, the sum of the scores of those
    of the M within ``GROUP_M`` and ``GROUP_DEG`` of each by pose (itself included; ties by own score). Why:
    ORB-SLAM's relocalization ranks keyframes by their covisibility group's accumulated score, so that one frame
    elsewhere that happens to share many words does not outrank a place that several frames see alike
    (docs/benchmarks.md, "Ranking by pose groups")."""
    if not group_frames:
        return smallest(-scores, k)
    top = smallest(-scores, max(group_frames, k))
    t, q = np.asarray(db_t, np.float64)[top], np.asarray(db_q, np.float64)[top]
    near = ((np.linalg.norm(t[:, None] - t[None], axis=2) < GROUP_M) &
            (np.abs(q @ q.T) > np.cos(np.radians(GROUP_DEG / 2))))  # 2 acos |q_a . q_b| < GROUP_DEG
    group = near.astype(np.float64) @ np.asarray(scores, np.float64)[top]
    return top[np.argsort(-group, kind="stable")[:k]]


def nearest_by_pose(t: np.ndarray, q: np.ndarray, db_t: np.ndarray, db_q: np.ndarray, k: int) -> np.ndarray:
    """The k database entries nearest to the pose (t, q) by ``poses.pose_score``."""
    cos = np.clip(np.abs(np.asarray(db_q, np.float64) @ np.asarray(q, np.float64)), 0.0, 1.0)
    score = pose_score(np.linalg.norm(db_t - t, axis=1), np.degrees(2.0 * np.arccos(cos)))
    return smallest(score, k)


def query_camera(image_shape, camera, where: str = ""):
    """``camera`` (an ``Intrinsics``, or a distorted ``CaptureCamera``) scaled to the query's size; a query whose
    aspect is not the camera's (a crop, a rotated photo) is refused: scaling would solve it with a stretched
    camera. ``where``: what the error line names first (``query 3`` of a stack)."""
    h, w = image_shape[:2]
    size = camera.raw.image_size if isinstance(camera, CaptureCamera) else camera.image_size
    if abs((w / h) / (size[0] / size[1]) - 1.0) > ASPECT_TOLERANCE:
        raise LocalizeError(f"{where + ': ' if where else ''}image {w}x{h} does not have its camera's aspect "
                            f"({size[0]}x{size[1]}): give the query its own intrinsics (a crop or a rotated photo is "
                            "another camera)")
    return camera.scaled(w, h)


def query_view(img: np.ndarray, camera, where: str = "") -> tuple[np.ndarray, Intrinsics]:
    """(image, pinhole camera) PnP solves: ``camera`` at the image's size (``query_camera``); a ``CaptureCamera``
    (a photo as the capture's camera took it, distorted) is undistorted first, as the import undistorted the
    database's frames."""
    cam = query_camera(np.shape(img), camera, where)
    if isinstance(cam, CaptureCamera):
        return cam(np.asarray(img)), cam.pinhole
    return img, cam


def query_keypoints(images, settings: PnPSettings = PnPSettings()) -> list:
    """Each query image's ORB keypoints (uv, descriptors) as ``refine`` computes them (None for a None image): for
    a caller that computes them beside other work (``Localizer`` while the device computes the head's pose)."""
    return [None if img is None else keypoints(img, settings.query_features) for img in images]


def refine(images, t: np.ndarray, q: np.ndarray, index: GeometryIndex, db_t: np.ndarray, db_q: np.ndarray,
           candidates: np.ndarray | None = None, intrinsics=None, settings: PnPSettings = PnPSettings(),
           query_features: list | None = None):
    """For each query image (a stack (B, H, W, 3) or a list of B images of any size; None: a row not to refine,
    e.g. a batch's padding): PnP against its retrieved frames (the bag of words', or ``candidates`` (B, k) where
    ``settings.retrieval`` is 'descriptor'), then against the frames nearest that pose (``solve_query``); where
    the pose has at least ``settings.min_inliers`` inliers, (t, q) is replaced (settings left None follow the
    database's points, ``PnPSettings.for_points``). ``intrinsics``: the queries' camera (one ``Intrinsics``, or one
    per query; None = the database's), scaled to each image's size. ``db_t``, ``db_q``: the database frames'
    poses. ``query_features``: ``query_keypoints(images, settings)`` where the caller has them already. Returns
    (t, q, inliers (B,)): ``inliers`` 0 where (t, q) were kept, so that a count is only ever the returned pose's."""
    t, q = np.array(t, np.float64), np.array(q, np.float64)
    inliers = np.zeros(len(t), np.int64)
    for i, solved in enumerate(solve_queries(images, len(t), index, db_t, db_q, candidates, intrinsics, settings,
                                             query_features)):
        if solved is not None and solved.localized:
            t[i], q[i], inliers[i] = solved.t, solved.q, solved.inliers
    return t.astype(np.float32), q.astype(np.float32), inliers


@dataclasses.dataclass(frozen=True)
class Solved:
    """One query's answer from the geometric path: ``found`` the inliers of the best pose PnP found (0: none),
    ``localized`` whether that reaches the minimum (then (t, q) is that pose, ``inliers`` its count), else (t, q)
    is the first retrieved frame's pose and ``inliers`` 0; ``retrieved`` the database frame the retrieval ranked
    first; ``minimum`` the inliers the settings asked for."""

    t: np.ndarray
    q: np.ndarray
    inliers: int
    found: int
    localized: bool
    retrieved: int
    minimum: int


def solve_queries(images, n: int, index: GeometryIndex, db_t: np.ndarray, db_q: np.ndarray,
                  candidates: np.ndarray | None = None, intrinsics=None, settings: PnPSettings = PnPSettings(),
                  query_features: list | None = None) -> list:
    """``solve_query`` of each of the ``n`` query images (``refine``'s arguments); None for a None image."""
    settings = settings.check().for_points(index.point_kind)
    if index.point_kind == "none":
        raise LocalizeError("the database's geometry has no 3-D points (no depth, and too few frames seeing the same "
                            "surfaces to triangulate): PnP cannot localize against it")
    per_query = intrinsics if isinstance(intrinsics, (list, tuple)) else [intrinsics] * n
    if len(per_query) != n:
        raise LocalizeError(f"{len(per_query)} query intrinsics for {n} queries")
    if query_features is not None and len(query_features) != n:
        raise LocalizeError(f"{len(query_features)} query keypoint sets for {n} queries")
    if settings.retrieval == "descriptor" and candidates is None:
        raise LocalizeError("PnP retrieval 'descriptor' needs the model's candidates")
    out = []
    for i, img in enumerate(images):
        if img is None:
            out.append(None)
            continue
        camera = per_query[i] or index.intrinsics
        img, cam = query_view(img, camera, f"query {i}" if n > 1 else "")
        given = None if query_features is None else query_features[i]
        if given is not None and isinstance(camera, CaptureCamera):
            given = None  # computed on the image as taken: the undistorted one's are another set
        out.append(solve_query(img, index, db_t, db_q, cam, settings, given,
                               None if candidates is None else np.asarray(candidates[i]).reshape(-1)))
    return out


def solve_query(img, index: GeometryIndex, db_t: np.ndarray, db_q: np.ndarray, cam: Intrinsics,
                settings: PnPSettings, features_q=None, candidates: np.ndarray | None = None) -> Solved:
    """One query image's pose by the geometric path (steps 2-5 of the module's docstring) with its camera ``cam``
    (at the image's size) and ``settings`` already set for the database's points (``PnPSettings.for_points``)."""
    k = min(settings.candidates, len(index))
    px = REPROJECTION_PX * cam.width / 640.0
    uv, desc = keypoints(img, settings.query_features) if features_q is None else features_q
    if desc is None or len(uv) < 6:
        desc = np.zeros((0, 32), np.uint8) if desc is None else desc
    words = index.vocabulary.words(desc)
    if settings.retrieval == "bow":
        first = ranked_by_bow(index.bow.scores(words), k, db_t, db_q, settings.group_frames)
    else:
        first = np.asarray(candidates).reshape(-1)[:k]
    retrieved = int(first[0])
    if len(uv) < 6:
        return Solved(db_t[retrieved], db_q[retrieved], 0, 0, False, retrieved, settings.min_inliers)
    cache = {}
    solve = lambda frames: solve_pnp(uv, desc, index, frames, cam.K, px, words, cache,  # noqa: E731
                                     settings.min_angle_deg, settings.min_inliers, settings.ransac_seed, settings.ransac)
    best = solve(first)
    if settings.second_pass and best[0] >= settings.min_inliers:
        near = nearest_by_pose(best[1], best[2], db_t, db_q, min(settings.second_candidates, len(index)))
        if set(near.tolist()) != set(first.tolist()):
            again = solve(near)
            if again[0] >= settings.min_inliers:
                best = again
    if best[0] >= settings.min_inliers and settings.guided_rounds:
        near = nearest_by_pose(best[1], best[2], db_t, db_q, min(settings.guided_frames, len(index)))
        best = guided_pose(uv, desc, index, near, cam, best, px, settings.guided_rounds, settings.min_inliers)
    if best[0] < settings.min_inliers:
        return Solved(db_t[retrieved], db_q[retrieved], 0, int(best[0]), False, retrieved, settings.min_inliers)
    t, q = best[1], best[2]
    if settings.correction_frames > 0 and not np.allclose(index.corrections, np.eye(4)):
        near = nearest_by_pose(t, q, db_t, db_q, min(settings.correction_frames, len(index)))
        t, q = to_given_frame(t, q, index.corrections, near)
    return Solved(np.asarray(t, np.float64), np.asarray(q, np.float64), int(best[0]), int(best[0]), True, retrieved,
                  settings.min_inliers)
