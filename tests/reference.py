"""Slow, obviously correct reference implementations that tests compare the fast paths with."""

import jax.numpy as jnp
import numpy as np

from distillpose_jax import geometry
from distillpose_jax.inference import preprocess


def slow_localize(model, db, image):
    """Explicit loop: encode, scan every database entry, P1, compose."""
    f_q = np.asarray(model.embed(preprocess(image, model.image_size)))[0]
    best, best_d = -1, np.inf
    for i, d in enumerate(db.descriptors):
        dist = np.sqrt(np.sum((d - f_q) ** 2))
        if dist < best_d:
            best, best_d = i, dist
    t_rel, q_rel = model.relative(jnp.asarray(db.descriptors[best : best + 1]), jnp.asarray(f_q[None]))
    t = db.t[best] + np.asarray(t_rel)[0]
    q = np.asarray(geometry.quat_mul(db.q[best], geometry.quat_normalize(np.asarray(q_rel)[0])))
    return t, q, best, best_d


def assert_localize_matches_reference(model, db, imgs):
    """``localize`` on each image and on the stack equals ``slow_localize``; returns (last single, batched)."""
    from distillpose_jax import localize, localize_batch

    batched = localize_batch(np.stack(imgs), db)
    for i, img in enumerate(imgs):
        t, q, idx, dist = slow_localize(model, db, img)
        single = localize(img, db)
        for p, j in ((single, None), (batched, i)):
            pick = (lambda a: a) if j is None else (lambda a, j=j: a[j])
            assert int(pick(p.index)) == idx and pick(p.name) == db.names[idx]
            np.testing.assert_allclose(pick(p.distance), dist, rtol=1e-4, atol=1e-4)
            np.testing.assert_allclose(pick(p.t), t, atol=1e-4)
            assert float(geometry.rotation_error_deg(pick(p.q), q)) < 0.05
    return single, batched


def rescale_sequence(scene_dir, sequence, factor):
    """Rewrite every frame of one sequence at 1/factor of its size with its own, scaled camera (as one camera
    per image gives): colour, depth and frame-XXXXXX.intrinsics.json."""
    import cv2

    from distillpose_jax.data.cameras import read_intrinsics, write_frame_intrinsics

    intr = read_intrinsics(scene_dir)
    w, h = intr.width // factor, intr.height // factor
    for color in sorted((scene_dir / sequence).glob("*.color.png")):
        stem = str(color)[: -len(".color.png")]
        cv2.imwrite(str(color), cv2.resize(cv2.imread(str(color)), (w, h), interpolation=cv2.INTER_AREA))
        depth = cv2.imread(f"{stem}.depth.png", cv2.IMREAD_UNCHANGED)
        cv2.imwrite(f"{stem}.depth.png", cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST))
        write_frame_intrinsics(stem, intr.scaled(w, h))
    return intr.scaled(w, h)


def crop_sequence(scene_dir, sequence, x0, y0, width, height):
    """Rewrite every frame of one sequence as a crop (another principal point and field of view, the same focal
    length) with its own camera file: what a per-image camera that is not a rescaling of the scene's looks like."""
    import cv2

    from distillpose_jax.data.cameras import Intrinsics, read_intrinsics, write_frame_intrinsics

    intr = read_intrinsics(scene_dir)
    for color in sorted((scene_dir / sequence).glob("*.color.png")):
        stem = str(color)[: -len(".color.png")]
        cv2.imwrite(str(color), cv2.imread(str(color))[y0:y0 + height, x0:x0 + width])
        depth = cv2.imread(f"{stem}.depth.png", cv2.IMREAD_UNCHANGED)
        cv2.imwrite(f"{stem}.depth.png", depth[y0:y0 + height, x0:x0 + width])
        write_frame_intrinsics(stem, Intrinsics(intr.fx, intr.fy, intr.cx - x0, intr.cy - y0, width, height))


def slow_native_overlap(scene, a, c, stride):
    """theta(a -> c) on each frame's own camera and image size: a's depth sampled on its own grid, projected
    with c's K into c's own image (the reference for mining's common-grid path)."""
    from distillpose_jax.data.sevenscenes import load_depth

    ka, kc = scene.frame_intrinsics(a), scene.frame_intrinsics(c)
    d = load_depth(a.depth_path)[::stride, ::stride]
    return float(geometry.overlap_from_sampled_depth(jnp.asarray(d), jnp.asarray(a.pose, jnp.float32),
                                              jnp.asarray(c.pose, jnp.float32), jnp.asarray(ka.K, jnp.float32),
                                              kc.image_size, stride, jnp.asarray(kc.K, jnp.float32)))
