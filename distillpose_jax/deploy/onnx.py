"""ONNX in one place: Runtime sessions, encoders from exported files, cleaning and fingerprinting exported
files, and the cached encoder export that ``backend='onnx'`` uses.

Nothing here imports ``inference`` (``deploy.export`` and ``inference.model`` import this module): deployment
sits below the learned path, with no import cycle.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from distillpose_jax.infra import atomic
from distillpose_jax.data.defaults import cache_root
from distillpose_jax.infra.errors import LocalizeError

FINGERPRINT_KEY = "distillpose_fingerprint"  # ONNX metadata_props: the model an exported file came from


def clean_onnx(path: str | Path, fingerprint: str | None = None) -> None:
    """Drop the exporter's intermediate shape annotations (``value_info``), record the model ``fingerprint`` in
    the file's metadata (readers check it: ``model.onnx_file_encoder``), check the model fully, and save it in
    place atomically.

    jax2onnx annotates some NHWC intermediates with NCHW shapes, which ONNX Runtime reports on every session
    ("Error merging shape info"); the graph itself is right, and without the annotations the checker's own
    shape inference passes (``onnx.checker.check_model(full_check=True)``).
    """
    import onnx

    path = Path(path)
    m = onnx.load(str(path))
    m.graph.ClearField("value_info")
    if fingerprint is not None:
        onnx.helper.set_model_props(m, {**{p.key: p.value for p in m.metadata_props}, FINGERPRINT_KEY: fingerprint})
    onnx.checker.check_model(m, full_check=True)
    with atomic.atomic_path(path) as tmp:
        onnx.save(m, str(tmp))


def ort_session(model):
    """An ONNX Runtime CPU session of a model file (or serialised bytes), errors only in its log."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    src = model if isinstance(model, bytes) else str(model)
    return ort.InferenceSession(src, opts, providers=["CPUExecutionProvider"])


def session_encoder(sess, chunk: int = 64):
    """images (N, S, S, 3) -> descriptors (N, D) with an exported encoder's session, ``chunk`` images a run."""
    def encode(x):
        x = np.asarray(x, np.float32)
        return np.concatenate([sess.run(None, {"images": x[i : i + chunk]})[0] for i in range(0, len(x), chunk)])

    return encode


def onnx_fingerprint(path: str | Path) -> str | None:
    """The model fingerprint ``bin/export`` records in an ONNX file's metadata (None if it has none)."""
    import onnx

    m = onnx.load(str(path), load_external_data=False)
    return {p.key: p.value for p in m.metadata_props}.get(FINGERPRINT_KEY)


def onnx_file_encoder(path: str | Path, fingerprint: str | None = None):
    """``session_encoder`` of an exported encoder file (``bin/export``, float32 or int8). With ``fingerprint``
    (the model in use), a file exported from another model, or recording none, is refused."""
    if not Path(path).is_file():
        raise LocalizeError(f"{path}: encoder file not found (bin/export --int8 writes encoder.int8.onnx)")
    if fingerprint is not None:
        try:
            found = onnx_fingerprint(path)
        except Exception as e:  # noqa: BLE001 - protobuf errors: not an ONNX file
            raise LocalizeError(f"{path}: not an ONNX model ({type(e).__name__})") from None
        if found != fingerprint:
            what = f"exported from model {found}" if found else "records no model fingerprint (exported before they were recorded?)"
            raise LocalizeError(f"{path}: {what}, but the model in use is {fingerprint}; export it again with bin/export")
    session = ort_session(path)
    inputs = session.get_inputs()
    if len(inputs) != 1 or len(inputs[0].shape) != 4:  # head.onnx (two feature inputs) given as the encoder
        names = ", ".join(f"{i.name} {list(i.shape)}" for i in inputs)
        raise LocalizeError(f"{path}: not an encoder (one image input (B, S, S, 3)); its inputs are {names} "
                            "(bin/export writes the encoder as encoder.onnx or encoder.int8.onnx)")
    return session_encoder(session)



def cached_encoder_file(model) -> Path:
    """The encoder of a ``LoadedModel`` exported once with jax2onnx into the cache (keyed by the model's
    fingerprint and layer), cleaned and fingerprinted like ``bin/export``'s."""
    path = cache_root() / "onnx" / f"{model.fingerprint}-L{model.layer}.onnx"
    if path.is_file():
        return path
    from jax2onnx import to_onnx

    path.parent.mkdir(parents=True, exist_ok=True)
    m, v, layer = model.model, model.variables, model.layer
    # Written under its final name in this process's side folder, then moved: a large model's external weights
    # file is referenced by name from the .onnx, so it must never be renamed. Two processes exporting the same
    # model at once each write their own folder; one that finds the file finished drops its copy (both are
    # exports of the same weights, so a weights file replaced by the other's is the same data).
    atomic.remove_dead_partials(path)
    tmp_dir = atomic.partial_dir(path)
    tmp = tmp_dir / path.name
    shutil.rmtree(tmp_dir, ignore_errors=True)
    tmp_dir.mkdir(parents=True)
    try:
        to_onnx(lambda x: m.apply(v, x, layer, method=type(m).embed_at), [("B", model.image_size, model.image_size, 3)],
                return_mode="file", output_path=str(tmp), input_names=["images"], output_names=["descriptor"])
        clean_onnx(tmp)
        if not path.is_file():
            for f in sorted(tmp_dir.iterdir(), key=lambda f: f.name == path.name):  # the .onnx itself last
                f.rename(path.parent / f.name)
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)
    return path
