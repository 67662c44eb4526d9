"""Localize with only numpy and onnxruntime (no JAX): copy this file next to an ``bin/export`` folder.

    python onnx_localize.py EXPORT_DIR DB.npz image.png      # needs opencv-python-headless for reading images
    python onnx_localize.py --int8 EXPORT_DIR DB.npz image.png   # the int8 encoder (bin/export --int8)
    python onnx_localize.py --refine pnp EXPORT_DIR DB.npz image.png  # PnP on a bin/build-db --geometry database

``--refine pnp`` is the library's own refinement (``pnp.solve.refine``: the same bag of words, ORB
matching, PnP and settings as ``bin/localize --refine pnp``), so it needs the package beside ONNX Runtime and
OpenCV, without JAX: ``pip install --no-deps distillpose_jax`` (or the source folder on ``PYTHONPATH``). Each
image is solved with its own ``STEM.intrinsics.json`` where it has one, else ``--intrinsics FILE``, else the
database's camera; the printed line ends with the PnP inliers (0: the head's pose was kept).

Same pipeline as ``distillpose_jax.localize``: resize (INTER_AREA) to the model size, encode, L2 nearest
neighbour over the database descriptors, the head on [f_db, f_q], compose with the neighbour's pose
(world frame: t = t_db + t_rel, q = q_db q_rel; camera frame: t = t_db + R_db t_rel). From the command line a
bad export, database or image is one line ``error: ...`` (exit status 2; the other images are still localized).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def quat_mul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])


def rotate(q, v):
    w, x, y, z = q
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    return r @ v


class OnnxLocalizer:
    def __init__(self, export_dir: str | Path, db_path: str | Path, encoder: str = "encoder.onnx"):
        import onnxruntime as ort

        d = Path(export_dir)
        for name in ("model.json", encoder, "head.onnx"):
            if not (d / name).is_file():
                hint = " (bin/export --int8 writes it)" if name.endswith(".int8.onnx") else " (bin/export writes it)"
                raise ValueError(f"{d / name}: not found{hint}")
        self.meta = json.loads((d / "model.json").read_text())
        self.enc = ort.InferenceSession(str(d / encoder), providers=["CPUExecutionProvider"])
        self.head = ort.InferenceSession(str(d / "head.onnx"), providers=["CPUExecutionProvider"])
        with np.load(db_path) as z:
            db_meta = json.loads(z["meta"].tobytes().decode())
            self.desc, self.t, self.q = z["descriptors"], z["t"], z["q"]
        if db_meta["fingerprint"] == "none":
            raise ValueError(f"{db_path} was built without a model (geometry only): localize it with bin/localize --db, "
                             "or build one with bin/build-db --workdir for this export")
        if db_meta["fingerprint"] != self.meta["fingerprint"]:
            raise ValueError(f"{db_path} was built by model {db_meta['fingerprint']}, the export is {self.meta['fingerprint']}")
        for name, sess in ((encoder, self.enc), ("head.onnx", self.head)):  # each file records its model (bin/export)
            found = sess.get_modelmeta().custom_metadata_map.get("distillpose_fingerprint")
            if found != self.meta["fingerprint"]:
                raise ValueError(f"{d / name} was exported from model {found}, model.json names {self.meta['fingerprint']}; "
                                 "export again with bin/export")
        self.names = db_meta["names"]
        self.sq = np.sum(self.desc * self.desc, 1)
        self.db_path, self.db_meta, self.geometry = str(db_path), db_meta, None

    def load_geometry(self):
        """The database's geometry block, read and checked by the library (``GeometryIndex.from_arrays``)."""
        try:
            from distillpose_jax.pnp.index import GeometryIndex, file_arrays
        except ModuleNotFoundError as e:
            raise ValueError(f"--refine pnp needs the distillpose_jax package (pip install --no-deps distillpose_jax; "
                             f"it runs on OpenCV and numpy, not JAX): {e}") from None
        if "geometry" not in self.db_meta:
            raise ValueError(f"{self.db_path}: --refine pnp needs a database built with bin/build-db --geometry")
        with np.load(self.db_path) as z:
            arrays = file_arrays(z)
        self.geometry = GeometryIndex.from_arrays(arrays, self.db_meta["geometry"], len(self.names), self.db_path)
        if self.geometry.point_kind == "none":
            raise ValueError(f"{self.db_path}: {self.geometry.report()}")
        return self.geometry

    def refine(self, rgb: np.ndarray, t: np.ndarray, q: np.ndarray, intrinsics=None):
        """(t, q, inliers): PnP against the database's 3-D points from the full-resolution ``rgb``
        (``pnp.solve.refine``); (t, q) stay where PnP has too few inliers."""
        from distillpose_jax.pnp import solve

        geo = self.geometry or self.load_geometry()
        t2, q2, n = solve.refine([rgb], np.asarray(t)[None], np.asarray(q)[None], geo, self.t, self.q,
                                     intrinsics=intrinsics)
        return t2[0].astype(np.float64), q2[0].astype(np.float64), int(n[0])

    def __call__(self, rgb: np.ndarray):
        import cv2

        s = self.meta["image_size"]
        img = cv2.resize(rgb, (s, s), interpolation=cv2.INTER_AREA).astype(np.float32)[None]
        f_q = self.enc.run(None, {"images": img})[0]
        i = int(np.argmin(self.sq - 2 * self.desc @ f_q[0]))
        t_rel, q_rel = self.head.run(None, {"f_db": self.desc[i : i + 1], "f_q": f_q})
        t_rel = t_rel[0] if self.meta["frame"] == "world" else rotate(self.q[i], t_rel[0])
        q = quat_mul(self.q[i], q_rel[0] / np.linalg.norm(q_rel[0]))
        return self.t[i] + t_rel, (q if q[0] >= 0 else -q), self.names[i]


def main(argv: list[str]) -> int:
    import argparse

    import cv2

    ap = argparse.ArgumentParser(prog="onnx_localize.py", description="Localize with numpy and ONNX Runtime.")
    ap.add_argument("--int8", action="store_true", help="the int8 encoder (bin/export --int8)")
    ap.add_argument("--refine", choices=["pnp"], help="PnP on the database's 3-D points (bin/build-db --geometry)")
    ap.add_argument("--intrinsics", metavar="JSON", help="with --refine pnp: the queries' camera where an image has "
                    "no STEM.intrinsics.json of its own (default: the database's)")
    ap.add_argument("export_dir")
    ap.add_argument("db")
    ap.add_argument("images", nargs="+")
    args = ap.parse_args(argv)
    try:
        loc = OnnxLocalizer(args.export_dir, args.db, "encoder.int8.onnx" if args.int8 else "encoder.onnx")
        given = None
        if args.refine:
            loc.load_geometry()
            from distillpose_jax.data.cameras import image_intrinsics, read_intrinsics_file

            if args.intrinsics:
                given = read_intrinsics_file(args.intrinsics)
        elif args.intrinsics:
            raise ValueError("--intrinsics is the queries' camera for --refine pnp; without --refine it is not used")
    except (OSError, ValueError, KeyError, RuntimeError) as e:  # ONNX Runtime's load errors are RuntimeErrors
        print(f"error: {args.export_dir}, {args.db}: {e}", file=sys.stderr)
        return 2
    status = 0
    for path in args.images:
        bgr = cv2.imread(path)
        if bgr is None or bgr.ndim != 3:
            print(f"error: {path}: not a readable colour image", file=sys.stderr)
            status = 2
            continue
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        t, q, name = loc(rgb)
        extra = ""
        if args.refine:
            try:
                t, q, inliers = loc.refine(rgb, t, q, image_intrinsics(path) or given)
            except ValueError as e:  # the library's LocalizeError / DatasetError: this image, not the others
                print(f"error: {path}: {e}", file=sys.stderr)
                status = 2
                continue
            extra = f", PnP inliers {inliers}"
        print(f"{path}: t = {np.round(t, 4).tolist()} q = {np.round(q, 4).tolist()} (neighbour {name}{extra})")
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
