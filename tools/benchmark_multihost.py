"""bin/benchmark --section multihost: two local processes (one CPU device each) against one process with two
devices, the same tiny pretraining, on this machine and in the same run.

Both are timed by the trainer's own rate (pairs per second over the log steps after the first, which holds
the compilation), so the ratio is per step, not per launch. On one machine the two processes share its cores and
talk over loopback (gloo), so the ratio measures the overhead of the multi-process path, not a speed-up: that
needs a second machine.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from distillpose_jax.infra.parallel import clean_environment, launch_local_hosts

ROOT = Path(__file__).resolve().parents[1]


def _rate(workdir: Path) -> float:
    rates = [r["pairs_per_s"] for r in map(json.loads, (workdir / "metrics.jsonl").read_text().splitlines())
             if "pairs_per_s" in r]
    later = rates[1:] or rates
    return sum(later) / len(later)


def multihost_overhead(steps: int = 60) -> dict:
    cmd = [sys.executable, str(ROOT / "bin" / "train"), "--config", "tiny", "--stage", "pretrain", "--quiet",
           "--set", f"pretrain.steps={steps}", "--set", "run.log_every=10", "--set", f"run.checkpoint_every={steps}",
           "--set", f"run.eval_every={steps}"]
    with tempfile.TemporaryDirectory() as tmp:
        cache = os.environ.get("DISTILLPOSE_CACHE", str(Path(tmp) / "cache"))
        one = Path(tmp) / "one"
        subprocess.run(cmd + ["--workdir", str(one)], check=True, capture_output=True,
                       env=clean_environment(DISTILLPOSE_CACHE=cache, XLA_FLAGS="--xla_force_host_platform_device_count=2"))
        two = Path(tmp) / "two"
        procs = launch_local_hosts(cmd + ["--workdir", str(two)], 2, clean_environment(DISTILLPOSE_CACHE=cache))
        codes = [p.wait(timeout=900) for p in procs]
        if codes != [0, 0]:
            raise RuntimeError(f"two-process run failed with exit codes {codes}")
        r1, r2 = _rate(one), _rate(two)
    return {"steps": steps, "one_process_two_devices_pairs_per_s": round(r1, 2),
            "two_processes_one_device_each_pairs_per_s": round(r2, 2), "two_over_one": round(r2 / r1, 3),
            "cpu_cores": os.cpu_count()}
