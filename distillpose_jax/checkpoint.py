"""Workdirs: their layout, ``run.json``, Orbax checkpoints, and the model a workdir's config describes.

A training workdir holds::

    run.json               stage, row name, source workdir and the full resolved config
    config.json            the resolved config alone (human-readable)
    nnnet_pairs.txt / val_pairs.txt / camnet_quadruplets.txt   the data it trained on
    checkpoints/<step>/    Orbax: TrainState + data position (epoch, step) + meta
    metrics.jsonl          one JSON object per log step and per epoch
    tb/                    TensorBoard scalars

Both training (writing) and inference (reading) go through this module, so
inference never imports the training code.
"""

from __future__ import annotations

import json
from pathlib import Path

import orbax.checkpoint as ocp

from distillpose_jax.config import STAGE_KEYS, Config, ConfigError, from_dict, to_dict
from distillpose_jax.auxiliary import get as get_aux
from distillpose_jax.models import DistilledModel, LayerwiseModel

RESUME_TOLERANT = {"run.log_every", "run.checkpoint_every", "run.keep_checkpoints", "pretrain.epochs", "finetune.epochs"}


class WorkdirError(ConfigError):
    pass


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
    return "L1 (PL, fine-tuned)" if not cfg.aux.name else f"L1 ({variant(cfg)})"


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
    if run_file.is_file():
        old = json.loads(run_file.read_text())
        if old.get("stage") != info["stage"]:
            raise WorkdirError(
                f"{workdir} holds a run with stage={old.get('stage')!r}, this command asks for stage={info['stage']!r}; "
                "use another --workdir (or delete that one)")
        a, b = identity(info["stage"], old["config"]), identity(info["stage"], info["config"])
        diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        if diff:
            details = ", ".join(f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in diff)
            raise WorkdirError(f"{workdir} was trained with a different config ({details}); "
                               "resume with the same config or use another --workdir")
    workdir.mkdir(parents=True, exist_ok=True)
    run_file.write_text(json.dumps(info, indent=1) + "\n")
    (workdir / "config.json").write_text(json.dumps(info["config"], indent=1, sort_keys=True) + "\n")


def checkpoint_manager(workdir: Path, keep: int = 3, read_only: bool = False) -> ocp.CheckpointManager:
    """Synchronous saves (a checkpoint is complete when save returns); ``read_only`` only opens existing ones."""
    options = ocp.CheckpointManagerOptions(max_to_keep=None if read_only else keep, create=not read_only,
                                           enable_async_checkpointing=False)
    return ocp.CheckpointManager(Path(workdir).resolve() / "checkpoints", options=options, item_names=("state", "meta"))


def latest_step(workdir: Path) -> int | None:
    mgr = checkpoint_manager(workdir, read_only=True)
    step = mgr.latest_step()
    mgr.close()
    return step


def restore_raw(workdir: Path, step: int | None = None) -> tuple[dict, dict]:
    """The latest (or given) checkpoint of a workdir as plain arrays, without knowing its structure."""
    mgr = checkpoint_manager(workdir, read_only=True)
    step = mgr.latest_step() if step is None else step
    if step is None:
        raise WorkdirError(f"{workdir}: no checkpoint found (train it first)")
    out = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(), meta=ocp.args.JsonRestore()))
    mgr.close()
    return out["state"], out["meta"]



def read_run(workdir: str | Path) -> tuple[dict, Config]:
    """``run.json`` of a workdir and the Config it records."""
    run_file = Path(workdir) / "run.json"
    if not run_file.is_file():
        raise WorkdirError(f"{workdir}: not a training workdir (no run.json)")
    info = json.loads(run_file.read_text())
    return info, from_dict(Config, info["config"])


def save_checkpoint(mgr: ocp.CheckpointManager, step: int, state, meta: dict) -> None:
    """One synchronous save of a train state (or plain variables tree) and its JSON meta."""
    mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)), force=True)
    mgr.wait_until_finished()


def save_variables(workdir: str | Path, variables: dict, cfg: Config, source: str = "") -> None:
    """Store distilled variables as a loadable workdir (``bin/train --stage distill``)."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    info = {"stage": "distilled", "config": to_dict(cfg), "source": source, "name": "L1 (distilled)"}
    (workdir / "run.json").write_text(json.dumps(info, indent=1) + "\n")
    mgr = checkpoint_manager(workdir)
    state = {"params": {"model": variables["params"]}, "batch_stats": variables["batch_stats"]}
    save_checkpoint(mgr, 0, state, {"stage": "distilled", "step": 0})
    mgr.close()


def layerwise_model(cfg: Config) -> LayerwiseModel:
    return LayerwiseModel(head_hidden=(cfg.model.head_hidden,) * 4)


def distilled_model(cfg: Config) -> DistilledModel:
    """Stage 1 + P1, plus the auxiliary head when ``cfg.aux.name`` is a loss with one (PA, PF)."""
    head = cfg.aux.name if cfg.aux.name and get_aux(cfg.aux.name).head_outputs else None
    return DistilledModel(head_hidden=cfg.model.head_hidden, aux=head, aux_hidden=cfg.model.aux_hidden)


def find_latest_pretrain(root: str | Path = "runs") -> Path:
    cands = [p.parent for p in Path(root).glob("*/run.json")
             if json.loads(p.read_text()).get("stage") == "pretrain" and (p.parent / "checkpoints").is_dir()]
    if not cands:
        raise WorkdirError(f"no pretrain workdir under {root}/; run bin/train --stage pretrain first or pass --from")
    return max(cands, key=lambda p: (p / "checkpoints").stat().st_mtime)
