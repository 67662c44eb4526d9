"""Localize with only numpy and onnxruntime (no JAX): copy this file next to an ``bin/export`` folder.

    python onnx_localize.py EXPORT_DIR DB.npz image.png      # needs opencv-python-headless for reading images
    python onnx_localize.py --int8 EXPORT_DIR DB.npz image.png   # the int8 encoder (bin/export --int8)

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
        self.meta = json.loads((d / "model.json").read_text())
        self.enc = ort.InferenceSession(str(d / encoder), providers=["CPUExecutionProvider"])
        self.head = ort.InferenceSession(str(d / "head.onnx"), providers=["CPUExecutionProvider"])
        with np.load(db_path) as z:
            db_meta = json.loads(z["meta"].tobytes().decode())
            self.desc, self.t, self.q = z["descriptors"], z["t"], z["q"]
        if db_meta["fingerprint"] != self.meta["fingerprint"]:
            raise ValueError(f"{db_path} was built by model {db_meta['fingerprint']}, the export is {self.meta['fingerprint']}")
        for name, sess in ((encoder, self.enc), ("head.onnx", self.head)):  # each file records its model (bin/export)
            found = sess.get_modelmeta().custom_metadata_map.get("distillpose_fingerprint")
            if found != self.meta["fingerprint"]:
                raise ValueError(f"{d / name} was exported from model {found}, model.json names {self.meta['fingerprint']}; "
                                 "export again with bin/export")
        self.names = db_meta["names"]
        self.sq = np.sum(self.desc * self.desc, 1)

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
    import cv2

    int8 = "--int8" in argv
    args = [a for a in argv if a != "--int8"]
    if len(args) < 3:
        print("usage: python onnx_localize.py [--int8] EXPORT_DIR DB.npz IMAGE ...", file=sys.stderr)
        return 2
    try:
        loc = OnnxLocalizer(args[0], args[1], "encoder.int8.onnx" if int8 else "encoder.onnx")
    except (OSError, ValueError, KeyError, RuntimeError) as e:  # ONNX Runtime's load errors are RuntimeErrors
        print(f"error: {args[0]}, {args[1]}: {e}", file=sys.stderr)
        return 2
    status = 0
    for path in args[2:]:
        bgr = cv2.imread(path)
        if bgr is None or bgr.ndim != 3:
            print(f"error: {path}: not a readable colour image", file=sys.stderr)
            status = 2
            continue
        t, q, name = loc(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        print(f"{path}: t = {np.round(t, 4).tolist()} q = {np.round(q, 4).tolist()} (neighbour {name})")
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
