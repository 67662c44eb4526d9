"""3-D points of database keypoints without depth: triangulated from the frames' known poses (COLMAP's triangulator).

As hloc triangulates a model from known poses: each frame is matched with up to ``PARTNERS`` frames that look the
same way from near and far (a pose graph: viewing directions within ``MAX_ANGLE_DEG``, baselines from
``MIN_BASELINE`` to ``MAX_BASELINE`` of the camera-to-subject distance, spread over that range), the ORB
matches that pass Lowe's ratio test and lie within ``EPIPOLAR_PX`` of their epipolar line (the poses say where
they must be), and pycolmap's ``IncrementalTriangulator`` builds, merges and completes the tracks with the poses
held fixed. A keypoint gets a point where its track has at least ``MIN_TRACK`` views, a mean reprojection error of
at most ``MAX_ERROR_PX`` and COLMAP's 1.5 deg triangulation angle; each point also carries its track's widest
angle between two rays (``angles``), which PnP uses to prefer the well-conditioned points
(``solve.PnPSettings.min_angle_deg``). Then a bundle adjustment refines the poses and points together and the
points are moved back into the given poses' frame (``refine_and_align``): the given poses' own noise, not the
keypoints, is what limited the points. Where each camera then sits in the points' frame (the map poses) is returned
beside them: a query solved on the points is moved from that frame to the given poses' (``solve.to_given_frame``). Scale-free: distances are fractions of the camera-to-subject distance
(the median depth where some frames have depth, else where the optical axes meet).

The epipolar and reprojection limits are 4 px, not 2: given poses (7-Scenes') leave true matches off their
epipolar lines by about a pixel, many beyond 2 px; a point needs three views. The poses are adjusted with the points
(``refine_and_align``) because the given poses' own noise bends the tracks. How each was chosen, and what was left
out: docs/history.md, "How each setting was chosen" and "Triangulated databases".
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import os
import re
import sys
import tempfile

import numpy as np
from tqdm import tqdm

from distillpose_jax.data.cameras import Intrinsics
from distillpose_jax.pnp.features import NodeTable, node_matches, ratio_matches
from distillpose_jax.infra.errors import LocalizeError

PARTNERS = 10
MAX_ANGLE_DEG = 35.0
MIN_BASELINE, MAX_BASELINE = 0.015, 0.75  # of the camera-to-subject distance
EPIPOLAR_PX = 4.0  # at 640 px wide, scaled with the image
MAX_ERROR_PX = 4.0
MIN_TRACK = 3
MIN_MATCHES = 8
REFINE_POSES = True  # refine_and_align after triangulating
MIN_ALIGNED = 10  # frames a part of the database needs to be aligned after the adjustment
MATCH_NODES = 3  # first-level vocabulary nodes a descriptor searches in a partner frame when matching pairs
BA_FUNCTION_TOLERANCE = 1e-6  # relative cost change that ends the bundle adjustment (Ceres's default)


def workers() -> int:
    """Threads for matching frame pairs: the cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def partners(poses: np.ndarray, scale: float, n: int = PARTNERS) -> list[np.ndarray]:
    """For each frame, up to ``n`` frames to match it with: viewing directions within ``MAX_ANGLE_DEG``,
    baselines in [MIN_BASELINE, MAX_BASELINE] x ``scale``, ranked by baseline / (scale / 13) + angle / 10 deg
    (the ground-truth neighbour score's 0.1 m : 10 deg at 7-Scenes' 1.3 m) and taken evenly over that ranking,
    so that each frame meets near partners (many matches) and far ones (wide angles)."""
    c, z = poses[:, :3, 3], poses[:, :3, 2]
    out = []
    for a in range(len(poses)):
        base = np.linalg.norm(c - c[a], axis=1) / scale
        ang = np.degrees(np.arccos(np.clip(z @ z[a], -1, 1)))
        idx = np.flatnonzero((ang <= MAX_ANGLE_DEG) & (base >= MIN_BASELINE) & (base <= MAX_BASELINE))
        idx = idx[np.argsort(13.0 * base[idx] + ang[idx] / 10.0, kind="stable")]
        if len(idx) > n:
            idx = idx[np.unique(np.round(np.linspace(0, len(idx) - 1, n)).astype(int))]
        out.append(idx)
    return out


def _fundamental(pose_a: np.ndarray, pose_b: np.ndarray, ka: np.ndarray, kb: np.ndarray) -> np.ndarray:
    """F with x_b^T F x_a = 0 for camera-to-world poses."""
    rel = np.linalg.inv(pose_b) @ pose_a
    r, t = rel[:3, :3], rel[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(kb).T @ tx @ r @ np.linalg.inv(ka)


def _sampson(f: np.ndarray, xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    ha, hb = np.hstack([xa, np.ones((len(xa), 1))]), np.hstack([xb, np.ones((len(xb), 1))])
    fa, fb = ha @ f.T, hb @ f
    return np.sum(hb * fa, 1) ** 2 / (fa[:, 0] ** 2 + fa[:, 1] ** 2 + fb[:, 0] ** 2 + fb[:, 1] ** 2 + 1e-12)


def _pycolmap():
    try:
        import pycolmap
    except ImportError:
        raise LocalizeError("triangulating database frames without depth needs pycolmap "
                            "(pip install 'distillpose_jax[colmap]')") from None
    return pycolmap


@contextlib.contextmanager
def without_colmap_info():
    """COLMAP's own INFO lines ("I20261224 ... bundle_adjustment.cc:46] ===") held back from the command's output:
    glog writes them to the process's stderr whatever pycolmap's logging settings say (tried: minloglevel,
    alsologtostderr), so the descriptor is pointed at a file for the call and every other line is passed on."""
    try:
        fd = sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):  # no descriptor (a test's capture): nothing to hold back
        yield
        return
    sys.stderr.flush()
    saved = os.dup(fd)
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), fd)
        try:
            yield
        finally:
            os.dup2(saved, fd)
            os.close(saved)
            held.seek(0)
            for line in held.read().decode(errors="replace").splitlines():
                if not re.match(r"^I\d{8} ", line):
                    print(line, file=sys.stderr)


def triangulate(uv: list[np.ndarray], descriptors: list[np.ndarray | None], poses: np.ndarray,
                cameras: list[Intrinsics], scale: float, progress: bool = True, nodes: list[np.ndarray] | None = None,
                n_nodes: int = 0) -> tuple[list[tuple[np.ndarray, np.ndarray, np.ndarray]], np.ndarray]:
    """(per frame, map poses). Per frame (keypoints ``uv[i]`` (M_i, 2) in pixels of its camera ``cameras[i]`` at
    the image's size, ``descriptors[i]``, camera-to-world ``poses[i]``): (valid (M_i,) bool, points (M_i, 3)
    float32 world, angles (M_i,) uint8: the widest angle in whole degrees between two of the point's rays, 0 where
    no point). Map poses (N, 4, 4): where each camera sits in the points' frame (``refine_and_align``; the given
    poses where nothing was adjusted). ``nodes[i]`` (M_i, r) in [0, ``n_nodes``): each keypoint's nearest
    first-level vocabulary nodes, nearest first, to match frame pairs within them (``_match_graph``); None:
    every descriptor with every one."""
    pycolmap = _pycolmap()
    n = len(uv)
    rec = _posed_reconstruction(pycolmap, uv, poses, cameras)
    graph = _match_graph(pycolmap, uv, descriptors, poses, cameras, scale, progress, nodes, n_nodes)
    options = pycolmap.IncrementalTriangulatorOptions()
    options.random_seed = 0
    tri = pycolmap.IncrementalTriangulator(graph, rec)
    for i in range(n):
        tri.triangulate_image(options, i + 1)
    tri.complete_all_tracks(options)
    tri.merge_all_tracks(options)
    map_poses = refine_and_align(pycolmap, rec, poses, progress) if REFINE_POSES else np.array(poses, np.float64)
    return _frame_points(rec, uv, cameras, poses[:, :3, 3]), map_poses


def _posed_reconstruction(pycolmap, uv: list[np.ndarray], poses: np.ndarray, cameras: list[Intrinsics]):
    """A pycolmap reconstruction of the frames at their given poses (image i + 1), one camera per distinct one."""
    rec = pycolmap.Reconstruction()
    cam_ids: dict[Intrinsics, int] = {}
    for cam in cameras:
        if cam not in cam_ids:
            cam_ids[cam] = len(cam_ids) + 1
            rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=cam.width, height=cam.height,
                                                            params=[cam.fx, cam.fy, cam.cx, cam.cy], camera_id=cam_ids[cam]))
    for i in range(len(uv)):
        img = pycolmap.Image(name=str(i), keypoints=np.asarray(uv[i], np.float64).reshape(-1, 2),
                             camera_id=cam_ids[cameras[i]], image_id=i + 1)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(np.linalg.inv(poses[i])[:3]))
    return rec


def _match_graph(pycolmap, uv, descriptors, poses: np.ndarray, cameras: list[Intrinsics], scale: float,
                 progress: bool, nodes: list[np.ndarray] | None = None, n_nodes: int = 0):
    """The correspondence graph: each partner pair's ratio-test matches within the epipolar limit of the given poses,
    matched on ``workers()`` threads (OpenCV's matcher and numpy's popcounts release the GIL) and added in pair
    order (the same graph). With ``nodes``, a frame is matched with all its later partners in one pass of
    ``features.node_matches``: each of its descriptors against the partners' descriptors of its ``r`` nearest
    first-level nodes (the partners' grouped by their nearest), as ORB-SLAM matches for triangulation but over
    ``MATCH_NODES`` nodes: on real frames three keep 99.7 % of brute force's verified matches, one 90 % (and cost
    fold a 11 points within 10 cm / 10 deg; docs/benchmarks.md, "The geometric database's build, and the PnP
    query, on the AVX2 EPYC")."""
    graph = pycolmap.CorrespondenceGraph()
    for i in range(len(uv)):
        graph.add_image(i + 1, len(uv[i]))
    pairs = sorted({(min(a, int(b)), max(a, int(b))) for a, bs in enumerate(partners(poses, scale)) for b in bs})
    later: dict[int, list[int]] = {}
    for a, b in pairs:
        later.setdefault(a, []).append(b)
    table = None
    if nodes is not None:
        offsets = np.concatenate([[0], np.cumsum([len(u) for u in uv])]).astype(np.int64)
        flat = [d if d is not None else np.zeros((0, 32), np.uint8) for d in descriptors]
        table = NodeTable.build(np.concatenate(flat), np.concatenate([n[:, 0] for n in nodes]), offsets, n_nodes)

    def epipolar(a, b, m):
        if len(m) < MIN_MATCHES:
            return m[:0]
        px = EPIPOLAR_PX * cameras[a].width / 640.0
        return m[_sampson(_fundamental(poses[a], poses[b], cameras[a].K, cameras[b].K), uv[a][m[:, 0]],
                          uv[b][m[:, 1]]) < px ** 2]

    def verified(a):  # frame a's matches with each of its later partners
        bs = later[a]
        if table is None:
            found = [ratio_matches(descriptors[a], descriptors[b]) for b in bs]
        else:
            found = node_matches(descriptors[a], nodes[a], table, bs)
        return [epipolar(a, b, m) for b, m in zip(bs, found)]

    firsts = list(later)  # in order: frame by frame, each frame's partners in order, is the pairs' sorted order
    with concurrent.futures.ThreadPoolExecutor(max_workers=workers()) as pool, \
            tqdm(total=len(pairs), unit="pair", desc="triangulation: matching frame pairs", disable=not progress,
                 file=sys.stderr) as bar:
        for a, ms in zip(firsts, pool.map(verified, firsts)):
            bar.update(len(ms))
            for b, m in zip(later[a], ms):
                if len(m) >= MIN_MATCHES:
                    tvg = pycolmap.TwoViewGeometry()
                    tvg.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
                    tvg.inlier_matches = m.astype(np.uint32)
                    graph.add_two_view_geometry(a + 1, b + 1, tvg)
    graph.finalize()
    return graph


def _frame_points(rec, uv, cameras: list[Intrinsics], centres: np.ndarray) -> list:
    """Per frame (valid, points, angles) of its keypoints: the triangulated points seen by ``MIN_TRACK`` frames
    within ``MAX_ERROR_PX``, each with the widest angle between two of its rays. One pass over the points and
    their tracks, not over every keypoint of every frame (most have no point)."""
    out = [(np.zeros(len(u), bool), np.zeros((len(u), 3), np.float32), np.zeros(len(u), np.uint8)) for u in uv]
    max_err = np.array([MAX_ERROR_PX * c.width / 640.0 for c in cameras])
    for p3 in rec.points3D.values():
        elements = p3.track.elements
        if len(elements) < MIN_TRACK:
            continue
        seen = [(e.image_id - 1, e.point2D_idx) for e in elements]
        angle = None
        for i, k in seen:
            if p3.error <= max_err[i]:
                if angle is None:
                    angle = widest_angle(centres[[j for j, _ in seen]], p3.xyz)
                valid, pts, angles = out[i]
                valid[k], pts[k], angles[k] = True, p3.xyz, angle
    return out


def refine_and_align(pycolmap, rec, poses: np.ndarray, progress: bool = True) -> np.ndarray:
    """A bundle adjustment of the frames' poses and the points together (the cameras' intrinsics fixed), then the
    similarity that puts the refined cameras back onto the given ones (``similarity``: their orientations and
    centres) applied to the points: they keep the given poses' frame and units, and the given poses' per-frame
    noise (7-Scenes' are a median 2 cm off the refined ones) no longer bends the tracks. The poses a database
    stores stay the given ones (docs/history.md, "Triangulated databases"). Returns the map poses (N, 4, 4): the refined cameras moved by the
    same similarity, where the points agree with them (the given pose for a frame whose part was not aligned);
    the one similarity leaves a slow bend of the walk between them and the given poses, which ``solve``
    removes from a query's pose (``PnPSettings.correction_frames``)."""
    n = len(poses)
    map_poses = np.array(poses, np.float64)
    if rec.num_points3D() == 0 or n < 3:
        return map_poses
    # Parts of the database that share no point (a capture in pieces) float apart in the adjustment: each is
    # aligned on its own cameras; a part of fewer than MIN_ALIGNED frames keeps the points of the given poses.
    # (The adjustment moves points, never tracks: the parts are known before it.)
    part = _components(n, [[e.image_id - 1 for e in p.track.elements] for p in rec.points3D.values()])
    parts, sizes = np.unique(part, return_counts=True)
    small = set(parts[sizes < MIN_ALIGNED].tolist())
    kept = {pid: p.xyz.copy() for pid, p in rec.points3D.items() if part[p.track.elements[0].image_id - 1] in small}
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = options.refine_principal_point = options.refine_extra_params = False
    options.print_summary = False
    # Ceres's own stopping rule (COLMAP sets 0): the cost stops falling within a few dozen iterations and the
    # rest are steps rejected along the free gauge of poses and points
    options.ceres.solver_options.function_tolerance = BA_FUNCTION_TOLERANCE
    if progress:
        print(f"triangulation: bundle adjustment of {n} poses and {rec.num_points3D()} points", file=sys.stderr)
    with without_colmap_info():
        pycolmap.bundle_adjustment(rec, options)
    refined = np.zeros((n, 4, 4))
    for i in range(n):
        refined[i] = np.linalg.inv(np.vstack([rec.image(i + 1).cam_from_world().matrix(), [0, 0, 0, 1]]))
    moves = {c: similarity(refined[part == c], poses[part == c]) for c in parts.tolist() if c not in small}
    for i in range(n):
        if part[i] in moves:
            scale, rot, shift = moves[part[i]]
            map_poses[i, :3, :3] = rot @ refined[i, :3, :3]
            map_poses[i, :3, 3] = scale * rot @ refined[i, :3, 3] + shift
    for pid, point in rec.points3D.items():
        if pid in kept:
            point.xyz = kept[pid]
        else:
            scale, rot, shift = moves[part[point.track.elements[0].image_id - 1]]
            point.xyz = scale * rot @ point.xyz + shift
    if progress and len(parts) > 1:
        order = sorted(sizes.tolist(), reverse=True)
        print(f"triangulation: the frames fall in {len(order)} parts that share no point ({', '.join(map(str, order[:8]))}"
              f"{', ...' if len(order) > 8 else ''} frames); each aligned on its own", file=sys.stderr)
    return map_poses


def _components(n: int, tracks: list[list[int]]) -> np.ndarray:
    """(n,) the connected part of every frame, frames joined where a track holds both (union-find)."""
    parent = np.arange(n)

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for t in tracks:
        r0 = root(t[0])
        for j in t[1:]:
            rj = root(j)
            if rj != r0:
                parent[rj] = r0
    return np.array([root(i) for i in range(n)])


def nearest_rotation(m: np.ndarray) -> np.ndarray:
    """The rotation nearest the 3x3 matrix ``m`` in the Frobenius norm (its SVD with the singular values set to
    one, the last to the sign of the determinant): the chordal mean of rotations where ``m`` is their sum, the
    rigid part of a rotation known only to a few digits."""
    u, _, vt = np.linalg.svd(m)
    return u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt)) or 1.0]) @ vt


def similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) taking camera-to-world poses ``src`` (N, 4, 4) onto ``dst``: R the chordal mean of the N
    rotations R_dst R_src^T (from every frame's orientation, so that a straight or planar walk still fixes it),
    then s and t by least squares on the camera centres, sum ||s R c_src + t - c_dst||^2. The centres alone
    (Umeyama) leave R to the walk's shape, badly fixed by a straight walk (docs/history.md, "Triangulated
    databases")."""
    rot = nearest_rotation(np.einsum("nij,nkj->ik", dst[:, :3, :3], src[:, :3, :3]))
    c_src, c_dst = src[:, :3, 3], dst[:, :3, 3]
    a, b = (c_src - c_src.mean(0)) @ rot.T, c_dst - c_dst.mean(0)
    var = float(np.sum(a * a))
    scale = float(np.sum(a * b) / var) if var > 0 else 1.0
    return scale, rot, c_dst.mean(0) - scale * rot @ c_src.mean(0)


def widest_angle(centres: np.ndarray, point: np.ndarray) -> int:
    """The widest angle (whole degrees, 0-180) between two rays from the camera ``centres`` (N, 3) to ``point``."""
    rays = centres - point
    rays = rays / np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-12)
    return int(round(float(np.degrees(np.arccos(np.clip(np.min(rays @ rays.T), -1.0, 1.0))))))
