"""The training loop: sharded state, the jitted step, logging, validation, checkpoints, resume.

Re-running the same command in the same workdir resumes from the latest
checkpoint; all randomness is a function of (seed, epoch, index), so a resumed
run ends with exactly the parameters of an uninterrupted one.
"""

from __future__ import annotations

import functools
import json
import math
import sys
import time
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from distillpose_jax.infra import atomic, parallel
from distillpose_jax.infra.events import summary_writer
from distillpose_jax.checkpoint import checkpoint_manager, restore_intact, save_checkpoint
from distillpose_jax.workdir import WorkdirError, flat_dict
from distillpose_jax.config import Config
from distillpose_jax.data.pipeline import EpochSampler, PairSource, padded_batches
from distillpose_jax.infra.interrupt import deferred, final_writes, stop_requested
from distillpose_jax.train import steps


class TrainingDivergedError(RuntimeError):
    pass



def _median_report(errs: list[dict]) -> dict:
    cat = {k: np.concatenate([np.asarray(e[k]) for e in errs]) for k in errs[0]}
    m = cat.pop("mask") > 0
    return {k: float(np.median(v[m])) for k, v in cat.items()}


@functools.lru_cache(maxsize=16)
def _jitted(fn, rep, data, step: bool):
    """The jitted step (state in and out replicated, donated) or eval step of ``fn`` on this mesh: one per
    ``steps.bind`` setting and mesh for the life of the process, so a second run of the same configuration
    (a study's seeds, a resumed run) reuses its traced, compiled programs (another callable: one per object)."""
    # ``rep`` for the whole state: a sharding given for a pytree prefix applies to every leaf under it
    if step:
        return jax.jit(fn, in_shardings=(rep, data), out_shardings=(rep, rep), donate_argnums=0)
    return jax.jit(fn, in_shardings=(rep, data), out_shardings=rep)


class Trainer:
    """Shared loop for both stages."""

    def __init__(self, *, workdir: Path, cfg: Config, opt_cfg, info: dict, sampler: EpochSampler, source,
                 val_source: PairSource | None, init_state_fn, init_key, step_fn, eval_fn, items: str,
                 progress: bool = True):
        self.workdir, self.cfg, self.opt_cfg, self.info = Path(workdir), cfg, opt_cfg, info
        self.sampler, self.source, self.val_source = sampler, source, val_source
        self.items = items
        self.primary = parallel.is_primary()
        self.progress = progress and self.primary  # progress bars and lines from process 0 only
        self.mesh = parallel.make_mesh()
        parallel.check_batch_size(opt_cfg.batch_size, self.mesh, f"{info['stage']}.batch_size")
        rep, data = parallel.replicated(self.mesh), parallel.batch_sharded(self.mesh)
        # Shapes first. The init is jitted for one device with the key as an argument, then replicated: one
        # executable whatever the seed or the mesh (the compilation cache serves every run of a study), the
        # same values as an init compiled for the mesh, which computes the same on every device.
        self.init_key = init_key
        abstract = jax.eval_shape(init_state_fn, init_key)
        self.state_sharding = jax.tree_util.tree_map(lambda _: rep, abstract)
        self.abstract_state = jax.tree_util.tree_map(
            lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), abstract, self.state_sharding)
        self._init = jax.jit(init_state_fn)
        self.step_fn = _jitted(step_fn, rep, data, step=True)
        self.eval_fn = _jitted(eval_fn, rep, data, step=False)
        self.acc_fn = jax.jit(steps.sum_metrics)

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
            errs.append(parallel.host_get(self.eval_fn(state, parallel.shard_batch({k: v[sl] for k, v in b.items()}, self.mesh))))
        return _median_report(errs)

    def _log(self, record: dict, tb) -> None:
        self._check_workdir()
        if not self.primary:  # one metrics.jsonl, written by process 0
            return
        log = self.workdir / "metrics.jsonl"  # appended by an atomic rewrite: a failed write keeps every earlier line
        try:
            atomic.write_text(log, (log.read_text() if log.is_file() else "") + json.dumps(record) + "\n")
        except FileNotFoundError:  # the workdir went away in the middle of the write
            self._check_workdir()
            raise
        if tb is not None:
            scalars = {k: v for k, v in flat_dict(record).items() if isinstance(v, (int, float)) and k not in ("step", "epoch")}
            for tag, v in scalars.items():
                tb.add_scalar(tag, v, record["step"])
            tb.flush()

    def _check_workdir(self) -> None:
        """A workdir deleted (or moved) while training stops the run with one line; writing on would silently
        recreate a partial workdir without its run.json."""
        if not (self.workdir / "run.json").is_file():
            raise WorkdirError(f"{self.workdir}: the workdir (or its run.json) was removed while training; stopped "
                               "without writing into it")

    def _save(self, mgr, state, step: int, extra: dict) -> None:
        self._check_workdir()
        epoch, in_epoch = self.sampler.position(step)
        meta = {"step": step, "epoch": epoch, "step_in_epoch": in_epoch, **self.info_meta(), **extra}
        try:
            save_checkpoint(mgr, step, state, meta)
        except OSError:  # removed in the middle of the save: say so, not the library's error
            self._check_workdir()
            raise

    def _save_new(self, mgr, state, step: int, extra: dict) -> None:
        """Save unless a checkpoint of this step (or a later one) exists already."""
        if step > (mgr.latest_step() or 0):
            self._save(mgr, state, step, extra)

    def info_meta(self) -> dict:
        aux = self.cfg.aux
        return {"stage": self.info["stage"], "aux": aux.name or None, "homoscedastic": aux.homoscedastic}

    # ---------------------------------------------------------------- the loop
    def _say(self, msg: str) -> None:
        if self.progress:  # through tqdm: on a terminal above the bar, in a file on a line of its own
            tqdm.write(f"[{self.info['stage']}] {msg}", file=sys.stderr)
            sys.stderr.flush()

    def _report_val(self, state, step: int, total: int, start_t: float, start_step: int, tb) -> dict:
        val = self.validate(state)
        elapsed = time.perf_counter() - start_t
        eta = elapsed / max(step - start_step, 1) * (total - step)
        epoch = self.sampler.position(step)[0]
        self._log({"step": step, "epoch": epoch + 1, "val": val}, tb)
        heads = sorted({k.split("_")[0] for k in val})
        unit = "m" if self.info.get("units", "m") == "m" else "units"
        summary = "  ".join(f"{h} {val[h + '_t']:.3g} {unit} {val[h + '_r']:.2f} deg" if unit != "m" else
                            f"{h} {val[h + '_t']:.3f} m {val[h + '_r']:.2f} deg" for h in heads)
        self._say(f"step {step}/{total}  val median: {summary}  elapsed {elapsed:.0f} s  ETA {eta:.0f} s")
        return val

    def _restore(self, mgr):
        """The latest intact checkpoint's state and step (later, damaged ones deleted), or a fresh state."""
        latest, state, _ = restore_intact(mgr, self.workdir, self.abstract_state,
                                          warn=lambda m: print(m, file=sys.stderr, flush=True))
        if latest is not None:
            self._say(f"resuming {self.workdir} from step {latest}")
            for bad in [s for s in mgr.all_steps() if s > latest]:
                mgr.delete(bad)  # damaged: the next save at that step must not collide with it
        elif mgr.all_steps():
            raise WorkdirError(f"{self.workdir}: every checkpoint is damaged; move the workdir away to start afresh")
        else:
            state = parallel.replicate(self._init(self.init_key), self.state_sharding)
        return state, int(parallel.host_get(state.step))

    def _announce(self, step: int, total: int) -> None:
        spe = self.sampler.steps_per_epoch
        self._say(f"device: {parallel.describe_devices(list(self.mesh.devices.flat))}; precision {self.opt_cfg.precision}")
        self._say(f"{total} steps planned (batch {self.opt_cfg.batch_size}, {len(self.source)} {self.items}, "
                  f"{spe} steps per pass = {total / spe:.1f} passes)" + (f"; {total - step} to go" if step else "")
                  + (f"; time budget {self.opt_cfg.time_budget_s:.0f} s" if self.opt_cfg.time_budget_s else ""))

    def _window(self, acc, step: int, epoch: int, since: tuple[float, int], mgr, tb, bar) -> tuple[float, int]:
        """Log the metrics summed since the last log (``since``: its time and step), failing fast where one is
        not finite; returns the new ``since``."""
        host = parallel.host_get(acc)
        count = float(host.pop("count"))
        means = {k: float(v) / count for k, v in host.items()}
        if not all(math.isfinite(v) for v in means.values()):
            raise TrainingDivergedError(f"non-finite loss or gradient by step {step}: {means}; "
                                        f"the last good checkpoint (step {mgr.latest_step()}) is intact")
        now = time.perf_counter()
        rate = (step - since[1]) * self.opt_cfg.batch_size / max(now - since[0], 1e-9)
        self._log({"step": step, "epoch": epoch + 1, f"{self.items}_per_s": rate, **means}, tb)
        bar.set_postfix(loss=f"{means['loss']:.4f}", **{f"{self.items}/s": f"{rate:.1f}"})
        return now, step

    def _stop_reason(self, ran: int, stop_after: int | None, start_t: float) -> str | None:
        if stop_after is not None and ran >= stop_after:
            return "stop_after"
        if self.opt_cfg.time_budget_s and time.perf_counter() - start_t > self.opt_cfg.time_budget_s:
            return "time_budget"
        return None

    def _bar(self, step: int, total: int):
        """The run's one progress bar, in steps. No remaining-time field: tqdm's counts the first step's compilation
        as a step (an ETA of hours); the loop prints its own, measured over steps 3-12 (``_StepTimer``). Into a file:
        a bar line every 30 s, not every step."""
        return tqdm(total=total, initial=step, desc=self.info["stage"], unit="step", disable=not self.progress,
                    file=sys.stderr, leave=False, mininterval=0.1 if sys.stderr.isatty() else 30.0,
                    bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}, {rate_fmt}{postfix}]")

    def run(self, stop_after: int | None = None) -> dict:
        """Train to ``opt_cfg.steps`` (or until ``opt_cfg.time_budget_s``), resuming from the latest checkpoint.

        ``stop_after`` ends this call after that many steps with a checkpoint, as an interruption would.
        """
        mgr = checkpoint_manager(self.workdir, self.cfg.run.keep_checkpoints)
        state, step = self._restore(mgr)
        total = self.opt_cfg.steps
        self._announce(step, total)
        # A finished run started again trains nothing and logs nothing: no second validation line in
        # metrics.jsonl and no empty TensorBoard events file for the same step.
        finished = step >= total
        tb = summary_writer(str(self.workdir / "tb")) if self.primary and not finished else None
        acc, since = None, (time.perf_counter(), step)
        start_t, start_step = time.perf_counter(), step
        ran, val, stopped, timer = 0, None, None, _StepTimer(self._say)
        eval_every = self.cfg.run.eval_every or max(total // 8, 1)
        bar = self._bar(step, total)
        try:
            while step < total:
                epoch, in_epoch = self.sampler.position(step)
                batch = self._batch(self.sampler.indices(epoch, in_epoch), epoch)
                with deferred():  # the step donates the old state: a stop signal is raised after it, both whole
                    state, metrics = self.step_fn(state, batch)
                    acc = self.acc_fn(acc, metrics)
                    step += 1
                    ran += 1
                bar.update(1)
                if stop_requested():  # a stop signal during the step, or a swallowed one (distillpose_jax.infra.interrupt)
                    raise KeyboardInterrupt
                timer.after(ran, state, total - step)
                at_log = step % self.cfg.run.log_every == 0 or step == total
                at_ckpt = step % self.cfg.run.checkpoint_every == 0 or step == total
                if at_log or at_ckpt:
                    since, acc = self._window(acc, step, epoch, since, mgr, tb, bar), None
                    if at_ckpt:
                        self._save(mgr, state, step, {})
                if step % eval_every == 0 and step < total:
                    val = self._report_val(state, step, total, start_t, start_step, tb)
                stopped = self._stop_reason(ran, stop_after, start_t)
                if stopped:
                    with final_writes():
                        self._save_new(mgr, state, step, {"interrupted": True})
                    break
            if stopped == "stop_after":
                return {"state": state, "step": step, "interrupted": True}
            if stopped == "time_budget":
                self._say(f"time budget of {self.opt_cfg.time_budget_s:.0f} s reached at step {step} of {total}")
            self._save_new(mgr, state, step, {})
            val = self.validate(state) if finished else self._report_val(state, step, total, start_t, start_step, tb)
        except KeyboardInterrupt:
            with final_writes():  # the checkpoint a stopped run writes (``interrupt.check_write`` lets it through)
                self._save_new(mgr, state, step, {"interrupted": True})
            raise
        finally:
            bar.close()
            mgr.close()
            if tb:
                tb.close()
        return {"state": state, "step": step, "val": val, "interrupted": False, "stopped": stopped}


class _StepTimer:
    """The first ETA worth printing: the first step compiles, so steps 3-12 are timed."""

    def __init__(self, say):
        self.say, self.warm_t = say, time.perf_counter()

    def after(self, ran: int, state, remaining: int) -> None:
        if ran not in (2, 12):
            return
        jax.block_until_ready(state)
        if ran == 2:
            self.warm_t = time.perf_counter()
        else:
            per = (time.perf_counter() - self.warm_t) / 10
            self.say(f"{per:.3f} s/step (steps 3-12): ETA {per * remaining:.0f} s for the remaining {remaining} "
                     "steps, plus validation")
