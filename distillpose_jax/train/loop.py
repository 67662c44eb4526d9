"""The training driver: data, sharded state, the jitted step, logging, validation, checkpoints, resume.

``run_pretrain`` trains the ``LayerwiseModel`` on NN-Net pairs; ``run_finetune``
distills a pretrain checkpoint (stage 1 + P1) into a ``DistilledModel`` and fine-
tunes it on CamNet quadruplets with an optional auxiliary loss. Both write into a
workdir::

    run.json               stage, aux, homoscedastic and the full resolved config
    config.json            the resolved config alone (human-readable)
    nnnet_pairs.txt / val_pairs.txt / camnet_quadruplets.txt   the data it trained on
    checkpoints/<step>/    Orbax: TrainState + data position (epoch, step) + meta
    metrics.jsonl          one JSON object per log step and per epoch
    tb/                    TensorBoard scalars

Re-running the same command in the same workdir resumes from the latest
checkpoint; all randomness is a function of (seed, epoch, index), so a resumed
run ends with exactly the parameters of an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from distillpose_jax import parallel
from distillpose_jax.config import AUX_CHOICES, Config, ConfigError, to_dict
from distillpose_jax.data import mining, pairs as P
from distillpose_jax.data.pipeline import EpochSampler, ImageStore, PairSource, QuadSource, padded_batches
from distillpose_jax.data.resolve import load_scenes
from distillpose_jax.models import DistilledModel, LayerwiseModel, distill_variables
from distillpose_jax.train import steps as S
from distillpose_jax.train.tensorboard import SummaryWriter

RESUME_TOLERANT = {"run.log_every", "run.checkpoint_every", "run.keep_checkpoints", "pretrain.epochs", "finetune.epochs"}


class TrainingDivergedError(RuntimeError):
    pass


class WorkdirError(ConfigError):
    pass


def default_workdir(stage: str, aux: str | None = None, homoscedastic: bool = False, root: str = "runs") -> Path:
    if stage == "pretrain":
        return Path(root) / "pretrain"
    return Path(root) / ("finetune-" + "PL" + (f"+{aux}" if aux else "") + ("+H" if homoscedastic else ""))


def run_name(aux: str | None, homoscedastic: bool) -> str:
    """The paper's row name, e.g. 'L1 (PL+PA+H)'; plain PL fine-tuning is 'L1 (PL, fine-tuned)' (the paper's
    'L1 (PL)' row is the pretrained model's first head)."""
    if aux is None:
        return "L1 (PL, fine-tuned)"
    return "L1 (PL" + f"+{aux}" + ("+H" if homoscedastic else "") + ")"


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def check_workdir(workdir: Path, info: dict) -> None:
    """Refuse a workdir of another stage or an incompatible config; write run.json otherwise."""
    run_file = workdir / "run.json"
    if run_file.is_file():
        old = json.loads(run_file.read_text())
        for key in ("stage", "aux", "homoscedastic"):
            if old.get(key) != info.get(key):
                raise WorkdirError(
                    f"{workdir} holds a run with {key}={old.get(key)!r}, this command asks for {key}={info.get(key)!r}; "
                    "use another --workdir (or delete that one)")
        a, b = _flat(old["config"]), _flat(json.loads(json.dumps(info["config"])))  # tuples read back as lists
        diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k) and k not in RESUME_TOLERANT)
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


def _latest_step(workdir: Path) -> int | None:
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


def _median_report(errs: list[dict]) -> dict:
    cat = {k: np.concatenate([np.asarray(e[k]) for e in errs]) for k in errs[0]}
    m = cat.pop("mask") > 0
    return {k: float(np.median(v[m])) for k, v in cat.items()}


class Trainer:
    """Shared loop for both stages."""

    def __init__(self, *, workdir: Path, cfg: Config, opt_cfg, info: dict, sampler: EpochSampler, source,
                 val_source: PairSource | None, init_state_fn, step_fn, eval_fn, items: str, progress: bool = True):
        self.workdir, self.cfg, self.opt_cfg, self.info = Path(workdir), cfg, opt_cfg, info
        self.sampler, self.source, self.val_source = sampler, source, val_source
        self.items, self.progress = items, progress
        self.mesh = parallel.make_mesh()
        parallel.check_batch_size(opt_cfg.batch_size, self.mesh, f"{info['stage']}.batch_size")
        rep, data = parallel.replicated(self.mesh), parallel.batch_sharded(self.mesh)
        # Shapes first, then one jitted init straight into the replicated layout.
        abstract = jax.eval_shape(init_state_fn)
        self.state_sharding = jax.tree_util.tree_map(lambda _: rep, abstract)
        self.abstract_state = jax.tree_util.tree_map(
            lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), abstract, self.state_sharding)
        self._init = jax.jit(init_state_fn, out_shardings=self.state_sharding)
        self.step_fn = jax.jit(step_fn, in_shardings=(self.state_sharding, data), out_shardings=(self.state_sharding, rep),
                               donate_argnums=0)
        self.eval_fn = jax.jit(eval_fn, in_shardings=(self.state_sharding, data), out_shardings=rep)
        self.acc_fn = jax.jit(S.sum_metrics)

    # ---------------------------------------------------------------- helpers
    def _batch(self, indices, epoch):
        local = self.source.batch(indices[parallel.local_slice(len(indices))], epoch)
        return parallel.shard_batch(local, self.mesh)

    def validate(self, state) -> dict:
        if self.val_source is None or len(self.val_source) == 0:
            return {}
        n = min(len(self.val_source), self.cfg.run.eval_pairs)
        errs = []
        for idx, mask in padded_batches(n, self.opt_cfg.batch_size):
            b = self.val_source.batch(idx, epoch=0)
            b["mask"] = mask
            sl = parallel.local_slice(len(idx))
            errs.append(jax.device_get(self.eval_fn(state, parallel.shard_batch({k: v[sl] for k, v in b.items()}, self.mesh))))
        return _median_report(errs)

    def _log(self, record: dict, tb: SummaryWriter | None) -> None:
        with open(self.workdir / "metrics.jsonl", "a") as f:
            f.write(json.dumps(record) + "\n")
        if tb is not None:
            scalars = {k: v for k, v in _flat(record).items() if isinstance(v, (int, float)) and k not in ("step", "epoch")}
            tb.scalars(record["step"], scalars)

    def _save(self, mgr, state, step: int, extra: dict) -> None:
        epoch, in_epoch = self.sampler.position(step)
        meta = {"step": step, "epoch": epoch, "step_in_epoch": in_epoch, **self.info_meta(), **extra}
        mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)), force=True)
        mgr.wait_until_finished()

    def info_meta(self) -> dict:
        return {k: self.info[k] for k in ("stage", "aux", "homoscedastic")}

    # ---------------------------------------------------------------- the loop
    def run(self, stop_after: int | None = None) -> dict:
        from tqdm.auto import tqdm

        mgr = checkpoint_manager(self.workdir, self.cfg.run.keep_checkpoints)
        latest = mgr.latest_step()
        if latest is not None:
            restored = mgr.restore(latest, args=ocp.args.Composite(state=ocp.args.StandardRestore(self.abstract_state),
                                                                   meta=ocp.args.JsonRestore()))
            state = restored["state"]
            if self.progress:
                print(f"resuming {self.workdir} from step {latest}", file=sys.stderr)
        else:
            state = self._init()
        step = int(jax.device_get(state.step))
        spe = self.sampler.steps_per_epoch
        total = self.opt_cfg.epochs * spe
        tb = SummaryWriter(self.workdir / "tb") if jax.process_index() == 0 else None
        acc, last_log_t, last_log_step = None, time.perf_counter(), step
        start_t, start_step = time.perf_counter(), step
        ran, val = 0, None
        try:
            while step < total:
                epoch, in_epoch = self.sampler.position(step)
                bar = tqdm(total=spe, initial=in_epoch, desc=f"{self.info['stage']} epoch {epoch + 1}/{self.opt_cfg.epochs}",
                           unit="step", disable=not self.progress, file=sys.stderr, leave=False)
                while in_epoch < spe:
                    batch = self._batch(self.sampler.indices(epoch, in_epoch), epoch)
                    state, metrics = self.step_fn(state, batch)
                    acc = self.acc_fn(acc, metrics)
                    step += 1
                    in_epoch += 1
                    ran += 1
                    bar.update(1)
                    at_log = step % self.cfg.run.log_every == 0 or in_epoch == spe
                    at_ckpt = step % self.cfg.run.checkpoint_every == 0 or in_epoch == spe
                    if at_log or at_ckpt:
                        host = jax.device_get(acc)
                        count = float(host.pop("count"))
                        means = {k: float(v) / count for k, v in host.items()}
                        if not all(math.isfinite(v) for v in means.values()):
                            raise TrainingDivergedError(
                                f"non-finite loss or gradient by step {step} (epoch {epoch + 1}): {means}; "
                                f"the last good checkpoint (step {mgr.latest_step()}) is intact")
                        now = time.perf_counter()
                        rate = (step - last_log_step) * self.opt_cfg.batch_size / max(now - last_log_t, 1e-9)
                        last_log_t, last_log_step, acc = now, step, None
                        self._log({"step": step, "epoch": epoch + 1, f"{self.items}_per_s": rate, **means}, tb)
                        bar.set_postfix(loss=f"{means['loss']:.4f}", **{f"{self.items}/s": f"{rate:.1f}"})
                        if at_ckpt:
                            self._save(mgr, state, step, {})
                    if stop_after is not None and ran >= stop_after:
                        raise KeyboardInterrupt
                bar.close()
                val = self.validate(state)
                elapsed = time.perf_counter() - start_t
                eta = elapsed / max(step - start_step, 1) * (total - step)
                self._log({"step": step, "epoch": epoch + 1, "val": val}, tb)
                if self.progress:
                    heads = sorted({k.split("_")[0] for k in val})
                    summary = "  ".join(f"{h} {val[h + '_t']:.3f} m {val[h + '_r']:.2f} deg" for h in heads)
                    print(f"[{self.info['stage']}] epoch {epoch + 1}/{self.opt_cfg.epochs} step {step}  "
                          f"val median: {summary}  elapsed {elapsed:.0f} s  ETA {eta:.0f} s", file=sys.stderr)
        except KeyboardInterrupt:
            if step > (mgr.latest_step() or 0):
                self._save(mgr, state, step, {"interrupted": True})
            mgr.close()
            if tb:
                tb.close()
            if stop_after is not None:
                return {"state": state, "step": step, "interrupted": True}
            raise
        if step > (mgr.latest_step() or -1):
            self._save(mgr, state, step, {})
        mgr.close()
        if tb:
            tb.close()
        # The last epoch's validation is the final one; a resumed, already finished run computes it afresh.
        return {"state": state, "step": step, "val": val if val is not None else self.validate(state), "interrupted": False}


# ------------------------------------------------------------------ data preparation

def _val_pairs(cfg: Config, workdir: Path, scenes, progress: bool, reuse_from: Path | None = None) -> P.PairList:
    """Held-out pairs (test frames as queries, training frames as database), made once per workdir."""
    for d in ([reuse_from] if reuse_from else []) + [workdir]:
        if (d / "val_pairs.txt").is_file():
            return P.read_nnnet_pairs(d / "val_pairs.txt")
    val_cfg = dataclasses.replace(cfg.nnnet, pairs_per_frame=1, seed=cfg.nnnet.seed + 1)
    val = mining.make_nnnet_pairs(scenes, val_cfg, progress, query_split="test")
    P.write_nnnet_pairs(workdir / "val_pairs.txt", val)
    return val


def _pairs(cfg: Config, workdir: Path, scenes, progress: bool) -> tuple[P.PairList, P.PairList]:
    train_file = workdir / "nnnet_pairs.txt"
    if cfg.data.nnnet_pairs:
        train = P.read_nnnet_pairs(cfg.data.nnnet_pairs)
        P.check_pairs_against(train, scenes, cfg.data.nnnet_pairs)
    elif train_file.is_file():
        train = P.read_nnnet_pairs(train_file)
    else:
        train = mining.make_nnnet_pairs(scenes, cfg.nnnet, progress)
        P.write_nnnet_pairs(train_file, train)
    return train, _val_pairs(cfg, workdir, scenes, progress)


def _quadruplets(cfg: Config, workdir: Path, scenes, progress: bool) -> P.Quadruplets:
    path = workdir / "camnet_quadruplets.txt"
    if cfg.data.quadruplets:
        return P.read_quadruplets(cfg.data.quadruplets)
    if path.is_file():
        return P.read_quadruplets(path)
    quads, skipped = mining.mine_camnet_quadruplets(scenes, cfg.camnet, progress)
    for name, sk in skipped.items():
        if sk["anchors"] and progress:
            print(f"{name}: skipped {sk['anchors']} anchors without a valid partner of every kind "
                  f"(easy {sk['easy']}, medium {sk['medium']}, hard {sk['hard']})", file=sys.stderr)
    if len(quads) == 0:
        raise ConfigError("no CamNet quadruplet could be mined with the camnet.* thresholds; relax them with --set")
    P.write_quadruplets(path, quads)
    return quads


# ------------------------------------------------------------------ stages

def _info(stage, cfg, aux=None, homoscedastic=False, **extra):
    return {"stage": stage, "aux": aux, "homoscedastic": homoscedastic, "config": to_dict(cfg), **extra}


def run_pretrain(cfg: Config, workdir: str | Path, data: str | None = None, init: str | None = None,
                 progress: bool = True, stop_after: int | None = None) -> dict:
    workdir = Path(workdir)
    check_workdir(workdir, _info("pretrain", cfg, init=init))
    root, scenes = load_scenes(cfg.data, data, progress)
    store = ImageStore(scenes, cfg.data.image_size, progress=progress)
    train_pairs, val_pairs = _pairs(cfg, workdir, scenes, progress)
    aug = cfg.augment
    source = PairSource.from_pairs(store, train_pairs, scenes, cfg.data.frame, aug.swap, cfg.run.seed)
    val = PairSource.from_pairs(store, val_pairs, scenes, cfg.data.frame, False, cfg.run.seed)
    model = LayerwiseModel(head_hidden=(cfg.model.head_hidden,) * 4)
    tx = S.make_optimizer(cfg.pretrain)
    s = cfg.data.image_size
    encoder_init = None
    if init:
        from distillpose_jax.convert import load_imagenet_encoder

        encoder_init = load_imagenet_encoder(init, num_stages=4)

    def init_state():
        x = jnp.zeros((1, s, s, 3), jnp.uint8)
        v = model.init(jax.random.key(cfg.run.seed), x, x)
        if encoder_init is not None:
            v = {col: {**tree, "encoder": encoder_init[col]} for col, tree in v.items()}
        return S.TrainState.create(apply_fn=model.apply, params={"model": v["params"]}, tx=tx,
                                   batch_stats=v["batch_stats"])

    trainer = Trainer(
        workdir=workdir, cfg=cfg, opt_cfg=cfg.pretrain, info=_info("pretrain", cfg, init=init),
        sampler=EpochSampler(len(source), cfg.pretrain.batch_size, cfg.run.seed), source=source, val_source=val,
        init_state_fn=init_state, items="pairs",
        step_fn=functools.partial(S.pretrain_step, model=model, beta=cfg.loss.beta, augment_cfg=aug),
        eval_fn=functools.partial(S.pretrain_eval_step, model=model), progress=progress)
    return trainer.run(stop_after)


def find_latest_pretrain(root: str | Path = "runs") -> Path:
    cands = [p.parent for p in Path(root).glob("*/run.json")
             if json.loads(p.read_text()).get("stage") == "pretrain" and (p.parent / "checkpoints").is_dir()]
    if not cands:
        raise WorkdirError(f"no pretrain workdir under {root}/; run bin/train --stage pretrain first or pass --from")
    return max(cands, key=lambda p: (p / "checkpoints").stat().st_mtime)


def distilled_model(cfg: Config, aux: str | None) -> DistilledModel:
    head = aux if aux in ("PA", "PF") else None
    return DistilledModel(head_hidden=cfg.model.head_hidden, aux=head, aux_hidden=cfg.model.aux_hidden)


def distill(from_dir: str | Path, cfg: Config, aux: str | None = None, seed: int = 0) -> dict:
    """Distilled variables (stage 1 + P1, plus a fresh aux head) from a pretrain workdir's latest checkpoint."""
    raw, meta = restore_raw(Path(from_dir))
    if meta.get("stage") != "pretrain":
        raise WorkdirError(f"{from_dir} holds a {meta.get('stage')} checkpoint, not a pretrain one")
    run_file = Path(from_dir) / "run.json"
    if run_file.is_file():  # the head widths are the pretrained model's, whatever the current config says
        from distillpose_jax.config import from_dict

        pre_cfg = from_dict(Config, json.loads(run_file.read_text())["config"])
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, head_hidden=pre_cfg.model.head_hidden))
    pre = {"params": raw["params"]["model"], "batch_stats": raw["batch_stats"]}
    model = distilled_model(cfg, aux)
    x = jnp.zeros((1, cfg.data.image_size, cfg.data.image_size, 3), jnp.uint8)
    init = model.init(jax.random.key(seed), x, x)
    return distill_variables(pre, init)


def run_finetune(cfg: Config, workdir: str | Path, from_dir: str | Path | None = None, aux: str | None = None,
                 homoscedastic: bool = False, data: str | None = None, progress: bool = True,
                 stop_after: int | None = None) -> dict:
    if aux is not None and aux not in AUX_CHOICES:
        raise ConfigError(f"--aux must be one of {', '.join(AUX_CHOICES)} (or omitted for plain PL), got {aux!r}")
    if homoscedastic and aux is None:
        raise ConfigError("--homoscedastic weighs the pose loss against an auxiliary loss: it needs --aux")
    workdir = Path(workdir)
    from_dir = Path(from_dir) if from_dir else find_latest_pretrain(workdir.parent)
    info = _info("finetune", cfg, aux, homoscedastic, source=str(from_dir), name=run_name(aux, homoscedastic))
    check_workdir(workdir, info)
    root, scenes = load_scenes(cfg.data, data, progress)
    store = ImageStore(scenes, cfg.data.image_size, progress=progress)
    quads = _quadruplets(cfg, workdir, scenes, progress)
    val_pairs = _val_pairs(cfg, workdir, scenes, progress, reuse_from=Path(from_dir))
    aug = cfg.augment
    source = QuadSource.from_quadruplets(store, quads, scenes, cfg.data.frame, aug.swap, cfg.run.seed)
    val = PairSource.from_pairs(store, val_pairs, scenes, cfg.data.frame, False, cfg.run.seed)
    model = distilled_model(cfg, aux)
    has_lv = homoscedastic
    tx = S.make_optimizer(cfg.finetune, has_lv)
    start_vars = None
    if not (workdir / "checkpoints").is_dir() or _latest_step(workdir) is None:
        start_vars = distill(from_dir, cfg, aux, cfg.run.seed)

    def init_state():
        if start_vars is None:  # resuming: only the shapes matter, the checkpoint supplies the values
            x = jnp.zeros((1, cfg.data.image_size, cfg.data.image_size, 3), jnp.uint8)
            v = model.init(jax.random.key(0), x, x)
        else:
            v = start_vars
        params = {"model": v["params"]}
        if has_lv:
            params["log_vars"] = {"pose": jnp.asarray(cfg.loss.init_log_var_pose, jnp.float32),
                                  "aux": jnp.asarray(cfg.loss.init_log_var_aux, jnp.float32)}
        return S.TrainState.create(apply_fn=model.apply, params=params, tx=tx, batch_stats=v["batch_stats"])

    step = functools.partial(S.finetune_step, model=model, aux=aux, homoscedastic=homoscedastic, beta=cfg.loss.beta,
                             margin=cfg.loss.margin, aux_weight=cfg.loss.aux_weight, augment_cfg=aug)
    trainer = Trainer(
        workdir=workdir, cfg=cfg, opt_cfg=cfg.finetune, info=info,
        sampler=EpochSampler(len(source), cfg.finetune.batch_size, cfg.run.seed), source=source, val_source=val,
        init_state_fn=init_state, items="quadruplets", step_fn=step,
        eval_fn=functools.partial(S.distilled_eval_step, model=model), progress=progress)
    return trainer.run(stop_after)
