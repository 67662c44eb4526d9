"""``bin/benchmark``: the paper's lightness claims, measured on this machine, side by side in one process.

All timings are medians over repeated runs after a warm-up (compilation excluded).
Weights are random: the timings do not depend on them. This module only dispatches: the sections live in
``bench_inference`` (latency, encoder, search, restore, int8), ``bench_train`` (train, pipeline, mining, gpu),
``benchmark_multihost`` and ``benchmark_xla``; what they share (timing, the measured peaks) in ``bench_common``.
"""

from __future__ import annotations

import argparse
import json
import time

import jax

from distillpose_jax.infra import atomic
from distillpose_jax.cli.common import check_output_file, command
from distillpose_jax.config import ConfigError, load_config
from distillpose_jax.pnp import settings as pnp_settings
from tools.bench_common import cpu_info, device_name, gemm_peaks, param_counts
from tools.bench_inference import (
    checkpoint_restore,
    encoder_throughput,
    int8_study,
    localize_latency,
    nn_search,
    pnp_latency,
)
from tools.bench_scale import SIZES as SCALE_SIZES
from tools.bench_scale import scale_section
from tools.bench_train import gpu_section, mining_throughput, pipeline_throughput, training_throughput


def _multihost() -> dict:
    from tools.benchmark_multihost import multihost_overhead

    return multihost_overhead()


SECTIONS = ("latency", "encoder", "search", "restore", "train", "pipeline", "mining", "gpu", "int8", "pnp", "multihost",
            "scale")
PEAK_SECTIONS = {"encoder"}  # the sections that report a fraction of the machine's measured GEMM peak


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="benchmark", description=__doc__)
    ap.add_argument("--json", help="write all figures here")
    ap.add_argument("--skip", default="", help="comma-separated sections to skip: " + ",".join(SECTIONS))
    ap.add_argument("--section", default="", help="run only these comma-separated sections (gpu: the paper-scale "
                    "figures; runs by itself whenever a GPU is the default backend)")
    ap.add_argument("--workdir", help="sections int8 and pnp: a fine-tuned workdir whose scene they are measured on")
    ap.add_argument("--data", help="sections int8 and pnp: the dataset (default: the one the workdir was trained on); "
                    "scale: the scene with depth whose queries it measures (the room of a growing database)")
    ap.add_argument("--scale-sizes", default=",".join(str(n) for n in SCALE_SIZES),
                    help="section scale: the database sizes in frames (default %(default)s)")
    pnp_settings.add_flags(ap)  # section scale: the settings its queries are solved with
    ap.add_argument("--xla-flags", action="store_true",
                    help="also time the L1 encoder under alternative XLA:CPU flag sets (a fresh process each, ~2 min)")
    args = ap.parse_args(argv)
    check_output_file(args.json, "--json")  # before any figure: a bad path after a long run loses them all
    skip = set(args.skip.split(","))
    only = set(filter(None, args.section.split(",")))
    unknown = (only | skip) - set(SECTIONS) - {""}
    if unknown:
        raise ConfigError(f"unknown section(s) {', '.join(sorted(unknown))}; the sections are {', '.join(SECTIONS)}")
    if not only:
        only = (set(SECTIONS) - ({"gpu"} if jax.default_backend() == "cpu" else set())
                - ({"int8", "pnp"} if not args.workdir else set()) - {"multihost", "scale"})  # on request (minutes)
    for name in ("int8", "pnp"):
        if name in only and not args.workdir:
            raise ConfigError(f"section {name} needs --workdir (a fine-tuned workdir and its scene)")
    if "scale" in only and not args.data:
        raise ConfigError("section scale needs --data (a scene with depth: the room its growing databases hold)")
    sizes = _sizes(args.scale_sizes) if "scale" in only else ()
    cfg = load_config()
    cpu = cpu_info()
    res = {"device": device_name(), "cpu": cpu, "jax": jax.__version__}
    print(f"cpu: {cpu['summary']} (every figure below was measured on it)", flush=True)
    res["params"] = param_counts()
    peak = None
    if only & PEAK_SECTIONS - skip:  # the peak study only where a section reports a fraction of it
        start = time.perf_counter()
        res["gemm"] = gemm_peaks(cpu=cpu)
        res["section_seconds"] = {"gemm": round(time.perf_counter() - start, 1)}
        print("gemm: " + json.dumps(res["gemm"]), flush=True)
        peak = res["gemm"]["peak_gflops"]
    sections = [("latency", lambda: localize_latency()), ("encoder", lambda: encoder_throughput(peak=peak)),
                ("search", nn_search), ("restore", checkpoint_restore), ("train", lambda: training_throughput(cfg, cpu)), ("pipeline", lambda: pipeline_throughput(cfg)),
                ("mining", mining_throughput), ("gpu", gpu_section),
                ("int8", lambda: int8_study(args.workdir, args.data)), ("pnp", lambda: pnp_latency(args.workdir, args.data)),
                ("multihost", _multihost), ("scale", lambda: scale_section(args.data, sizes, settings=pnp_settings.from_flags(args)))]
    took = res.setdefault("section_seconds", {})
    for name, fn in sections:
        if name in only and name not in skip:
            start = time.perf_counter()
            res[name] = fn()
            took[name] = round(time.perf_counter() - start, 1)
            if isinstance(res[name], dict):
                res[name]["cpu"] = cpu["summary"]
            print(f"{name}: " + json.dumps(res[name]), flush=True)
    if args.xla_flags:
        from tools.benchmark_xla import xla_flag_study  # on request only: a fresh process per flag set

        res["xla_flags"] = xla_flag_study()
    print(json.dumps(res, indent=1))
    if args.json:
        atomic.write_json(args.json, res, indent=1)


def _sizes(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise ConfigError(f"--scale-sizes must be comma-separated frame counts, got {text!r}") from None
    if not sizes or min(sizes) < 1:
        raise ConfigError(f"--scale-sizes must be frame counts >= 1, got {text!r}")
    return sizes


cli = command(main)
