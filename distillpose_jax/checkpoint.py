"""Orbax checkpoints of a workdir (synchronous saves with the weights' checksum, intact restores, partial saves
removed); the models a config describes are ``models.layerwise_model`` / ``distilled_model``. The workdir itself
(layout, ``run.json``, names, the lock) is ``distillpose_jax.workdir``. Both training (writing) and inference
(reading) go through this module, so inference never imports the training code.
"""

from __future__ import annotations

import errno
import hashlib
import logging
import os
import shutil
import sys
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp

from distillpose_jax import row_names

from distillpose_jax.infra import atomic, parallel


class _OrbaxNoise(logging.Filter):
    """Orbax's absl warnings that say nothing to a user of this project: its own deprecated ``read`` option (used
    by Orbax itself when restoring), the metadata file a weights-only restore does not need, and the tracebacks
    its writer threads log for a full disk or a file-size limit, which ``save_checkpoint`` reports in one line."""

    QUIET = ("`read` option is deprecated", "Metadata file does not exist")

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        if "_SignalingThread.run() raised an exception" in message and disk_errno(message) is not None:
            return False
        return not any(q in message for q in self.QUIET)


logging.getLogger("absl").addFilter(_OrbaxNoise())
from distillpose_jax.config import Config, to_dict
from distillpose_jax.infra.errors import WorkdirError

def checkpoint_manager(workdir: Path, keep: int = 3, read_only: bool = False) -> ocp.CheckpointManager:
    """Synchronous saves (a checkpoint is complete when save returns); ``read_only`` only opens existing ones."""
    directory = Path(workdir).resolve() / "checkpoints"
    if not read_only and parallel.is_primary():  # a run killed mid-save left STEP.orbax-checkpoint-tmp: removed
        remove_partial_checkpoints(directory)  # here, before the manager lists the steps (Orbax's own is async)
    options = ocp.CheckpointManagerOptions(max_to_keep=None if read_only else keep, create=not read_only,
                                           enable_async_checkpointing=False)
    return ocp.CheckpointManager(directory, options=options, item_names=("state", "meta"))


def remove_partial_checkpoints(directory: Path, step: int | None = None) -> None:
    """Remove the ``STEP.orbax-checkpoint-tmp*`` folders Orbax leaves when a save dies (every step's, or ``step``'s)."""
    pattern = f"{'*' if step is None else step}.orbax-checkpoint-tmp*"
    for partial in Path(directory).glob(pattern):  # none where the folder does not exist yet
        shutil.rmtree(partial, ignore_errors=True)


def latest_step(workdir: Path) -> int | None:
    mgr = checkpoint_manager(workdir, read_only=True)
    step = mgr.latest_step()
    mgr.close()
    return step


def checkpoint_id(workdir: str | Path) -> dict | None:
    """``{"step", "checksum"}`` of a workdir's newest checkpoint, from its JSON meta alone (no array is read);
    None without a readable one. What a derived file (an evaluation) records of the weights it came from."""
    try:
        mgr = checkpoint_manager(Path(workdir), read_only=True)
        try:
            step = mgr.latest_step()
            meta = None if step is None else _read_meta(mgr, step)
        finally:
            mgr.close()
    except Exception:  # noqa: BLE001 - unreadable: no id, so whatever recorded one is out of date
        return None
    return None if step is None else {"step": int(step), "checksum": (meta or {}).get("checksum")}


WEIGHT_PARTS = ("params", "batch_stats")


def tree_checksum(tree, parts: tuple[str, ...] = WEIGHT_PARTS) -> str:
    """SHA-256 over the leaves of ``parts`` (the weights by default; ``("opt_state",)`` for the optimizer),
    keyed by their paths (so a TrainState and the plain dict it restores to agree): stored with every
    checkpoint, checked on restore."""
    def key(entry):
        for attr in ("key", "name", "idx"):
            if hasattr(entry, attr):
                return str(getattr(entry, attr))
        return str(entry)

    parts = {name: (tree[name] if isinstance(tree, dict) else getattr(tree, name)) for name in parts}
    leaves = jax.tree_util.tree_flatten_with_path(parallel.host_get(parts))[0]
    h = hashlib.sha256()
    named = [("/".join(key(e) for e in path), leaf) for path, leaf in leaves]
    for name, leaf in sorted(named, key=lambda kv: kv[0]):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(name.encode() + str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def restore_intact(mgr: ocp.CheckpointManager, workdir: Path, abstract_state=None, warn=print) -> tuple[int | None, object, dict]:
    """(step, state, meta) of the newest checkpoint that restores and matches its checksum, else (None, None, {}).

    A damaged checkpoint (missing or truncated files, a bit flip caught by the checksum) is skipped with one
    line naming its step; older ones are tried in turn, so training and inference fall back instead of
    failing or, worse, going on with corrupt weights.
    """
    damaged: set[int] = set()
    # A run still training rotates old checkpoints away (run.keep_checkpoints) while this reads: a step that
    # vanishes is not damage, the list is read again (a few times at most) and the newest present one tried.
    for _ in range(5):
        vanished = False
        for step in sorted(set(mgr.all_steps(read=True)) - damaged, reverse=True):
            try:
                if abstract_state is not None:
                    out = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract_state),
                                                                    meta=ocp.args.JsonRestore()))
                else:
                    out = {"state": _restore_weights(mgr, step), "meta": _read_meta(mgr, step)}
                meta = dict(out["meta"] or {})
                want = meta.get("checksum")
                if want and tree_checksum(out["state"]) != want:
                    raise ValueError("checksum mismatch (the stored arrays changed after they were written)")
                # Resuming restores the optimizer too (abstract_state given): its moments are checked as well.
                want_opt = meta.get("opt_checksum")
                if abstract_state is not None and want_opt and tree_checksum(out["state"], ("opt_state",)) != want_opt:
                    raise ValueError("optimizer-state checksum mismatch (the stored moments changed after they were written)")
                return step, out["state"], meta
            except Exception as e:  # noqa: BLE001 - any failure to read one checkpoint means: try the previous one
                if not (Path(mgr.directory) / str(step)).exists():
                    vanished = True
                    break
                damaged.add(step)
                first = (str(e).strip().splitlines() or [type(e).__name__])[0][:160]
                warn(f"warning: {workdir}: checkpoint step {step} is damaged ({type(e).__name__}: {first}); "
                     "trying the previous one")
        if not vanished:
            break
    return None, None, {}


def _read_meta(mgr: ocp.CheckpointManager, step: int) -> dict | None:
    """A checkpoint's JSON meta alone (no array is read)."""
    return mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]


def _restore_weights(mgr: ocp.CheckpointManager, step: int) -> dict:
    """Only the weights (``WEIGHT_PARTS``) of a stored state, on this process's first device: what inference
    and distillation read. A pretraining checkpoint also holds two Adam moments per weight; leaving them on
    disk halves the load (``bin/benchmark --section restore``, docs/benchmarks.md)."""
    target = _local_target(mgr, step)
    target = {k: target[k] for k in WEIGHT_PARTS if k in target}
    restore_args = jax.tree_util.tree_map(
        lambda s: ocp.ArrayRestoreArgs(sharding=s.sharding, global_shape=s.shape, dtype=s.dtype), target)
    path = Path(mgr.directory) / str(step) / "state"
    with ocp.PyTreeCheckpointer() as ckptr:
        return ckptr.restore(path, args=ocp.args.PyTreeRestore(item=target, restore_args=restore_args,
                                                               partial_restore=True))


def _local_target(mgr: ocp.CheckpointManager, step: int) -> dict:
    """The stored tree's shapes and dtypes on this process's first device: a checkpoint saved from a mesh of
    several devices or hosts (another topology) then restores on one, as inference and distillation need."""
    md = ocp.StandardCheckpointer().metadata(Path(mgr.directory) / str(step) / "state")
    tree = getattr(md, "item_metadata", md)
    tree = getattr(tree, "tree", tree)
    dev = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    return jax.tree_util.tree_map(lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=dev), tree)


def restore_raw(workdir: Path) -> tuple[dict, dict]:
    """The weights (``params``, ``batch_stats``) of a workdir's newest intact checkpoint as plain arrays, without
    knowing its structure, and its meta; the optimizer state stays on disk."""
    mgr = checkpoint_manager(workdir, read_only=True)
    try:
        found, state, meta = restore_intact(mgr, workdir, warn=lambda m: print(m, file=sys.stderr))
    finally:
        mgr.close()
    if found is None:
        raise WorkdirError(f"{workdir}: no intact checkpoint found (train it first)")
    return state, meta


def save_checkpoint(mgr: ocp.CheckpointManager, step: int, state, meta: dict) -> None:
    """One synchronous save of a train state (or plain variables tree) and its JSON meta with the checksum. A save
    that fails (a full disk, ``ulimit -f``) removes its partial ``STEP.orbax-checkpoint-tmp`` folder: the previous
    checkpoints are then all the workdir holds, as before the save."""
    meta = {**meta, "checksum": tree_checksum(state)}
    if not isinstance(state, dict) and hasattr(state, "opt_state"):  # a TrainState: the optimizer state too
        meta["opt_checksum"] = tree_checksum(state, ("opt_state",))
    try:
        mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)), force=True)
        mgr.wait_until_finished()
    except BaseException as e:
        remove_partial_checkpoints(Path(mgr.directory), step)
        code = None if isinstance(e, OSError) or not isinstance(e, Exception) else disk_errno(str(e))
        if code is None:  # an OSError as it is; tensorstore reports a full disk as its own error type
            raise
        where = str(Path(mgr.directory) / str(step))
        raise OSError(code, os.strerror(code), where) from e


_DISK_MESSAGES = {"No space left on device": errno.ENOSPC, "Disk quota exceeded": errno.EDQUOT,
                  "File too large": errno.EFBIG}


def disk_errno(message: str) -> int | None:
    """The errno of a full disk or a size limit named in a library's error message (tensorstore, Orbax)."""
    return next((code for text, code in _DISK_MESSAGES.items() if text in message), None)


def save_variables(workdir: str | Path, variables: dict, cfg: Config, source: str = "") -> None:
    """Store distilled variables as a loadable workdir (``bin/train --stage distill``)."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    info = {"stage": "distilled", "config": to_dict(cfg), "source": source, "name": row_names.DISTILLED}
    atomic.write_json(workdir / "run.json", info, indent=1)
    mgr = checkpoint_manager(workdir)
    state = {"params": {"model": variables["params"]}, "batch_stats": variables["batch_stats"]}
    save_checkpoint(mgr, 0, state, {"stage": "distilled", "step": 0})
    mgr.close()
