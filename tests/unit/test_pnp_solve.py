"""PnP after retrieval (``pnp.solve``): exact on synthetic correspondences, the bag-of-words retrieval and
the pose-graph second pass, its fallback to the head, the query's camera, the database's geometry block (round trip
and one test per bad-input class), and real 7-Scenes frames with and without their depth."""

import dataclasses

import numpy as np
import pytest

from distillpose_jax import geometry, poses
from distillpose_jax.data.cameras import SEVEN_SCENES_COLOR_INTRINSICS, SEVEN_SCENES_INTRINSICS, Intrinsics
from distillpose_jax.data.sevenscenes import load_color, load_scene
from distillpose_jax.inference import LocalizeError
from distillpose_jax.pnp import solve
from distillpose_jax.inference.database import Database
from distillpose_jax.pnp.solve import DEPTH, NONE, GeometryIndex, PnPSettings
from distillpose_jax.pnp.vocabulary import Vocabulary

CAM = SEVEN_SCENES_INTRINSICS


def random_pose(rng):
    q = np.asarray(geometry.quat_canonical(geometry.quat_normalize(rng.normal(size=4))))
    return rng.normal(size=3), q


def correspondences(rng, n=200):
    """World points in front of a camera at a random pose, their pixels (7-Scenes camera), and unique random
    ORB-like descriptors shared by the two sides."""
    t, q = random_pose(rng)
    r = np.asarray(geometry.quat_to_rotmat(q))
    x_cam = np.stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1.0, 1.0, n), rng.uniform(1.0, 4.0, n)], 1)
    world = x_cam @ r.T + t
    uv = np.stack([CAM.fx * x_cam[:, 0] / x_cam[:, 2] + CAM.cx, CAM.fy * x_cam[:, 1] / x_cam[:, 2] + CAM.cy], 1)
    desc = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    return t, q, world.astype(np.float32), uv.astype(np.float32), desc


def index_of(world, desc, offsets=None, valid=None, angles=None):
    """A geometry index of frames holding these points (one frame by default), its own vocabulary; points lifted
    with depth unless ``angles`` (triangulated points' widest angles) says otherwise."""
    offsets = np.array([0, len(world)]) if offsets is None else np.asarray(offsets)
    valid = np.ones(len(world), bool) if valid is None else valid
    vocab = Vocabulary.train(desc)
    sources = np.array([DEPTH if valid[a:b].any() else NONE for a, b in zip(offsets[:-1], offsets[1:])], np.uint8)
    return GeometryIndex(offsets, desc, np.where(valid[:, None], world, 0).astype(np.float32), valid, CAM,
                         vocab.words(desc), vocab, sources,
                         np.where(valid, solve.SENSOR_ANGLE, 0).astype(np.uint8) if angles is None else angles)


@pytest.mark.parametrize("ransac", solve.RANSAC_METHODS)
def test_pose_from_points_recovers_the_pose_of_exact_correspondences(ransac):
    rng = np.random.default_rng(0)
    t, q, world, uv, desc = correspondences(rng)
    n, t_hat, q_hat = solve.pose_from_points(world, uv, CAM.K, ransac=ransac)
    assert n == len(world)
    np.testing.assert_allclose(t_hat, t, atol=1e-3)
    assert float(geometry.rotation_error_deg(q_hat, q)) < 0.05
    assert solve.pose_from_points(world[:5], uv[:5], CAM.K, ransac=ransac) == (0, None, None)


@pytest.mark.parametrize("ransac", solve.RANSAC_METHODS)
def test_pose_from_points_finds_the_pose_among_wrong_matches_and_none_in_noise(ransac):
    rng = np.random.default_rng(5)
    t, q, world, uv, _ = correspondences(rng)
    uv = uv.copy()
    wrong = rng.random(len(uv)) < 0.6  # 60 % of the matches wrong
    uv[wrong] = rng.uniform(0, 480, (int(wrong.sum()), 2))
    n, t_hat, q_hat = solve.pose_from_points(world, uv, CAM.K, ransac=ransac)
    assert (~wrong).sum() - 2 <= n <= (~wrong).sum() + 2
    assert np.linalg.norm(t_hat - t) < 1e-2 and float(geometry.rotation_error_deg(q_hat, q)) < 0.5
    noise = rng.uniform(0, 480, uv.shape)  # no pose explains these
    assert solve.pose_from_points(world, noise, CAM.K, ransac=ransac)[0] < 20


def test_a_ransac_seed_is_the_same_solve_on_the_matches_shuffled_by_it():
    rng = np.random.default_rng(1)
    t, q, world, uv, _ = correspondences(rng)
    uv = uv.copy()
    uv[::3] = rng.uniform(0, 480, (len(uv[::3]), 2))  # a third of the matches wrong: RANSAC's draw matters
    order = np.random.default_rng((7, len(world))).permutation(len(world))
    n, t7, q7 = solve.pose_from_points(world, uv, CAM.K, ransac_seed=7)
    n_ref, t_ref, q_ref = solve.pose_from_points(world[order], uv[order], CAM.K)
    assert n == n_ref and np.array_equal(t7, t_ref) and np.array_equal(q7, q_ref)
    n0, t0, _ = solve.pose_from_points(world, uv, CAM.K)  # None: the matches' own order, as before
    assert np.array_equal(solve.pose_from_points(world, uv, CAM.K, ransac_seed=None)[1], t0)
    for found in ((n, t7), (n0, t0)):  # any draw finds the pose the inliers give
        assert found[0] >= len(world) - len(world[::3]) - 2 and np.linalg.norm(found[1] - t) < 1e-2


def test_quaternion_of_rotation_vector_matches_the_rotation_matrix_path():
    import cv2

    rng = np.random.default_rng(11)
    for _ in range(20):
        rvec = rng.normal(size=3) * rng.uniform(0, 3)
        q = poses.quaternion_of_rotation_vector(rvec)
        ref = np.asarray(geometry.quat_canonical(geometry.rotmat_to_quat(cv2.Rodrigues(rvec)[0])))
        np.testing.assert_allclose(q, ref, atol=1e-6)
        assert q[0] >= 0


def test_solve_pnp_ignores_keypoints_without_points_and_fails_cleanly():
    rng = np.random.default_rng(1)
    _, _, world, uv, desc = correspondences(rng)
    valid = np.zeros(len(world), bool)
    valid[:5] = True  # fewer than PnP's minimum with points
    index = index_of(world, desc, valid=valid)
    assert solve.solve_pnp(uv, desc, index, [0], CAM.K) == (0, None, None)
    assert solve.solve_pnp(uv, None, index, [0], CAM.K) == (0, None, None)


def test_solve_pnp_solves_on_the_wide_angle_points_first_and_on_all_where_they_are_too_few():
    """Half the points triangulated from narrow rays and 30 cm off along the view: with enough wide points the
    pose is theirs (exact); with too few (under min_inliers) it comes from all of them."""
    rng = np.random.default_rng(2)
    t, q, world, uv, desc = correspondences(rng, 200)
    narrow = np.arange(200) % 2 == 1
    off = world.copy()
    off[narrow] += np.array([0.0, 0.0, 0.3], np.float32) * rng.standard_normal((int(narrow.sum()), 1)).astype(np.float32)
    angles = np.where(narrow, 3, 20).astype(np.uint8)
    index = index_of(off, desc, angles=angles)
    n, t_hat, _ = solve.solve_pnp(uv, desc, index, [0], CAM.K, min_angle_deg=12, min_inliers=30)
    assert n >= 95 and np.linalg.norm(t_hat - t) < 1e-3
    n_all, _, _ = solve.solve_pnp(uv, desc, index, [0], CAM.K, min_angle_deg=12, min_inliers=150)
    assert n_all > n  # too few wide inliers for 150: solved on all, the narrow ones' inliers counted too


def test_refine_retrieves_by_bag_of_words_and_keeps_the_head_below_min_inliers(monkeypatch):
    """Three frames of unrelated points and the query's own frame: the bag of words finds it, PnP recovers the
    pose; above the inliers found the head's pose is kept and its inliers are 0 (a count is only ever the returned
    pose's); ``solve_queries`` still says what PnP found."""
    rng = np.random.default_rng(2)
    t, q, world, uv, desc = correspondences(rng)
    others = [correspondences(rng)[2:] for _ in range(3)]  # (world, uv, desc) of other frames
    all_world = np.concatenate([o[0] for o in others] + [world])
    all_desc = np.concatenate([o[2] for o in others] + [desc])
    index = index_of(all_world, all_desc, offsets=[0, 200, 400, 600, 800])
    monkeypatch.setattr(solve, "keypoints", lambda img, n=2000: (uv, desc))  # the image's ORB, replaced by the truth
    head_t, head_q = np.zeros((1, 3), np.float32), np.array([[1.0, 0, 0, 0]], np.float32)
    db_t, db_q = np.zeros((4, 3)), np.tile([1.0, 0, 0, 0], (4, 1))
    image = np.zeros((480, 640, 3), np.uint8)
    t1, q1, n1 = solve.refine([image], head_t, head_q, index, db_t, db_q)
    np.testing.assert_allclose(t1[0], t, atol=1e-3)
    assert n1[0] > 0.8 * len(world)  # matched within vocabulary nodes: a descriptor alone in its node is not
    t2, q2, n2 = solve.refine([image], head_t, head_q, index, db_t, db_q,
                                  settings=PnPSettings(min_inliers=int(n1[0]) + 1))
    np.testing.assert_array_equal(t2, head_t)
    np.testing.assert_array_equal(q2, head_q)
    assert n2[0] == 0
    solved = solve.solve_queries([image], 1, index, db_t, db_q, settings=PnPSettings(min_inliers=int(n1[0]) + 1))[0]
    assert (solved.found, solved.localized, solved.inliers, solved.retrieved) == (n1[0], False, 0, 3)
    # the model's candidates instead: a wrong frame gives nothing, and without candidates it is refused
    _, _, n3 = solve.refine([image], head_t, head_q, index, db_t, db_q, candidates=np.array([[0]]),
                                settings=PnPSettings(retrieval="descriptor", candidates=1))
    assert n3[0] < 30
    with pytest.raises(LocalizeError, match="PnP retrieval 'descriptor' needs the model's candidates"):
        solve.refine([image], head_t, head_q, index, db_t, db_q, settings=PnPSettings(retrieval="descriptor"))


def test_a_pose_on_a_moved_map_is_taken_back_to_the_given_frame(monkeypatch):
    """Points stored in a map frame D away from the given poses' (as an adjusted triangulation leaves them), each
    frame's correction ``T_given T_map^-1 = D^-1``: PnP's pose is D T, and ``correction_frames`` takes it back to T;
    with 0 it stays D T; identity corrections change nothing. ``to_given_frame`` against the matrix product."""
    rng = np.random.default_rng(8)
    t, q, world, uv, desc = correspondences(rng)
    d = np.eye(4)
    d[:3, :3] = np.asarray(geometry.quat_to_rotmat(geometry.quat_normalize(np.array([1.0, 0.02, -0.03, 0.01]))))
    d[:3, 3] = [0.05, -0.03, 0.02]
    moved_world = (world.astype(np.float64) @ d[:3, :3].T + d[:3, 3]).astype(np.float32)
    index = dataclasses.replace(index_of(moved_world, desc), corrections=np.linalg.inv(d)[None])
    monkeypatch.setattr(solve, "keypoints", lambda img, n=2000: (uv, desc))
    head = np.zeros((1, 3), np.float32), np.array([[1.0, 0, 0, 0]], np.float32)
    db = (np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]))
    image = [np.zeros((480, 640, 3), np.uint8)]
    t1, q1, n1 = solve.refine(image, *head, index, *db)
    assert n1[0] > 150 and np.linalg.norm(t1[0] - t) < 1e-3 and float(geometry.rotation_error_deg(q1[0], q)) < 0.05
    t0, q0, _ = solve.refine(image, *head, index, *db, settings=PnPSettings(correction_frames=0))
    np.testing.assert_allclose(t0[0], d[:3, :3] @ t + d[:3, 3], atol=1e-3)  # the pose in the map's frame
    plain = solve.refine(image, *head, dataclasses.replace(index, corrections=np.eye(4)[None]), *db)
    np.testing.assert_array_equal(plain[0], t0)
    r = poses.rotation_of_quaternion(q)
    np.testing.assert_allclose(r, np.asarray(geometry.quat_to_rotmat(q)), atol=1e-6)
    c = np.stack([np.linalg.inv(d), np.linalg.inv(d)])
    tt, qq = solve.to_given_frame(t, q, c, np.array([0, 1]))
    want = np.linalg.inv(d) @ np.block([[r, t[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]])
    np.testing.assert_allclose(tt, want[:3, 3], atol=1e-9)
    np.testing.assert_allclose(poses.rotation_of_quaternion(qq), want[:3, :3], atol=1e-6)


def test_keypoints_computed_apart_give_the_same_poses_and_their_count_is_checked(monkeypatch):
    """``query_keypoints`` then ``refine(..., query_features=...)`` (what ``Localizer`` does while the device
    computes the head's pose) is ``refine`` alone, to the bit; a None entry is computed there; a wrong count is refused."""
    rng = np.random.default_rng(3)
    t, q, world, uv, desc = correspondences(rng)
    index = index_of(world, desc)
    calls = []
    monkeypatch.setattr(solve, "keypoints", lambda img, n=2000: (calls.append(n), (uv, desc))[1])
    head = np.zeros((2, 3), np.float32), np.tile(np.float32([1, 0, 0, 0]), (2, 1))
    images = [np.zeros((480, 640, 3), np.uint8)] * 2
    alone = solve.refine(images, *head, index, np.zeros((1, 3)), head[1][:1])
    given = solve.query_keypoints(images)
    assert len(calls) == 4
    apart = solve.refine(images, *head, index, np.zeros((1, 3)), head[1][:1], query_features=given)
    mixed = solve.refine(images, *head, index, np.zeros((1, 3)), head[1][:1], query_features=[given[0], None])
    assert len(calls) == 5  # only the None entry computed again
    for a, b, c in zip(alone, apart, mixed):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    assert alone[2][0] > 0
    with pytest.raises(LocalizeError, match=r"^1 query keypoint sets for 2 queries$"):
        solve.refine(images, *head, index, np.zeros((1, 3)), head[1][:1], query_features=given[:1])


def test_the_second_pass_matches_the_second_candidates_frames_nearest_the_first_pose(monkeypatch):
    """The first pose's nearest frames, as many as ``second_candidates`` (the database's by its points where
    None, at most the database's frames), are solved again; the matches by projection then take the
    ``guided_frames`` nearest the pose (none asked for without rounds)."""
    rng = np.random.default_rng(5)
    t, q, world, uv, desc = correspondences(rng)
    others = [correspondences(rng)[2:] for _ in range(5)]
    index = index_of(np.concatenate([o[0] for o in others] + [world]), np.concatenate([o[2] for o in others] + [desc]),
                     offsets=np.arange(0, 1201, 200))
    monkeypatch.setattr(solve, "keypoints", lambda img, n=2000: (uv, desc))
    asked = []
    nearest = solve.nearest_by_pose
    monkeypatch.setattr(solve, "nearest_by_pose", lambda *a: asked.append(a[-1]) or nearest(*a))
    db_t, db_q = rng.normal(size=(6, 3)), np.tile([1.0, 0, 0, 0], (6, 1))
    head = np.zeros((1, 3), np.float32), np.array([[1.0, 0, 0, 0]], np.float32)
    image = np.zeros((480, 640, 3), np.uint8)
    for settings, k in ((PnPSettings(candidates=1), [3, 2]), (PnPSettings(candidates=1, second_candidates=4), [4, 2]),
                        (PnPSettings(candidates=1, second_candidates=9), [6, 2]),
                        (PnPSettings(candidates=1, guided_frames=5), [3, 5]),
                        (PnPSettings(candidates=1, guided_rounds=()), [3])):
        asked.clear()
        t1, _, n1 = solve.refine([image], *head, index, db_t, db_q, settings=settings)
        assert asked == k and n1[0] >= 30
        np.testing.assert_allclose(t1[0], t, atol=1e-3)


def test_candidates_and_min_inliers_follow_the_database_points(monkeypatch):
    """Left None, the settings are BY_POINTS' for the index's points: 25 exact correspondences are too few for a
    database with depth (30) and enough for triangulated points (20); explicit values are kept."""
    assert PnPSettings().for_points("database depth") == PnPSettings(candidates=3, min_inliers=30, second_candidates=3)
    for kind in ("triangulated points", "depth and triangulated points"):
        assert PnPSettings().for_points(kind) == PnPSettings(candidates=5, min_inliers=20, second_candidates=5)
    mine = PnPSettings(candidates=2, min_inliers=7, second_candidates=4)
    assert mine.for_points("triangulated points") == mine
    with pytest.raises(LocalizeError, match=r"PnP second_candidates must be an integer >= 1, got 0"):
        PnPSettings(second_candidates=0).check()
    rng = np.random.default_rng(21)
    t, q, world, uv, desc = correspondences(rng, 25)
    monkeypatch.setattr(solve, "keypoints", lambda img, n=2000: (uv, desc))
    head_t, head_q = np.zeros((1, 3), np.float32), np.array([[1.0, 0, 0, 0]], np.float32)
    one = dict(candidates=np.array([[0]]), settings=PnPSettings(retrieval="descriptor", second_pass=False))
    image = np.zeros((480, 640, 3), np.uint8)
    with_depth = index_of(world, desc)
    t1, _, n1 = solve.refine([image], head_t, head_q, with_depth, np.zeros((1, 3)), head_q, **one)
    assert n1[0] == 0 and np.array_equal(t1, head_t)  # 25, under 30: the head's pose, and no inliers claimed
    triangulated = dataclasses.replace(with_depth, sources=np.array([solve.TRIANGULATED], np.uint8),
                                       angles=np.full(25, 20, np.uint8))
    t2, _, n2 = solve.refine([image], head_t, head_q, triangulated, np.zeros((1, 3)), head_q, **one)
    assert n2[0] == 25 and np.linalg.norm(t2[0] - t) < 1e-3  # at least 20: PnP's pose


def test_pose_from_guess_refines_a_nearby_pose_on_the_matches_it_explains():
    """From a pose 2 cm and 0.3 deg off, exact correspondences with a quarter of them wrong: the true pose, the
    wrong matches not counted; a guess that explains fewer than 6 matches gives nothing."""
    rng = np.random.default_rng(21)
    t, q, world, uv, _ = correspondences(rng, 200)
    bad = uv.copy()
    bad[::4] += rng.uniform(40, 80, (50, 2)).astype(np.float32)
    dq = np.asarray(geometry.quat_normalize(q + np.array([0.0, 0.002, -0.001, 0.001])))
    n, t_hat, q_hat = solve.pose_from_guess(world, bad, CAM.K, t + np.array([0.02, 0.0, -0.01]), dq)
    assert n == 150
    np.testing.assert_allclose(t_hat, t, atol=1e-4)
    assert float(geometry.rotation_error_deg(q_hat, q)) < 0.01
    assert solve.pose_from_guess(world, uv + 50.0, CAM.K, t, q) == (0, None, None)


def test_guided_pose_finds_the_matches_the_ratio_test_refuses():
    """Repeated texture: 150 of the database frame's 200 keypoints with points have a twin elsewhere in the frame
    (a keypoint of the same descriptor, without a point), so Lowe's test refuses them and the solve rests on the
    other 50; matches by projection look only where the points project and find all in the image, and the pose is kept
    only where they have at least the solve's inliers (rounds () or a solve under the minimum: the solve as it
    was)."""
    rng = np.random.default_rng(22)
    t, q, world, uv, desc = correspondences(rng, 200)
    rep = np.arange(len(uv)) >= 50
    index = index_of(np.concatenate([world, np.zeros_like(world[rep])]), np.concatenate([desc, desc[rep]]),
                     valid=np.arange(200 + int(rep.sum())) < 200)
    found = solve.solve_pnp(uv, desc, index, [0], CAM.K)
    assert found[0] == 50
    noisy = (found[0], found[1] + np.array([0.01, 0.0, 0.0]), found[2])
    n, t_hat, q_hat = solve.guided_pose(uv, desc, index, [0], CAM, noisy)
    seen = (uv[:, 0] >= -0.5) & (uv[:, 0] < 639.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < 479.5)
    assert n == seen.sum() > 100  # every point that projects into the image
    np.testing.assert_allclose(t_hat, t, atol=1e-4)
    assert float(geometry.rotation_error_deg(q_hat, q)) < 0.01
    assert solve.guided_pose(uv, desc, index, [0], CAM, noisy, rounds=()) is noisy
    assert solve.guided_pose(uv, desc, index, [0], CAM, noisy, min_inliers=51) is noisy


def test_nearest_by_pose_matches_a_slow_reference():
    rng = np.random.default_rng(12)
    db_t = rng.normal(size=(40, 3))
    db_q = np.stack([random_pose(rng)[1] for _ in range(40)])
    t, q = random_pose(rng)
    score = [float(np.linalg.norm(db_t[i] - t)) / 0.1 + float(geometry.rotation_error_deg(db_q[i], q)) / 10 for i in range(40)]
    np.testing.assert_array_equal(solve.nearest_by_pose(t, q, db_t, db_q, 5), np.argsort(score)[:5])


def test_guided_rounds_are_read_from_a_flag_and_written_back():
    assert solve.parse_guided_rounds("10:100,3:64") == solve.GUIDED_ROUNDS == ((10, 100), (3, 64))
    assert solve.parse_guided_rounds(" None ") == () and solve.format_guided_rounds(()) == "none"
    assert solve.format_guided_rounds(solve.parse_guided_rounds("2.5:60")) == "2.5:60"
    with pytest.raises(LocalizeError) as e:
        solve.parse_guided_rounds("10")
    assert str(e.value) == "PnP guided rounds must be 'RADIUS:BITS,...' (e.g. '10:100,3:64') or 'none', got '10'"


@pytest.mark.parametrize("settings, message", [
    (PnPSettings(retrieval="thumbnail"), "PnP retrieval must be 'bow' or 'descriptor', got 'thumbnail'"),
    (PnPSettings(candidates=0), "PnP candidates must be an integer >= 1, got 0"),
    (PnPSettings(min_inliers=2.5), "PnP min_inliers must be an integer >= 1, got 2.5"),
    (PnPSettings(min_angle_deg=200), "PnP min_angle_deg must be an integer in [0, 180], got 200"),
    (PnPSettings(ransac_seed=-1), "PnP ransac_seed must be None or an integer >= 0, got -1"),
    (PnPSettings(ransac_seed=True), "PnP ransac_seed must be None or an integer >= 0, got True"),
    (PnPSettings(correction_frames=-1), "PnP correction_frames must be an integer in [0, 100000], got -1"),
    (PnPSettings(query_features=99999999999), "PnP query_features must be at most 100000, got 99999999999"),
    (PnPSettings(guided_rounds=((10, 300),)),
     "PnP guided_rounds must be (radius px > 0, Hamming bits in [0, 256]) pairs, got ((10, 300),)"),
    (PnPSettings(guided_frames=0), "PnP guided_frames must be an integer >= 1, got 0"),
    (PnPSettings(ransac="magsac"), "PnP ransac must be one of usac, classic, got 'magsac'"),
    (PnPSettings(guided_rounds=(10, 100)),
     "PnP guided_rounds must be (radius px > 0, Hamming bits in [0, 256]) pairs, got (10, 100)"),
])
def test_pnp_settings_are_checked(settings, message):
    with pytest.raises(LocalizeError) as e:
        settings.check()
    assert str(e.value) == message


def test_a_query_of_another_aspect_is_refused_and_a_database_without_points_too(monkeypatch):
    rng = np.random.default_rng(13)
    _, _, world, uv, desc = correspondences(rng)
    monkeypatch.setattr(solve, "keypoints", lambda img, n=2000: (uv, desc))
    index = index_of(world, desc)
    head_t, head_q = np.zeros((1, 3), np.float32), np.array([[1.0, 0, 0, 0]], np.float32)
    db = (np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]))
    with pytest.raises(LocalizeError) as e:
        solve.refine([np.zeros((480, 480, 3), np.uint8)], head_t, head_q, index, *db)
    assert str(e.value) == ("image 480x480 does not have its camera's aspect (640x480): give the query its "
                            "own intrinsics (a crop or a rotated photo is another camera)")
    empty = index_of(world, desc, valid=np.zeros(len(world), bool))
    assert empty.point_kind == "none" and "PnP cannot localize against this database" in empty.report()
    with pytest.raises(LocalizeError, match="the database's geometry has no 3-D points"):
        solve.refine([np.zeros((480, 640, 3), np.uint8)], head_t, head_q, empty, *db)


def test_refine_uses_each_querys_own_camera(monkeypatch):
    """One camera per query (a capture with per-image intrinsics): None means the database's scene camera, a
    wrong one gives a wrong pose, and a list of the wrong length is refused."""
    rng = np.random.default_rng(6)
    t, q, world, uv, desc = correspondences(rng)
    monkeypatch.setattr(solve, "keypoints", lambda img, n=2000: (uv, desc))
    head_t, head_q = np.zeros((2, 3), np.float32), np.tile(np.array([1.0, 0, 0, 0], np.float32), (2, 1))
    images = [np.zeros((480, 640, 3), np.uint8)] * 2
    other = Intrinsics(400.0, 400.0, 320.0, 240.0, 640, 480)
    db = (np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]))
    t_hat, _, _ = solve.refine(images, head_t, head_q, index_of(world, desc), *db, intrinsics=[None, other],
                                   settings=PnPSettings(min_inliers=1))
    np.testing.assert_allclose(t_hat[0], t, atol=1e-3)
    assert np.linalg.norm(t_hat[1] - t) > 0.05
    with pytest.raises(LocalizeError, match="1 query intrinsics for 2 queries"):
        solve.refine(images, head_t, head_q, index_of(world, desc), *db, intrinsics=[None])


def test_refine_leaves_rows_without_an_image_to_the_head(monkeypatch):
    """A None image (a batch's padding row) is not refined: the head's pose, 0 inliers, no keypoints computed."""
    rng = np.random.default_rng(7)
    _, _, world, uv, desc = correspondences(rng)
    calls = []
    monkeypatch.setattr(solve, "keypoints", lambda img, n=2000: calls.append(1) or (uv, desc))
    head_t, head_q = np.ones((2, 3), np.float32), np.tile(np.array([1.0, 0, 0, 0], np.float32), (2, 1))
    t, q, n = solve.refine([np.zeros((480, 640, 3), np.uint8), None], head_t, head_q, index_of(world, desc),
                               np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]))
    assert len(calls) == 1 and n[1] == 0 and n[0] > 0.8 * len(world)
    np.testing.assert_array_equal(t[1], head_t[1])
    np.testing.assert_array_equal(q[1], head_q[1])


def test_lift_reads_depth_along_the_colour_cameras_ray():
    """Colour camera 525 px, depth camera 585 px (7-Scenes): a wall 2 m away lifts every colour keypoint onto
    the colour camera's ray at 2 m, and an invalid depth pixel gives no point."""
    depth = np.full((480, 640), 2.0, np.float32)
    depth[:, :10] = 0.0
    uv = np.array([[320.0, 240.0], [100.0, 50.0], [600.0, 400.0], [2.0, 240.0]], np.float32)
    ok, world = solve.lift(uv, depth, SEVEN_SCENES_COLOR_INTRINSICS, SEVEN_SCENES_INTRINSICS, np.eye(4))
    k = SEVEN_SCENES_COLOR_INTRINSICS
    ray = np.stack([(uv[:, 0] - k.cx) / k.fx, (uv[:, 1] - k.cy) / k.fy, np.ones(4)], 1) * 2.0
    np.testing.assert_array_equal(ok, [True, True, True, False])
    np.testing.assert_allclose(world, ray[:3], atol=1e-5)


def small_db(geo):
    n = len(geo)
    return Database(np.zeros((n, 4), np.float32), np.zeros((n, 3)), np.tile([1.0, 0, 0, 0], (n, 1)),
                    [f"seq-01/frame-{i:06d}" for i in range(n)], "s", "fp", geometry=geo)


def geo_of_three(rng):
    _, _, world, _, desc = correspondences(rng, 50)
    valid = rng.random(50) > 0.3
    return index_of(world, desc, offsets=[0, 20, 20, 50], valid=valid)


def test_database_geometry_round_trip(tmp_path):
    geo = geo_of_three(np.random.default_rng(3))
    small_db(geo).save(tmp_path / "db.npz")
    back = Database.load(tmp_path / "db.npz").geometry
    for field in ("offsets", "descriptors", "points", "valid", "words", "sources", "angles"):
        np.testing.assert_array_equal(getattr(back, field), getattr(geo, field))
    for a, b in zip(back.vocabulary.centers, geo.vocabulary.centers):
        np.testing.assert_array_equal(a, b)
    assert back.intrinsics == geo.intrinsics and back.format == solve.FORMAT
    d, p, v, a = back.frame(1)
    assert d.shape == (0, 32) and p.shape == (0, 3) and v.shape == (0,) and a.shape == (0,)
    np.testing.assert_array_equal(back.bow.scores(geo.words[:20]), geo.bow.scores(geo.words[:20]))


@pytest.mark.parametrize("change, message", [
    (lambda g: {"offsets": np.array([0, 20, 10, 50])}, "geometry offsets must be 4 non-decreasing integers"),
    (lambda g: {"descriptors": np.zeros((50, 16), np.uint8)}, "geometry descriptors must be uint8 (M, 32) ORB, got uint8 (50, 16)"),
    (lambda g: {"points": np.full((50, 3), np.nan, np.float32)}, "geometry points must be 50 finite float (x, y, z)"),
    (lambda g: {"points": g.points * 1e30}, "geometry points reach"),
    (lambda g: {"valid": np.ones(50, np.uint8)}, "geometry valid must be 50 booleans, got uint8 (50,)"),
    (lambda g: {"valid": np.ones(50, bool), "points": np.where(g.valid[:, None], g.points, 0)},
     "keypoints whose points are unset (0, 0, 0)"),
    (lambda g: {"words": g.words + 5000}, "geometry words must be 50 integers in [0, 4096)"),
    (lambda g: {"sources": np.array([0, 7, 1], np.uint8)}, "geometry sources must be 3 codes 0 / 1 / 2"),
    (lambda g: {"vocabulary": Vocabulary([g.vocabulary.centers[0][:10]] + g.vocabulary.centers[1:])},
     "vocabulary level 0 must be uint8 (64, 32)"),
    (lambda g: {"angles": np.full(50, 200, np.uint8)}, "geometry angles must be 50 uint8 degrees in [0, 180], got uint8 (50,)"),
    (lambda g: {"format": "orb-2000-w640/bow-v2"},
     "geometry format 'orb-2000-w640/bow-v2', this version reads 'orb-2000-w640/bow-v3' (rebuild it"),
    (lambda g: {"corrections": np.tile(np.eye(4) * 2, (3, 1, 1))}, "geometry corrections must be 3 finite rigid 4x4 "
     "transforms, got float64 (3, 4, 4)"),
    (lambda g: {"corrections": np.zeros((2, 4, 4))}, "geometry corrections must be 3 finite rigid 4x4 transforms"),
])
def test_database_geometry_bad_input_names_the_file(tmp_path, change, message):
    geo = geo_of_three(np.random.default_rng(4))
    path = tmp_path / "db.npz"
    small_db(dataclasses.replace(geo, **change(geo))).save(path)
    with pytest.raises(LocalizeError) as e:
        Database.load(path)
    assert str(e.value).startswith(f"{path}: ") and message in str(e.value)


def test_database_geometry_arrays_without_meta_are_refused(tmp_path):
    path = tmp_path / "db.npz"
    small_db(geo_of_three(np.random.default_rng(5))).save(path)
    z = dict(np.load(path))
    meta = z["meta"].tobytes().decode().replace('"geometry"', '"geometry_old"')
    z["meta"] = np.frombuffer(meta.encode(), np.uint8)
    np.savez(path, **z)
    with pytest.raises(LocalizeError, match="geometry arrays and meta 'geometry' .* must come together"):
        Database.load(path)


def test_pnp_on_real_7scenes_frames_beats_the_neighbour(sample_root):
    """Real RedKitchen frames 20-50 frames apart, their keypoints lifted with their depth: each seq-01 frame
    against its two neighbours in the sequence (given as the candidates; one pass, as the frame itself is in the
    database). PnP finds the frame's pose far closer than the neighbour's own pose."""
    sc = load_scene(sample_root, "redkitchen")
    frames = sorted([f for f in sc.train + sc.test if f.sequence == "seq-01"], key=lambda f: f.index)
    geo = solve.build_geometry(frames, sc.color_camera, sc.intrinsics, progress=False)
    assert len(geo) == len(frames) and geo.point_kind == "database depth" and geo.valid.mean() > 0.5
    db_t, db_q = np.stack([f.t for f in frames]), np.stack([f.q for f in frames])
    one_pass = PnPSettings(retrieval="descriptor", candidates=2, second_pass=False)
    errs, base = [], []
    for i in range(1, len(frames) - 1):
        ref = frames[i - 1]
        t, q, n = solve.refine([load_color(frames[i].color_path)], ref.t[None], ref.q[None], geo, db_t, db_q,
                                   candidates=np.array([[i - 1, i + 1]]), settings=one_pass)
        errs.append(float(np.linalg.norm(t[0] - frames[i].t)))
        base.append(float(np.linalg.norm(ref.t - frames[i].t)))
    assert np.median(errs) < 0.5 * np.median(base), (errs, base)


def test_a_mixed_database_corrects_only_its_triangulated_frames(sample_root, tmp_path):
    """Real frames, every other one without its depth: the frames with depth keep the identity (their points are
    in the given poses' frame), the triangulated ones carry the adjustment's rigid corrections, and the database
    file keeps them."""
    sc = load_scene(sample_root, "redkitchen")
    frames = sorted(sc.train + sc.test, key=lambda f: (f.sequence, f.index))
    frames = [f if i % 2 else dataclasses.replace(f, depth_path=None) for i, f in enumerate(frames)]
    geo = solve.build_geometry(frames, sc.color_camera, sc.intrinsics, progress=False)
    assert geo.point_kind == "depth and triangulated points"
    depth, tri = geo.sources == DEPTH, geo.sources == solve.TRIANGULATED
    assert depth.any() and tri.any()
    np.testing.assert_array_equal(geo.corrections[depth], np.tile(np.eye(4), (int(depth.sum()), 1, 1)))
    moved = ~np.all(np.isclose(geo.corrections[tri], np.eye(4), atol=1e-9), axis=(1, 2))
    assert moved.any()  # the adjustment moved the cameras the triangulated points agree with
    geo.check(len(frames), "mixed")  # rigid transforms, as the file's reader demands
    path = tmp_path / "db.npz"
    small_db(geo).save(path)
    np.testing.assert_array_equal(Database.load(path).geometry.corrections, geo.corrections)


def test_build_db_geometry_refuses_frames_that_do_not_fit_their_cameras(sample_root, tmp_path):
    """A colour frame of another size than its camera, a depth map of another size than its camera: refused in one
    line naming the file (evaluate and make-pairs refuse exactly these), not lifted with a wrong camera."""
    import shutil

    import cv2

    from distillpose_jax.data.sevenscenes import DatasetError

    shutil.copytree(sample_root / "redkitchen", tmp_path / "redkitchen")
    sc = load_scene(tmp_path, "redkitchen")
    f = sc.train[0]
    cv2.imwrite(f.color_path, cv2.imread(f.color_path)[:, :600])
    with pytest.raises(DatasetError) as e:
        solve.build_geometry(sc.train[:2], sc.color_camera, sc.intrinsics, progress=False)
    assert str(e.value) == f"{f.color_path}: colour image is 600x480, the scene's intrinsics say 640x480"
    g = sc.train[1]
    cv2.imwrite(g.depth_path, cv2.imread(g.depth_path, cv2.IMREAD_UNCHANGED)[::2, ::2])
    with pytest.raises(LocalizeError) as e:
        solve.build_geometry(sc.train[1:2], sc.color_camera, sc.intrinsics, progress=False)
    assert str(e.value) == f"{g.depth_path}: depth is 320x240, its camera says 640x480"


def test_smallest_is_a_stable_argsort_prefix():
    """``solve.smallest`` against ``np.argsort(kind="stable")[:k]`` (its slow reference), ties and NaN-free
    repeats included, for every k."""
    rng = np.random.default_rng(0)
    for values in (rng.normal(size=500), rng.integers(0, 5, 500).astype(float), np.zeros(300), -rng.random(1000)):
        for k in (1, 2, 3, 10, 74, 75, 76, 299, 1000):
            np.testing.assert_array_equal(solve.smallest(values, k), np.argsort(values, kind="stable")[:k])


def _ranked_by_bow_slow(scores, k, db_t, db_q, m):
    """``solve.ranked_by_bow``'s slow reference: per candidate of the best m by score, a loop over the others."""
    top = list(np.argsort(-scores, kind="stable")[:max(m, k)])
    group = []
    for a in top:
        total = 0.0
        for b in top:
            angle = np.degrees(2 * np.arccos(min(1.0, abs(float(db_q[a] @ db_q[b])))))
            if np.linalg.norm(db_t[a] - db_t[b]) < solve.GROUP_M and angle < solve.GROUP_DEG:
                total += float(scores[b])
        group.append(total)
    return np.array(top)[np.argsort(-np.array(group), kind="stable")[:k]]


def test_ranked_by_bow_against_a_slow_reference_and_by_score_without_groups():
    rng = np.random.default_rng(3)
    n = 400
    db_t = rng.uniform(0, 3, (n, 3))
    db_q = rng.normal(size=(n, 4)) * [4, 1, 1, 1]
    db_q /= np.linalg.norm(db_q, axis=1, keepdims=True)
    for scores in (rng.random(n), rng.integers(0, 4, n).astype(float)):
        for k, m in ((1, 30), (3, 30), (10, 5), (3, 400)):
            np.testing.assert_array_equal(solve.ranked_by_bow(scores, k, db_t, db_q, m),
                                          _ranked_by_bow_slow(scores, k, db_t, db_q, m))
        np.testing.assert_array_equal(solve.ranked_by_bow(scores, 3, db_t, db_q, 0), solve.smallest(-scores, 3))


def test_ranked_by_bow_puts_a_place_several_frames_see_before_one_frame_elsewhere():
    """Three frames 10 cm apart scoring 0.3 each outrank one frame 100 m away scoring 0.5 (and by score alone it is
    first); a fourth frame near the three but turned 90 degrees is not in their group."""
    db_t = np.array([[100.0, 0, 0], [0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0.05, 0, 0]])
    turned = np.array([np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0])
    db_q = np.array([[1.0, 0, 0, 0]] * 4 + [turned])
    scores = np.array([0.5, 0.3, 0.3, 0.3, 0.45])
    assert solve.ranked_by_bow(scores, 1, db_t, db_q, 0)[0] == 0
    ranked = solve.ranked_by_bow(scores, 5, db_t, db_q, 30)
    assert ranked.tolist()[:3] == [1, 2, 3] and set(ranked.tolist()[3:]) == {0, 4}
