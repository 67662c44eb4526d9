"""The training stages: layerwise pretraining, distillation, auxiliary fine-tuning.

``run_pretrain`` trains the ``LayerwiseModel`` on NN-Net pairs; ``run_finetune``
distills a pretrain checkpoint (stage 1 + P1) into a ``DistilledModel`` and fine-
tunes it on CamNet quadruplets with an optional auxiliary loss. Each writes the
workdir described in ``distillpose_jax.checkpoint`` and skips finished work.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

from distillpose_jax.infra import atomic, parallel
from distillpose_jax.infra.errors import note
from distillpose_jax import poses
from distillpose_jax.checkpoint import latest_step, restore_raw
from distillpose_jax.workdir import WorkdirError, WorkdirLock, check_workdir, find_latest_pretrain, read_run, run_name
from distillpose_jax.config import Config, ConfigError, to_dict
from distillpose_jax.convert import load_imagenet_encoder, replace_encoder
from distillpose_jax.data import camnet, mining
from distillpose_jax.data import pairs
from distillpose_jax.data.pipeline import (
    EpochSampler,
    ImageStore,
    PairSource,
    QuadSource,
)
from distillpose_jax.data.resolve import holdout_view, load_extra_scenes, load_scenes
from distillpose_jax.data.sevenscenes import data_fingerprint
from distillpose_jax.models import distill_variables, distilled_model, init_variables, layerwise_model
from distillpose_jax.train import steps
from distillpose_jax.train.trainer import Trainer

# ------------------------------------------------------------------ data preparation

@dataclasses.dataclass(frozen=True)
class TrainingLists:
    """Training lists mined once for several stages of one study (``mine_training_lists``), each with its source
    record: a stage uses a list only where the record equals its own (the same data and settings), else it
    mines its own; either way it writes its copy into its workdir. Passed in memory, not read back from the
    files: the files round the labels and overlaps to 6 decimals."""

    nnnet: tuple[dict, pairs.PairList] | None = None
    camnet: tuple[dict, pairs.Quadruplets, dict] | None = None  # (source, quadruplets, the miner's report)

    def get(self, kind: str, source: dict):
        """The list of ``kind`` ("nnnet" or "camnet") as (list, ...) where it was mined from ``source``, else None."""
        item = getattr(self, kind)
        return item[1:] if item is not None and item[0] == source else None


def _source(cfg: Config, info: dict, kind: str) -> dict:
    """What a derived list in a workdir is made from: the data (fingerprint), the split view, and the config
    group its miner reads. Recorded beside the list (``NAME.source.json``) and compared by every reader."""
    group = {"nnnet": to_dict(cfg.nnnet), "val": to_dict(cfg.nnnet), "camnet": to_dict(cfg.camnet)}[kind]
    source = {"kind": kind, "data": info["data"]["fingerprint"], "scenes": list(cfg.data.scenes),
              "holdout_fraction": cfg.data.holdout_fraction, kind if kind != "val" else "nnnet": group}
    if "extra" in info["data"]:
        source["extra"] = info["data"]["extra"]
    return source


def _source_path(path: Path) -> Path:
    return path.with_name(path.name + ".source.json")


def _derived_is_current(path: Path, source: dict, say: bool) -> bool:
    """Whether ``path`` exists and was made from ``source``; a list made from other data or settings (a first
    run that died before its first checkpoint, then a corrected command) is remade, with a note where ``say``
    (one process of several: the others remake it silently)."""
    if not path.is_file():
        return False
    try:
        recorded = json.loads(_source_path(path).read_text())
    except (OSError, ValueError):
        recorded = None
    if recorded == source:
        return True
    if say:
        why = "records no source" if recorded is None else "was made from other data or settings"
        print(f"note: {path} {why}; making it again", file=sys.stderr)
    return False


def _write_derived(path: Path, source: dict, write) -> None:
    """The list first, then its source record: a list without a record (a kill in between) is remade.
    Every process mines the same list (deterministic); only process 0 writes it."""
    if not parallel.is_primary():
        return
    _source_path(path).unlink(missing_ok=True)
    write()
    atomic.write_json(_source_path(path), source, indent=1, sort_keys=True)


def _val_pairs(cfg: Config, workdir: Path, scenes, info: dict, progress: bool, reuse_from: Path | None = None) -> pairs.PairList:
    """Validation pairs (the view's test frames as queries, its training frames as database), made once per
    workdir: real test frames, or with ``data.holdout_fraction`` the held-out ends of the training sequences.
    Fine-tuning reuses the pretraining's pairs only when they were made from the same data and settings."""
    source = _source(cfg, info, "val")
    for d in ([reuse_from] if reuse_from else []) + [workdir]:
        if _derived_is_current(d / "val_pairs.txt", source, progress and parallel.is_primary() and d == workdir):
            return pairs.read_nnnet_pairs(d / "val_pairs.txt")
    val_cfg = dataclasses.replace(cfg.nnnet, pairs_per_frame=1, seed=cfg.nnnet.seed + 1)
    with_queries = {k: sc for k, sc in scenes.items() if sc.test}  # not data.extra_roots' scenes: they have none
    val = mining.make_nnnet_pairs(with_queries, val_cfg, progress, query_split="test")
    _write_derived(workdir / "val_pairs.txt", source, lambda: pairs.write_nnnet_pairs(workdir / "val_pairs.txt", val))
    return val


def workdir_pairs(cfg: Config, workdir: Path, scenes, info: dict, progress: bool,
                  lists: TrainingLists = TrainingLists()) -> tuple[pairs.PairList, pairs.PairList]:
    """A pretraining workdir's NN-Net training pairs (the config's list; else the workdir's own when its recorded
    source is current; else those of ``lists`` mined from the same source, or mined here; written with their
    source) and its validation pairs."""
    train_file = workdir / "nnnet_pairs.txt"
    source = _source(cfg, info, "nnnet")
    if cfg.data.nnnet_pairs:
        train = pairs.read_nnnet_pairs(cfg.data.nnnet_pairs)
        pairs.check_pairs_against(train, scenes, cfg.data.nnnet_pairs, train_only=True)
    elif _derived_is_current(train_file, source, parallel.is_primary()):
        train = pairs.read_nnnet_pairs(train_file)
    else:
        given = lists.get("nnnet", source)
        train = given[0] if given else mining.make_nnnet_pairs(scenes, cfg.nnnet, progress)
        _write_derived(train_file, source, lambda: pairs.write_nnnet_pairs(train_file, train))
    return train, _val_pairs(cfg, workdir, scenes, info, progress)


def _quadruplets(cfg: Config, workdir: Path, scenes, info: dict, progress: bool, lists: TrainingLists) -> pairs.Quadruplets:
    path = workdir / "camnet_quadruplets.txt"
    source = _source(cfg, info, "camnet")
    if cfg.data.quadruplets:
        quads = pairs.read_quadruplets(cfg.data.quadruplets)
        pairs.check_quadruplets_against(quads, scenes, cfg.data.quadruplets, train_only=True)
        return quads
    if _derived_is_current(path, source, parallel.is_primary()):
        return pairs.read_quadruplets(path)
    quads, report = lists.get("camnet", source) or camnet.mine_camnet_quadruplets(scenes, cfg.camnet, progress)
    if progress:
        for line in camnet.camnet_report(report):
            note(line)
    if len(quads) == 0:
        raise ConfigError("no CamNet quadruplet could be mined with the camnet.* thresholds; relax them with --set")
    if parallel.is_primary():
        atomic.write_json(workdir / "camnet_thresholds.json", report, indent=1)
    _write_derived(path, source, lambda: pairs.write_quadruplets(path, quads))
    return quads


# ------------------------------------------------------------------ stages

def _info(stage: str, cfg: Config, **extra) -> dict:
    return {"stage": stage, "config": to_dict(cfg), **extra}


def _training_scenes(cfg: Config, progress: bool, loaded: tuple | None = None) -> tuple[dict, dict, dict]:
    """(the data record of ``run.json``, every scene read (the target's and data.extra_roots'), the scenes as
    training sees them: ``holdout_view`` of the target's (without the held-out frames, which validate) and the
    extra scenes' training frames). ``loaded``: the target's (root, scenes) read already."""
    root, all_scenes = loaded or load_scenes(cfg.data, verbose=progress)
    record = {"root": str(root), "fingerprint": data_fingerprint(all_scenes)}
    extra = load_extra_scenes(cfg.data, all_scenes)
    if extra:  # recorded apart: the target's fingerprint is what evaluation and databases compare
        record["extra"] = {"roots": list(cfg.data.extra_roots), "fingerprint": data_fingerprint(extra)}
        if progress:
            note(f"training also on {len(extra)} scenes of data.extra_roots ({sum(len(s.train) for s in extra.values())} "
                 f"frames beside {sum(len(s.train) for s in all_scenes.values())})")
    return record, {**all_scenes, **extra}, {**holdout_view(all_scenes, cfg.data.holdout_fraction), **extra}


def _training_data(cfg: Config, workdir: Path, info: dict, progress: bool):
    """Load the data, record it in ``info`` and check the workdir against it; the image cache of every frame
    and the scenes as training sees them (``_training_scenes``)."""
    info["data"], every, scenes = _training_scenes(cfg, progress)
    # the poses' unit, for the validation lines ("units": a capture of unknown scale); not part of the resume identity
    info["units"] = "m" if all(getattr(sc, "units", "m") == "m" for sc in scenes.values()) else "units"
    check_workdir(workdir, info)
    parallel.barrier("workdir checked")  # run.json is written (by process 0) before any process trains
    return ImageStore(every, cfg.data.image_size, progress=progress), scenes


def mine_training_lists(cfg: Config, root, scenes: dict, progress: bool = False) -> TrainingLists:
    """The NN-Net pairs and CamNet quadruplets the stages would mine from ``cfg``'s data, ``scenes`` read from
    ``root`` (``data.root``'s; data.extra_roots' are read here). A list the config names in ``data.nnnet_pairs``
    / ``data.quadruplets`` is not mined: None."""
    record, _, scenes = _training_scenes(cfg, progress, (root, scenes))
    info = {"data": record}
    nnnet = None if cfg.data.nnnet_pairs else (_source(cfg, info, "nnnet"), mining.make_nnnet_pairs(scenes, cfg.nnnet, progress))
    quads = None if cfg.data.quadruplets else (_source(cfg, info, "camnet"),
                                               *camnet.mine_camnet_quadruplets(scenes, cfg.camnet, progress))
    return TrainingLists(nnnet, quads)


def run_pretrain(cfg: Config, workdir: str | Path, progress: bool = True, stop_after: int | None = None,
                 lists: TrainingLists = TrainingLists()) -> dict:
    """Layerwise pretraining (stages 1-4, heads P1..P4, L_PL summed over the heads) on NN-Net pairs (``lists``:
    pairs mined already, used where mined from this run's data and settings).

    The workdir is locked before anything in it is checked or written (a second run on it fails at once)."""
    with WorkdirLock(workdir):
        return _pretrain(cfg, Path(workdir), progress and parallel.is_primary(), stop_after, lists)


def _pretrain(cfg: Config, workdir: Path, progress: bool, stop_after: int | None, lists: TrainingLists) -> dict:
    info = _info("pretrain", cfg)
    store, scenes = _training_data(cfg, workdir, info, progress)
    train_pairs, val_pairs = workdir_pairs(cfg, workdir, scenes, info, progress, lists)
    aug = cfg.augment
    source = PairSource.from_pairs(store, train_pairs, scenes, cfg.data.frame, aug.swap, cfg.run.seed)
    val = PairSource.from_pairs(store, val_pairs, scenes, cfg.data.frame, False, cfg.run.seed)
    model = layerwise_model(cfg, cfg.pretrain.precision)
    tx = steps.make_optimizer(cfg.pretrain)
    encoder_init = None
    if cfg.model.init:
        encoder_init = load_imagenet_encoder(cfg.model.init.partition("=")[2], num_stages=4)

    def init_state(key):
        v = init_variables(model, key, cfg.data.image_size)
        if encoder_init is not None:
            v = replace_encoder(v, encoder_init)
        return steps.TrainState.create(apply_fn=model.apply, params={"model": v["params"]}, tx=tx,
                                   batch_stats=v["batch_stats"])

    trainer = Trainer(
        workdir=workdir, cfg=cfg, opt_cfg=cfg.pretrain, info=info,
        sampler=EpochSampler(len(source), cfg.pretrain.batch_size, cfg.run.seed), source=source, val_source=val,
        init_state_fn=init_state, init_key=jax.random.key(cfg.run.seed), items="pairs",
        step_fn=steps.bind(steps.pretrain_step, model=model, beta=cfg.loss.beta, augment_cfg=aug),
        eval_fn=steps.bind(steps.pretrain_eval_step, model=model), progress=progress)
    return trainer.run(stop_after)


def distill(from_dir: str | Path, cfg: Config, seed: int = 0) -> dict:
    """Distilled variables (stage 1 + P1, plus a fresh aux head) from a pretrain workdir's latest checkpoint."""
    raw, meta = restore_raw(Path(from_dir))
    if meta.get("stage") != "pretrain":
        raise WorkdirError(f"{from_dir} holds a {meta.get('stage')} checkpoint, not a pretrain one")
    if (Path(from_dir) / "run.json").is_file():  # the head widths are the pretrained model's, whatever the config says
        _, pre_cfg = read_run(from_dir)
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, head_hidden=pre_cfg.model.head_hidden))
    pre = {"params": raw["params"]["model"], "batch_stats": raw["batch_stats"]}
    return distill_variables(pre, init_variables(distilled_model(cfg), jax.random.key(seed), cfg.data.image_size))


def run_finetune(cfg: Config, workdir: str | Path, from_dir: str | Path | None = None, progress: bool = True,
                 stop_after: int | None = None, lists: TrainingLists = TrainingLists()) -> dict:
    """Distil ``from_dir`` (stage 1 + P1) and fine-tune it on CamNet quadruplets with ``cfg.aux`` (``lists``:
    quadruplets mined already, as for pretraining); the workdir is locked first, as for pretraining."""
    with WorkdirLock(workdir):
        return _finetune(cfg, Path(workdir), from_dir, progress and parallel.is_primary(), stop_after, lists)


def _finetune(cfg: Config, workdir: Path, from_dir: str | Path | None, progress: bool, stop_after: int | None,
              lists: TrainingLists) -> dict:
    from_dir = Path(from_dir) if from_dir else find_latest_pretrain(workdir.parent)
    info = _info("finetune", cfg, source=str(from_dir), name=run_name(cfg))
    store, scenes = _training_data(cfg, workdir, info, progress)
    quads = _quadruplets(cfg, workdir, scenes, info, progress, lists)
    val_pairs = _val_pairs(cfg, workdir, scenes, info, progress, reuse_from=Path(from_dir))
    aug = cfg.augment
    source = QuadSource.from_quadruplets(store, quads, scenes, cfg.data.frame, aug.swap, cfg.run.seed)
    val = PairSource.from_pairs(store, val_pairs, scenes, cfg.data.frame, False, cfg.run.seed)
    model = distilled_model(cfg, cfg.finetune.precision)
    aux, has_lv = cfg.aux.name or None, cfg.aux.homoscedastic
    tx = steps.make_optimizer(cfg.finetune, has_lv)
    start_vars = None
    if not (workdir / "checkpoints").is_dir() or latest_step(workdir) is None:
        start_vars = distill(from_dir, cfg, cfg.run.seed)

    def init_state(key):
        # resuming: only the shapes matter, the checkpoint supplies the values
        v = init_variables(model, key, cfg.data.image_size) if start_vars is None else start_vars
        params = {"model": v["params"]}
        if has_lv:
            params["log_vars"] = {"pose": jnp.asarray(cfg.loss.init_log_var_pose, jnp.float32),
                                  "aux": jnp.asarray(cfg.loss.init_log_var_aux, jnp.float32)}
        return steps.TrainState.create(apply_fn=model.apply, params=params, tx=tx, batch_stats=v["batch_stats"])

    step = steps.bind(steps.finetune_step, model=model, aux=aux, homoscedastic=has_lv, beta=cfg.loss.beta,
                      margin=cfg.loss.margin, aux_weight=cfg.loss.aux_weight, augment_cfg=aug,
                      freeze_batchnorm=cfg.finetune.freeze_batchnorm)
    trainer = Trainer(
        workdir=workdir, cfg=cfg, opt_cfg=cfg.finetune, info=info,
        sampler=EpochSampler(len(source), cfg.finetune.batch_size, cfg.run.seed), source=source, val_source=val,
        init_state_fn=init_state, init_key=jax.random.key(0), items="quadruplets", step_fn=step,
        eval_fn=steps.bind(steps.distilled_eval_step, model=model), progress=progress)
    return trainer.run(stop_after)


def validation_score(workdir: str | Path, head: str = "P1") -> dict:
    """The last validation line of a workdir (``metrics.jsonl``) for one head, with its ``poses.pose_score``."""
    path = Path(workdir) / "metrics.jsonl"
    vals = [r["val"] for r in map(json.loads, path.read_text().splitlines()) if "val" in r] if path.is_file() else []
    if not vals or f"{head}_t" not in vals[-1]:
        raise WorkdirError(f"{workdir}: no validation line for {head} in metrics.jsonl (has it finished training?)")
    t, r = vals[-1][f"{head}_t"], vals[-1][f"{head}_r"]
    return {"workdir": str(workdir), "t_median_m": t, "r_median_deg": r, "score": float(poses.pose_score(t, r))}


def select_pretrain(workdirs: list[str | Path]) -> tuple[Path, list[dict]]:
    """The pretraining run whose P1 (the head that distillation keeps) scores best on its validation pairs."""
    scores = [validation_score(wd, "P1") for wd in workdirs]
    best = min(scores, key=lambda s: s["score"])
    return Path(best["workdir"]), scores
