"""The study as a library step: data -> pretraining -> fine-tuning of every variant -> every row evaluated.

``run_study(cfg, out, variants)`` is what ``bin/reproduce`` runs (hloc-style: the command only parses flags);
``eval.rows.evaluation_rows`` builds the rows that both ``bin/reproduce`` and ``bin/evaluate`` evaluate. Each training
stage lives in its own workdir under ``out`` and resumes from its checkpoints, so a finished stage costs only a
check and an interrupted study continues where it stopped.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Sequence

from distillpose_jax.infra import atomic
from distillpose_jax.infra.errors import note
from distillpose_jax.workdir import default_workdir, run_name, variant
from distillpose_jax.config import AuxConfig, Config, ConfigError
from distillpose_jax.data.camnet import camnet_report
from distillpose_jax.data.pairs import MIN_TRAIN_FRAMES
from distillpose_jax.data.pipeline import ImageStore
from distillpose_jax.data.resolve import holdout_view, load_scenes
from distillpose_jax.eval.evaluate import run_evaluation
from distillpose_jax.eval.rows import evaluation_rows, evaluation_sources, finished_evaluation
from distillpose_jax.localize_options import LocalizeOptions
from distillpose_jax.pnp.settings import PnPSettings
from distillpose_jax.train import TrainingLists, mine_training_lists, run_finetune, run_pretrain, select_pretrain

# The paper's fine-tuned rows: plain PL, then every auxiliary loss with and without H (ATL, FTL without).
VARIANTS = [AuxConfig()] + [AuxConfig(a, h) for a in ("EA", "EF", "PA", "PF") for h in (False, True)] + \
    [AuxConfig("ATL"), AuxConfig("FTL")]

EXTRA_ROWS_FOR = AuxConfig("PA", True)  # 'L1 (PL+PA+H)' gets the extra rows (cfg.localize)


def select_variants(spec: str | None) -> list[AuxConfig]:
    """``--variants PL,PA+H,ATL`` (with or without the 'PL+' prefix) -> their AuxConfigs, in the paper's order."""
    if not spec:
        return VARIANTS
    wanted = {w.strip() for w in spec.split(",") if w.strip()}
    names = {variant(Config(aux=v)): v for v in VARIANTS}
    unknown = sorted(w for w in wanted if w not in names and "PL+" + w not in names)
    if unknown:
        raise ConfigError(f"--variants: unknown {', '.join(unknown)}; choose from {', '.join(names)}")
    return [v for n, v in names.items() if n in wanted or n.removeprefix("PL+") in wanted]


MIN_BATCH = 4  # the smallest batch a capture's few pairs or quadruplets are trained in


def fit_to_data(root, scenes, cfg: Config, report: bool = False) -> tuple[Config, TrainingLists]:
    """The study's config fitted to its data, before any training, and the training lists: mine the NN-Net pairs
    and CamNet quadruplets once (seconds; the stages are given them and write their copies into their workdirs;
    every threshold the miners adapt is printed there) and, where a capture has fewer than a batch, shrink that
    batch to what there is, with a note; below ``MIN_BATCH`` refuse, naming what the capture lacks. ``report``:
    also print how many pairs and quadruplets the (adapted) thresholds yield, scene by scene (``bin/reproduce
    --dry-run``)."""
    train_scenes = holdout_view(scenes, cfg.data.holdout_fraction)
    lists = mine_training_lists(cfg, root, scenes)
    sizes = {}
    if lists.nnnet is not None:
        pairs = lists.nnnet[1]
        sizes["pretrain"] = (len(pairs), "NN-Net pairs")
        if report:
            for name in dict.fromkeys([*train_scenes, *pairs.scenes]):
                n = sum(s == name for s in pairs.scenes)
                frames = len(train_scenes[name].train) if name in train_scenes else "extra"
                print(f"{name}: {n} NN-Net pairs from {frames} training frames", file=sys.stderr)
    if lists.camnet is not None:
        quads, rep = lists.camnet[1:]
        sizes["finetune"] = (len(quads), "CamNet quadruplets")
        if report:
            for line in camnet_report(rep):
                note(line)
    for stage, (n, what) in sizes.items():
        batch = getattr(cfg, stage).batch_size
        if n >= batch:
            continue
        frames = sum(len(sc.train) for sc in train_scenes.values())
        if n < MIN_BATCH:
            raise ConfigError(f"{root}: {what} mining finds {n} in {frames} training frames, fewer than the smallest "
                              f"batch of {MIN_BATCH}: this capture is too small to train"
                              + (f" (a capture needs at least about {MIN_TRAIN_FRAMES} training frames)" if frames < MIN_TRAIN_FRAMES
                                 else "; relax the thresholds printed above or add frames"))
        print(f"note: {stage}.batch_size {batch} -> {n}: the capture has only {n} {what} "
              f"(--set {stage}.batch_size=N overrides)", file=sys.stderr)
        cfg = dataclasses.replace(cfg, **{stage: dataclasses.replace(getattr(cfg, stage), batch_size=n)})
    return cfg, lists


def pretrain_stage(cfg: Config, out: Path, timed, lists: TrainingLists = TrainingLists()) -> tuple[Path, list[Path]]:
    """(the workdir the paper's rows fine-tune from, every pretraining workdir).

    ``out/pretrain``; with ``run.pretrain_seeds = n > 1``, ``out/pretrain-seed{s}`` for n seeds, and the paper's
    rows use the one whose P1 scores best on the held-out validation pairs (``out/pretrain_selection.json`` has
    every score), or, for an ensemble without held-out frames, the first seed.
    """
    n = cfg.run.pretrain_seeds
    if n == 1:
        timed("pretrain", lambda: run_pretrain(cfg, out / "pretrain", lists=lists))
        return out / "pretrain", [out / "pretrain"]
    dirs = []
    for seed in range(cfg.run.seed, cfg.run.seed + n):
        scfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, seed=seed, pretrain_seeds=1, ensemble=False))
        dirs.append(out / f"pretrain-seed{seed}")
        timed(f"pretrain seed {seed}", lambda scfg=scfg, wd=dirs[-1]: run_pretrain(scfg, wd, lists=lists))
    if cfg.data.holdout_fraction == 0:  # an ensemble (validated): no selection on test frames
        print(f"ensemble of {n} pretraining seeds; the paper's rows fine-tune from {dirs[0].name}", file=sys.stderr)
        return dirs[0], dirs
    best, scores = select_pretrain(dirs)
    atomic.write_json(out / "pretrain_selection.json", {"selected": str(best), "by": "P1 validation score "
                      "t/0.1m + r/10deg, lower is better", "runs": scores}, indent=1)
    print("pretraining seeds, P1 on the held-out validation pairs: " + "; ".join(
        f"{Path(s['workdir']).name} {s['t_median_m']:.3f} m {s['r_median_deg']:.2f} deg (score {s['score']:.2f})"
        for s in scores) + f"; fine-tuning from {best.name}", file=sys.stderr)
    return best, dirs


def run_study(cfg: Config, out: str | Path, variants: Sequence[AuxConfig] = VARIANTS, config_name: str = "",
              dry_run: bool = False) -> dict:
    """Run (or resume) the whole study into ``out``: workdirs, ``tables.md``, ``results.json``, plots,
    TensorBoard events and ``summary.json`` (returned, with the tables' Markdown under ``"markdown"``).
    ``dry_run``: stop after the data, the pairs and quadruplets each threshold yields, and the plan.

    The rows: NN-Net (world frame only), L4..L1 (PL), every variant of ``variants``; for L1 (PL+PA+H) the extra
    rows of ``cfg.localize`` (half step, gated, top-k fusion); with ``run.ensemble`` each variant's ensemble
    over the pretraining seeds; the thumbnail floor.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}

    def timed(name, fn):
        t = time.perf_counter()
        print(f"== {name}", file=sys.stderr)
        result = fn()
        timings[name] = round(time.perf_counter() - t, 1)
        return result

    root, scenes = timed("data", lambda: load_scenes(cfg.data))
    cfg, lists = timed("pairs and quadruplets for one batch each", lambda: fit_to_data(root, scenes, cfg, report=dry_run))
    n_seeds = cfg.run.pretrain_seeds
    seeds = f" x {n_seeds} seeds" if n_seeds > 1 else ""
    per_variant = n_seeds if cfg.run.ensemble else 1
    loc = cfg.localize

    def study_rows(store, pre, ft_dirs, ensembles):
        # Extra rows, not the paper's method, for the design card's variant: half a head step, the confidence
        # gate, the top-k fusion and PnP on the database's 3-D points (depth, or triangulated where there is none).
        extras = [(wd, opts) for wd, v in zip(ft_dirs, variants) if v == EXTRA_ROWS_FOR
                  for opts in (LocalizeOptions(head_step=loc.head_step), LocalizeOptions(gate=loc.gate),
                               LocalizeOptions(top_k=loc.top_k)) + ((LocalizeOptions(refine=loc.refine, pnp=None if loc.pnp == PnPSettings() else loc.pnp),)
                                                                 if loc.refine else ())]
        return evaluation_rows(scenes, store, pretrain=pre, nnnet=cfg.data.frame == "world",  # NN-Net: world directions
                               finetune=[(wd, LocalizeOptions()) for wd in ft_dirs] + extras, ensembles=ensembles)

    planned = [default_workdir("finetune", dataclasses.replace(cfg, aux=v), root=str(out)) for v in variants]
    n_rows = len(study_rows(None, out / "pretrain", planned, [[wd] * n_seeds for wd in planned] if cfg.run.ensemble else []))
    print(f"plan: pretraining {cfg.pretrain.steps} steps{seeds}, then {len(variants) * per_variant} fine-tuning run(s) "
          f"of {cfg.finetune.steps} steps each, then {n_rows} evaluated rows; every stage prints its ETA once it is "
          "running", file=sys.stderr)
    if dry_run:
        return {"config": config_name, "data": str(root), "timings_s": timings, "dry_run": True, "markdown": ""}
    pre, pre_dirs = pretrain_stage(cfg, out, timed, lists)
    ft_dirs, ensembles = finetune_stage(cfg, out, timed, variants, pre, pre_dirs, lists)
    store = ImageStore(scenes, cfg.data.image_size, progress=False)  # the training's image cache, shared by every row
    rows = study_rows(store, pre, ft_dirs, list(ensembles.values()))
    sources = evaluation_sources(scenes, rows, [pre, *ft_dirs, *(m for group in ensembles.values() for m in group)])
    md = evaluate_stage(cfg, out, timed, rows, scenes, root, sources, config_name)
    summary = {"config": config_name, "data": str(root), "timings_s": timings, "tables": str(out / "tables.md"),
               "json": str(out / "results.json"), "plots": str(out / "plots"), "workdirs": [str(pre)] + [str(w) for w in ft_dirs],
               "pretrain_selection": str(out / "pretrain_selection.json") if n_seeds > 1 and cfg.data.holdout_fraction > 0 else None,
               "ensembles": ensembles}
    atomic.write_json(out / "summary.json", summary, indent=1)
    return {**summary, "markdown": md}


def finetune_stage(cfg: Config, out: Path, timed, variants, pre: Path, pre_dirs, lists):
    """(fine-tuning workdirs, ensembles by run name): each variant fine-tuned from the chosen pretraining, and with
    ``run.ensemble`` from every other seed's too (the paper's row is the first member, the others in seed order)."""
    ft_dirs, ensembles = [], {}
    for v in variants:
        vcfg = dataclasses.replace(cfg, aux=v)
        wd = default_workdir("finetune", vcfg, root=str(out))
        timed(f"finetune {run_name(vcfg)}", lambda wd=wd, vcfg=vcfg: run_finetune(vcfg, wd, pre, lists=lists))
        ft_dirs.append(wd)
        if cfg.run.ensemble:  # the paper's row is the first member, the other seeds' runs follow in seed order
            members = [wd]
            for d in (d for d in pre_dirs if d != pre):
                members.append(Path(f"{wd}-{d.name}"))
                timed(f"finetune {run_name(vcfg)} ({d.name})",
                      lambda d=d, m=members[-1], vcfg=vcfg: run_finetune(vcfg, m, d, lists=lists))
            ensembles[run_name(vcfg)] = [str(m) for m in members]
    return ft_dirs, ensembles


def evaluate_stage(cfg: Config, out: Path, timed, rows, scenes, root, sources, config_name: str) -> str:
    """The tables' Markdown: the finished evaluation where ``results.json`` records these models, data and rows,
    else every row evaluated and ``tables.md`` written last."""
    md = finished_evaluation(out, sources)
    if md is not None:
        print("== evaluate: finished already (results.json records these models, data and rows)", file=sys.stderr)
    else:
        (out / "tables.md").unlink(missing_ok=True)  # written last: present only after a complete evaluation
        md, _ = timed("evaluate", lambda: run_evaluation(rows, scenes, str(root), str(out / "results.json"),
                                                        str(out / "plots"), str(out / "tb"), sources))
        label = "synthetic data" if not cfg.data.root else f"data: {root}"
        atomic.write_text(out / "tables.md", f"Results on {label} (config {config_name}).\n\n{md}")
    return md
