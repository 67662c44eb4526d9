"""Workdirs: their layout, ``run.json`` (what a run was trained on), row and folder names, the identity a resume
must match, and the lock of the process that trains in one. Checkpoints are ``distillpose_jax.checkpoint``.

A training workdir holds::

    run.json               stage, row name, source workdir, data (root, fingerprint), the full resolved config
    config.json            the resolved config alone (human-readable)
    nnnet_pairs.txt / val_pairs.txt / camnet_quadruplets.txt   the data it trained on
    camnet_thresholds.json the effective CamNet thresholds per scene (fine-tuning)
    checkpoints/<step>/    Orbax: TrainState + data position (epoch, step) + meta with the weights' checksum
    .lock                  held (flock) by the process that trains in the workdir
    metrics.jsonl          one JSON object per log step and per validation
    tb/                    TensorBoard scalars

"""

from __future__ import annotations

import fcntl
import json
import os
import sys
from pathlib import Path

from distillpose_jax import row_names

from distillpose_jax.infra import atomic, parallel
from distillpose_jax.checkpoint import latest_step
from distillpose_jax.config import STAGE_KEYS, Config, from_dict, to_dict
from distillpose_jax.infra.errors import WorkdirError  # noqa: F401 (workdir.WorkdirError)

# May change between resumes: logging and checkpoint intervals, and the schedule's length (to train longer).
RESUME_TOLERANT = {"run.log_every", "run.checkpoint_every", "run.keep_checkpoints", "run.eval_every",
                   "pretrain.steps", "finetune.steps", "pretrain.time_budget_s", "finetune.time_budget_s"}


def variant(cfg: Config) -> str:
    """The fine-tuning variant's short name: 'PL', 'PL+PA', 'PL+PA+H', ..."""
    return "PL" + (f"+{cfg.aux.name}" if cfg.aux.name else "") + ("+H" if cfg.aux.homoscedastic else "")


def default_workdir(stage: str, cfg: Config | None = None, root: str = "runs") -> Path:
    """runs/pretrain, runs/finetune-PL+AUX[+H], runs/distilled."""
    if stage == "finetune":
        return Path(root) / f"finetune-{variant(cfg or Config())}"
    return Path(root) / stage


def run_name(cfg: Config) -> str:
    """The paper's row name, e.g. 'L1 (PL+PA+H)'; plain PL fine-tuning is 'L1 (PL, fine-tuned)' (the paper's
    'L1 (PL)' row is the pretrained model's first head)."""
    return row_names.finetuned(variant(cfg) if cfg.aux.name else None)


def flat_dict(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flat_dict(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def identity(stage: str, config: dict) -> dict:
    """The flattened config entries a stage reads (``STAGE_KEYS``), less those that may change on resume."""
    keys = STAGE_KEYS[stage]
    flat = flat_dict(json.loads(json.dumps(config)))  # tuples read back as lists
    return {k: v for k, v in flat.items()
            if any(k == g or k.startswith(g + ".") for g in keys) and k not in RESUME_TOLERANT}


def check_workdir(workdir: Path, info: dict) -> None:
    """Refuse a workdir of another stage or an incompatible config; write run.json otherwise.

    Only the settings the stage reads are compared (``STAGE_KEYS``), so for example the CamNet thresholds
    can change after pretraining without invalidating it.
    """
    run_file = workdir / "run.json"
    # A workdir without a checkpoint has trained nothing: a corrected command may take it over.
    if run_file.is_file() and (workdir / "checkpoints").is_dir() and latest_step(workdir) is not None:
        old, old_cfg = read_run(workdir)
        if old.get("stage") != info["stage"]:
            raise WorkdirError(
                f"{workdir} holds a run with stage={old.get('stage')!r}, this command asks for stage={info['stage']!r}; "
                "use another --workdir (or delete that one)")
        # through Config, so a field added since that run compares as its default
        a, b = identity(info["stage"], to_dict(old_cfg)), identity(info["stage"], info["config"])
        diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        if diff:
            details = ", ".join(f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in diff)
            raise WorkdirError(f"{workdir} was trained with a different config ({details}); "
                               "resume with the same config or use another --workdir")
        if old.get("source") and info.get("source") and Path(old["source"]).resolve() != Path(info["source"]).resolve():
            raise WorkdirError(f"{workdir} was fine-tuned from {old['source']}; this command names {info['source']} "
                               "(--from); resume with the same --from or use another --workdir")
        was, now = old.get("data", {}), info.get("data", {})
        if was.get("fingerprint") and now.get("fingerprint") and was["fingerprint"] != now["fingerprint"]:
            raise WorkdirError(f"{workdir} was trained on {was.get('root')} (data fingerprint {was['fingerprint']}); "
                               f"{now.get('root')} has fingerprint {now['fingerprint']} (other frames or poses); "
                               "resume on the same data or use another --workdir")
        if was.get("fingerprint") and was.get("extra") != now.get("extra"):
            raise WorkdirError(f"{workdir} was trained beside the extra scenes {was.get('extra')}; this command has "
                               f"{now.get('extra')} (data.extra_roots or their frames changed); resume on the same data "
                               "or use another --workdir")
    if not parallel.is_primary():  # the other processes check the same files, and process 0 writes them
        return
    workdir.mkdir(parents=True, exist_ok=True)
    atomic.write_json(run_file, info, indent=1)
    atomic.write_json(workdir / "config.json", info["config"], indent=1, sort_keys=True)


class WorkdirLock:
    """An exclusive lock on a workdir for the life of a training run (``with WorkdirLock(workdir):``).

    ``flock`` on ``workdir/.lock``: the kernel releases it when the process ends, however it ends, so a lock
    left by a killed run never blocks the next one; the file names the holder's pid for the message.
    In a multi-process run only process 0 takes it: the others train in the same workdir by design.
    """

    def __init__(self, workdir: str | Path):
        self.path = Path(workdir) / ".lock"
        self.file = None

    def __enter__(self):
        if not parallel.is_primary():
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.file = open(self.path, "a+")
        try:
            fcntl.flock(self.file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.file.seek(0)
            holder = self.file.read().strip() or "?"
            self.file.close()
            raise WorkdirError(f"{self.path.parent}: another run (pid {holder}) is training in this workdir; "
                               "wait for it or use another --workdir") from None
        self.file.seek(0)
        self.file.truncate()
        self.file.write(f"{os.getpid()}\n")
        self.file.flush()
        return self

    def __exit__(self, *exc):
        if self.file is None:
            return False
        fcntl.flock(self.file, fcntl.LOCK_UN)
        self.file.close()
        return False


def read_run(workdir: str | Path) -> tuple[dict, Config]:
    """``run.json`` of a workdir and the Config it records."""
    run_file = Path(workdir) / "run.json"
    if not run_file.is_file():
        raise WorkdirError(f"{workdir}: not a training workdir (no run.json)")
    try:
        info = json.loads(run_file.read_text())
        return info, from_dict(Config, info["config"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise WorkdirError(f"{run_file}: unreadable ({type(e).__name__}: {e}); the workdir's record is damaged") from None


def find_latest_pretrain(root: str | Path = "runs") -> Path:
    """The pretrain workdir under ``root`` with the newest checkpoints; a workdir whose run.json is damaged is
    skipped with a warning naming it (it is not a candidate, but it must not hide the others)."""
    cands = []
    for p in sorted(Path(root).glob("*/run.json")):
        try:
            stage = json.loads(p.read_text()).get("stage")
        except (OSError, ValueError, AttributeError) as e:
            print(f"warning: {p}: unreadable ({type(e).__name__}); not considered as the latest pretraining",
                  file=sys.stderr)
            continue
        if stage == "pretrain" and (p.parent / "checkpoints").is_dir():
            cands.append(p.parent)
    if not cands:
        raise WorkdirError(f"no pretrain workdir under {root}/; run bin/train --stage pretrain first or pass --from")
    return max(cands, key=lambda p: (p / "checkpoints").stat().st_mtime)
