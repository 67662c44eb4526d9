"""Localization databases: descriptors and absolute poses of reference frames, stored as one ``.npz``."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from distillpose_jax.infra import atomic, parallel
from distillpose_jax import geometry
from distillpose_jax.data.images import network_images, pad_rows
from distillpose_jax.data.cameras import SEVEN_SCENES_INTRINSICS
from distillpose_jax.data.sevenscenes import MAX_TRANSLATION_M, Frame, Scene, data_fingerprint
from distillpose_jax.inference.confidence import DEFAULT_WINDOW, calibrated_entries, calibration_distances, sequence_groups
from distillpose_jax.pnp.index import GeometryIndex, build_geometry, file_arrays, frames_fingerprint
from distillpose_jax.inference.model import LoadedModel, LocalizeError, encoder_for, preprocess

DB_FORMAT = "distillpose-db-v1"
# The model fingerprint of a database built without a model: no descriptors, only its geometry (a localizer from
# a capture with no training: ``build_database(None, frames, geometry=scene)``, ``bin/build-db`` without --workdir).
NO_MODEL = "none"
# Range checks on load: a stage-1 descriptor is a mean of BatchNorm'd ReLU activations (units to hundreds), and a
# scene spans metres; values far beyond overflow float32 in the head or the JSON (1e38, 1e300).
MAX_DESCRIPTOR = 1e6


@dataclasses.dataclass
class Pose:
    """Result of ``localize``: absolute pose, and the neighbour it came from. Arrays are batched for stacks."""

    t: np.ndarray
    q: np.ndarray
    index: np.ndarray
    name: Any
    distance: np.ndarray
    neighbour_t: np.ndarray
    neighbour_q: np.ndarray
    # In [0, 1], higher is more trustworthy: the fraction of the database's own pseudo-query distances at or
    # above the neighbour's descriptor distance (``inference.confidence``); None where not computed.
    confidence: Any = None
    # PnP inliers of the returned pose (``refine='pnp'``, ``pnp.solve``); 0 where the pose is not PnP's (the
    # head's, or on a database without a model the retrieved frame's); None where not refined.
    inliers: Any = None
    # Where the pose comes from: "pnp", "head" (the paper's head; ``refine='pnp'`` kept it) or "retrieved" (a
    # database without a model: PnP found too few inliers, and the pose is the retrieved frame's: not localized);
    # None where not refined. ``found``: the inliers of PnP's best pose, under the minimum where it was not kept.
    source: Any = None
    found: Any = None

    def matrix(self) -> np.ndarray:
        return np.asarray(geometry.tq_to_pose(self.t, self.q))



@dataclasses.dataclass
class Database:
    """Reference frames: descriptors (N, D), absolute poses (t, q), names, scene, and the model fingerprint.

    Plain data: ``model`` is the model it was built or loaded with (checked then), so that ``localize(query,
    db)`` needs no other argument; what runs on the device is a ``Localizer``'s.
    """

    descriptors: np.ndarray
    t: np.ndarray
    q: np.ndarray
    names: list[str]
    scene: str
    fingerprint: str
    layer: int = 1
    model: LoadedModel | None = dataclasses.field(default=None, repr=False, compare=False)
    # Sorted pseudo-query distances of the entries among themselves (``confidence.calibration_distances``);
    # computed from the descriptors and names when absent (databases of older files, or built from arrays).
    calibration: np.ndarray | None = dataclasses.field(default=None, repr=False, compare=False)
    calibration_window: int = DEFAULT_WINDOW
    # ORB keypoints, their words and world points (``pnp.solve``) for ``refine='pnp'``; None = none.
    geometry: GeometryIndex | None = dataclasses.field(default=None, repr=False, compare=False)
    # Per entry, the capture's file it was imported from (``Scene.sources``, as the user knows the photo); None.
    sources: list[str] | None = None
    # The data it was built from: ``data.sevenscenes.data_fingerprint`` of its frames ("" for image arrays), and
    # the scene folder its names are relative to ("" where unknown): a picture of a localization shows the frame.
    data: str = ""
    root: str = ""
    # The poses' unit: "m", or "units" where the capture's scale is unknown (``Scene.units``).
    units: str = "m"

    def __len__(self) -> int:
        return len(self.names)

    @property
    def learned(self) -> bool:
        """Whether it holds a model's descriptors (else it is geometric only, ``NO_MODEL``)."""
        return self.fingerprint != NO_MODEL

    def frame_path(self, i: int) -> Path | None:
        """Entry i's colour image where the database's scene folder still holds it, else None."""
        p = Path(self.root) / self.names[i].lstrip("/") if self.root else None
        return p if p is not None and p.is_file() else None

    def source_name(self, i: int) -> str:
        """Entry i as the user knows it: its capture's file where the import recorded one, else its frame name."""
        return self.sources[i] if self.sources and self.sources[i] else self.names[i]

    def confidence_calibration(self) -> np.ndarray:
        """The sorted calibration distances, computed once (``inference.confidence``)."""
        if self.calibration is None:
            self.calibration = calibration_distances(self.descriptors, sequence_groups(self.names),
                                                          self.calibration_window)
        return self.calibration

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        meta = {"format": DB_FORMAT, "scene": self.scene, "fingerprint": self.fingerprint, "layer": self.layer,
                "names": list(self.names), "calibration_window": self.calibration_window, "data": self.data,
                "root": self.root, "units": self.units}
        if self.sources is not None:
            meta["sources"] = list(self.sources)
        extra = {}
        if self.geometry is not None:
            meta["geometry"], extra = self.geometry.to_arrays()
        if self.learned:  # a geometric database has no descriptors to calibrate a confidence on
            extra["calibration"] = self.confidence_calibration().astype(np.float64)
        atomic.savez(path, descriptors=self.descriptors.astype(np.float32), t=self.t.astype(np.float64),
                     q=self.q.astype(np.float64), meta=np.frombuffer(json.dumps(meta).encode(), np.uint8), **extra)
        return path

    @classmethod
    def load(cls, path: str | Path, model: LoadedModel | None = None) -> "Database":
        path = Path(path)
        if not path.is_file():
            raise LocalizeError(f"{path}: database file not found")
        try:
            z = np.load(path)
            if not hasattr(z, "files"):
                raise ValueError("a single array (.npy), not an .npz archive")
            with z:
                meta = json.loads(z["meta"].tobytes().decode())
                desc, t, q = z["descriptors"], z["t"], z["q"]
                cal = z["calibration"] if "calibration" in z.files else None
                geo = file_arrays(z, path)
        except Exception as e:  # noqa: BLE001 - zip, pickle and JSON errors all mean: not a database
            first = (str(e).splitlines() or [type(e).__name__])[0][:120]
            raise LocalizeError(f"{path}: not a distillpose database ({type(e).__name__}: {first})") from None
        _check_meta(meta, path)
        n = len(meta["names"])
        _check_arrays(path, meta["names"], desc, t, q, cal)
        window = meta.get("calibration_window", DEFAULT_WINDOW)
        _check_calibration(path, meta["names"], cal, window, desc.shape[1])
        geo_index = None
        if geo is not None or "geometry" in meta:
            geo_index = GeometryIndex.from_arrays(geo, meta.get("geometry"), n, str(path))
        if meta["fingerprint"] == NO_MODEL and (geo_index is None or desc.shape[1] != 0):
            raise LocalizeError(f"{path}: a database without a model holds geometry and no descriptors, this one has "
                                f"{desc.shape[1]}-d descriptors{'' if geo_index is not None else ' and no geometry'}")
        sources, data, root, units = _provenance(meta, n, path)
        db = cls(desc, t, q, meta["names"], meta["scene"], meta["fingerprint"], meta.get("layer", 1), model,
                 calibration=cal, calibration_window=window, geometry=geo_index, sources=sources, data=data,
                 root=root, units=units)
        if model is not None:
            db.check_model(model, where=str(path))
        return db

    def check_model(self, model: LoadedModel, where: str = "database") -> None:
        """Refuse a model this database was not built by (descriptor size, then the weights' fingerprint)."""
        if not self.learned:
            raise LocalizeError(f"{where}: built without a model (geometry only): localize it without a model "
                                "(bin/localize without --workdir), or build one with bin/build-db --workdir")
        if self.descriptors.shape[1] != model.descriptor_dim:
            raise LocalizeError(f"{where}: descriptors are {self.descriptors.shape[1]}-d, the model's layer "
                                f"{model.layer} gives {model.descriptor_dim}-d")
        if self.fingerprint != model.fingerprint:
            raise LocalizeError(f"{where}: built by model {self.fingerprint}, but the model in use is "
                                f"{model.fingerprint} ({model.name}); rebuild it with bin/build-db")


def build_database(model: LoadedModel | None, frames_or_images, poses=None, names: Sequence[str] | None = None,
                   scene: str = "", batch_size: int = 64, progress: bool = True, store=None,
                   encoder: str = "jax", geometry: Scene | None = None, reuse: "Database | None" = None) -> Database:
    """Encode reference frames (``Frame`` objects, or uint8 images with ``poses`` = (t, q)) in batches.

    Batches are sharded across all devices. ``store``: an ``ImageStore`` holding the frames at the model's
    input size; frames are then read from its memmap instead of decoding their PNGs (same resize, same pixels).
    ``encoder``: ``"jax"`` (the reference), ``"onnx"`` (ONNX Runtime, float32), or the path of an exported
    ONNX encoder of this model, e.g. ``encoder.int8.onnx``: a database for int8 queries should be built by
    the int8 encoder too (docs/benchmarks.md measures why).
    ``geometry``: the frames' ``Scene`` (its cameras, whether its depth is sparse); the database then also keeps every
    frame's ORB keypoints, their words and 3-D points, lifted with depth or triangulated where a frame has none
    (``pnp.solve.build_geometry``), for ``localize(..., refine='pnp')``. Frames only.
    ``model`` None: a geometric database (no descriptors, ``NO_MODEL``): ``localize`` solves its queries by PnP
    alone, no training needed; ``geometry`` is then required. ``reuse``: a database whose geometry block was built
    from the same frames (``index.frames_fingerprint``) lends it instead of computing it again.
    """
    items = list(frames_or_images) if not isinstance(frames_or_images, np.ndarray) else frames_or_images
    if len(items) == 0:
        raise LocalizeError("cannot build a database from no frames")
    is_frames = isinstance(items[0], Frame)
    sources, data, root = None, "", ""
    if is_frames:
        t = np.stack([f.t for f in items])
        q = np.stack([f.q for f in items])
        names = [f.name for f in items]
        scene = scene or items[0].scene
        data = frames_data_fingerprint(items)
        root = str(Path(items[0].color_path).resolve().parents[1])  # SCENE/seq-XX/frame-...: the names' folder
        if geometry is not None and geometry.sources:
            sources = [geometry.sources.get(n, "") for n in names]
    else:
        if poses is None:
            raise LocalizeError("images need poses=(t (N, 3), q (N, 4))")
        t, q = (np.asarray(a, np.float64) for a in poses)
        names = list(names) if names is not None else [str(i) for i in range(len(items))]
    if geometry is not None and not is_frames:
        raise LocalizeError("geometry needs frames (colour and depth files), not image arrays")
    if model is None and geometry is None:
        raise LocalizeError("a database without a model is geometric: give the frames' scene, geometry=scene")
    desc = np.zeros((len(items), 0), np.float32) if model is None else encode_frames(model, items, is_frames, scene,
                                                                                       batch_size, progress, store, encoder)
    geo = None
    if geometry is not None:
        geo = reused_geometry(reuse, items, geometry) or build_geometry(
            items, geometry.color_camera, geometry.intrinsics, use_depth=not geometry.sparse_depth, progress=progress,
            capture=geometry.capture_camera)
    return Database(desc, t, q, list(names), scene, NO_MODEL if model is None else model.fingerprint,
                    1 if model is None else model.layer, model, geometry=geo, sources=sources, data=data, root=root,
                    units=geometry.units if geometry is not None else "m")


def frames_data_fingerprint(frames: Sequence[Frame]) -> str:
    """``data_fingerprint`` of a database's frames (as one scene of them)."""
    sc = Scene(frames[0].scene, "", SEVEN_SCENES_INTRINSICS, list(frames), [])
    return data_fingerprint({sc.name: sc})


def reused_geometry(reuse: "Database | None", frames: Sequence[Frame], scene: Scene) -> GeometryIndex | None:
    """``reuse``'s geometry block where it was built from exactly these frames and cameras, else None."""
    if reuse is None or reuse.geometry is None or not reuse.geometry.source:
        return None
    want = frames_fingerprint(frames, scene.color_camera, scene.intrinsics, not scene.sparse_depth)
    if reuse.geometry.source != want or [f.name for f in frames] != list(reuse.names):
        return None
    return reuse.geometry


def encode_frames(model: LoadedModel, items, is_frames: bool, scene: str, batch_size: int, progress: bool, store,
                  encoder: str) -> np.ndarray:
    """The model's descriptors (N, D) of the frames or images, in batches sharded across all devices."""
    mesh = parallel.make_mesh()
    n_dev = mesh.devices.size
    batch_size = max(n_dev, batch_size // n_dev * n_dev)
    sharding = parallel.batch_sharded(mesh)
    embed = encoder_for(model, encoder, "encoder") or (lambda x: np.asarray(model.embed_many(jax.device_put(x, sharding))))
    out = []
    bar = tqdm(total=len(items), desc=f"building database{' ' + scene if scene else ''}", unit="frame", file=sys.stderr,
               disable=not progress or len(items) <= batch_size)  # counted in frames; no bar of one batch
    for start in range(0, len(items), batch_size):
        chunk = items[start : start + batch_size]
        imgs = network_images(chunk, model.image_size, store) if is_frames else np.asarray(chunk)
        imgs = preprocess(imgs, model.image_size)
        n = len(imgs)
        imgs = pad_rows(imgs, batch_size)
        out.append(np.asarray(embed(imgs))[:n])
        bar.update(n)
    bar.close()
    return np.concatenate(out).astype(np.float32)


class DeviceArrays(NamedTuple):
    """A database on the device, as the search and the head take it (``Localizer`` builds it once)."""

    descriptors: jax.Array
    squared_norms: jax.Array
    t: jax.Array
    q: jax.Array
    calibration: jax.Array


def device_arrays(db: Database) -> DeviceArrays:
    """The database's descriptors, their squared norms, poses and calibration distances as device arrays."""
    desc = jnp.asarray(db.descriptors, jnp.float32)
    return DeviceArrays(desc, jnp.sum(desc * desc, -1), jnp.asarray(db.t, jnp.float32), jnp.asarray(db.q, jnp.float32),
                        jnp.asarray(db.confidence_calibration(), jnp.float32))


def _check_meta(meta, path: Path) -> None:
    """A database's meta: its format, names (unique strings), scene, fingerprint and layer."""
    if not isinstance(meta, dict) or meta.get("format") != DB_FORMAT:
        raise LocalizeError(f"{path}: unknown database format {meta.get('format') if isinstance(meta, dict) else meta!r}")
    missing = [k for k in ("names", "scene", "fingerprint") if k not in meta]
    if missing:
        raise LocalizeError(f"{path}: database meta lacks {', '.join(missing)}")
    if not isinstance(meta["names"], list) or not all(isinstance(x, str) for x in meta["names"]):
        raise LocalizeError(f"{path}: database meta 'names' must be a list of strings")
    if len(set(meta["names"])) != len(meta["names"]):
        dup = next(x for x in meta["names"] if meta["names"].count(x) > 1)
        raise LocalizeError(f"{path}: frame name {dup!r} appears more than once")
    layer = meta.get("layer", 1)
    if isinstance(layer, bool) or not isinstance(layer, int) or not 1 <= layer <= 4:
        raise LocalizeError(f"{path}: layer must be an integer 1..4, got {layer!r}")
    if not isinstance(meta["scene"], str) or not isinstance(meta["fingerprint"], str):
        raise LocalizeError(f"{path}: scene and fingerprint must be strings, got {meta['scene']!r}, {meta['fingerprint']!r}")


def _check_arrays(path: Path, names: list, desc, t, q, cal) -> None:
    """The descriptors, poses and calibration: floating point, one row a name, finite, within range, unit quaternions."""
    n = len(names)
    for member, arr in (("descriptors", desc), ("t", t), ("q", q)) + ((("calibration", cal),) if cal is not None else ()):
        if not isinstance(arr, np.ndarray) or arr.dtype.kind != "f":
            kind = arr.dtype if isinstance(arr, np.ndarray) else type(arr).__name__
            raise LocalizeError(f"{path}: {member} must be floating point, got {kind}")
    if desc.ndim != 2 or desc.shape[0] != n or t.shape != (n, 3) or q.shape != (n, 4):
        raise LocalizeError(f"{path}: inconsistent shapes: descriptors {desc.shape}, t {t.shape}, q {q.shape}, {n} names")
    if not (np.all(np.isfinite(desc)) and np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
        raise LocalizeError(f"{path}: database has non-finite descriptors or poses")
    for member, arr, bound, unit in (("descriptors", desc, MAX_DESCRIPTOR, ""), ("t", t, MAX_TRANSLATION_M, " m")):
        if arr.size and np.max(np.abs(arr)) > bound:
            raise LocalizeError(f"{path}: {member} reach {np.max(np.abs(arr)):.3g}{unit}, beyond {bound:g}{unit}: "
                                "not a database of this project (rebuild it with bin/build-db)")
    norms = np.linalg.norm(q, axis=1)
    if n and np.max(np.abs(norms - 1.0)) > 1e-3:
        bad = int(np.argmax(np.abs(norms - 1.0)))
        raise LocalizeError(f"{path}: quaternion of entry {bad} ({names[bad]}) has norm {norms[bad]:.4g}, not 1")


def _check_calibration(path: Path, names: list, cal, window, dims: int) -> None:
    """The confidence's calibration distances: as many as the entries with a neighbour outside their window, sorted."""
    if not isinstance(window, int) or isinstance(window, bool) or window < 0:
        raise LocalizeError(f"{path}: calibration_window must be a non-negative integer, got {window!r}")
    if cal is not None:
        want = calibrated_entries(sequence_groups(names), window)
        if (cal.ndim != 1 or len(cal) != want or not np.all(np.isfinite(cal)) or np.any(np.diff(cal) < 0)
                or (len(cal) and cal[0] < 0)
                or (len(cal) and cal[-1] > 2 * MAX_DESCRIPTOR * np.sqrt(max(dims, 1)))):
            raise LocalizeError(f"{path}: calibration must be {want} sorted, finite, non-negative distances (one per "
                                "entry with a neighbour outside its window) no longer than two descriptors can be apart")


def _provenance(meta: dict, n: int, path: Path) -> tuple:
    """(sources, data fingerprint, scene folder, units) a database records of what it was built from."""
    sources, data = meta.get("sources"), meta.get("data", "")
    if sources is not None and (not isinstance(sources, list) or len(sources) != n
                                or not all(isinstance(x, str) for x in sources)):
        raise LocalizeError(f"{path}: database meta 'sources' must be {n} strings (one source file a frame)")
    if not isinstance(data, str):
        raise LocalizeError(f"{path}: database meta 'data' must be a fingerprint string, got {data!r}")
    root, units = meta.get("root", ""), meta.get("units", "m")
    if not isinstance(root, str):
        raise LocalizeError(f"{path}: database meta 'root' must be a folder's path, got {root!r}")
    if units not in ("m", "units"):
        raise LocalizeError(f"{path}: database meta 'units' must be 'm' or 'units', got {units!r}")
    return sources, data, root, units
