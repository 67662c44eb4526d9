"""Multi-host training, proven on two local processes (loopback coordinator, one CPU device each, gloo).

The reference is one process with two simulated CPU devices: the same mesh of two devices, the same global
batch, so the two-process run must end with the same parameters (float tolerance: the cross-process sum is
gloo's, not XLA's in-process one) after the same number of steps. The two-process run is killed after its first
checkpoint and re-run, so the comparison also covers resuming.

The stage run is fine-tuning from the session's tiny pretraining: the loop, the sharded batches, the
checkpoints and the single writer are the stages' shared ``Trainer``, and every process compiles its programs
afresh (each compiles for its own place in the topology, so the hosts share no cached executable), where a
fine-tuning step costs far less than a pretraining step with its ResNet34 init (docs/benchmarks.md, "Test
suite"). The pretraining step's sharding is tests/unit/test_steps.py's four-device test.
"""

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from distillpose_jax.infra.parallel import clean_environment, launch_local_hosts

ROOT = Path(__file__).resolve().parents[2]
STEPS = 6
OVERRIDES = ["--set", f"finetune.steps={STEPS}", "--set", "run.checkpoint_every=3", "--set", "run.log_every=3",
             "--set", "run.eval_every=3"]
TIMEOUT_S = 420

pytestmark = pytest.mark.slow


def _env(cache: Path, **extra) -> dict:
    return clean_environment(DISTILLPOSE_CACHE=str(cache), PYTHONUNBUFFERED="1", **extra)


def _train_cmd(workdir: Path, source: Path) -> list[str]:
    return [sys.executable, str(ROOT / "bin" / "train"), "--config", "tiny", "--stage", "finetune", "--from", str(source),
            "--workdir", str(workdir), *OVERRIDES]


def _launch_pair(workdir: Path, source: Path, cache: Path, logs: Path) -> list[subprocess.Popen]:
    outputs = [open(logs / f"p{pid}.log", "ab") for pid in (0, 1)]
    return launch_local_hosts(_train_cmd(workdir, source), 2, _env(cache), outputs)


def _wait(procs, logs: Path) -> None:
    deadline = time.monotonic() + TIMEOUT_S
    try:
        for p in procs:
            p.wait(timeout=max(deadline - time.monotonic(), 1))
    except subprocess.TimeoutExpired:
        for p in procs:
            p.kill()
        pytest.fail(f"two-process run did not finish in {TIMEOUT_S} s:\n{_tail(logs)}")
    codes = [p.returncode for p in procs]
    assert codes == [0, 0], f"exit codes {codes}:\n{_tail(logs)}"


def _tail(logs: Path) -> str:
    return "\n".join(f"--- {f.name}\n" + f.read_text(errors="replace")[-3000:] for f in sorted(logs.glob("p*.log")))


def _steps(workdir: Path) -> list[int]:
    d = workdir / "checkpoints"
    return sorted(int(p.name) for p in d.iterdir() if p.name.isdigit()) if d.is_dir() else []


def _params(workdir: Path):
    from distillpose_jax.checkpoint import restore_raw

    state, meta = restore_raw(workdir)
    import jax

    leaves = jax.tree_util.tree_flatten_with_path({"params": state["params"], "batch_stats": state["batch_stats"]})[0]
    return {jax.tree_util.keystr(k): np.asarray(v) for k, v in leaves}, meta


def test_two_processes_train_resume_and_match_one_process_with_two_devices(pretrained, tmp_path):
    # An empty data cache: both processes generate the synthetic scenes at once, as two hosts' first run does
    # (each into its own partial folder; the first rename wins).
    cache = tmp_path / "cache"
    two, logs = tmp_path / "two", tmp_path / "logs"
    logs.mkdir()
    procs = _launch_pair(two, pretrained, cache, logs)
    deadline = time.monotonic() + TIMEOUT_S
    while not _steps(two) and time.monotonic() < deadline and all(p.poll() is None for p in procs):
        time.sleep(0.2)
    for p in procs:  # kill both after the first checkpoint, as a preempted job would be
        p.kill()
        p.wait()
    first = _steps(two)
    assert first and first[-1] < STEPS, f"no checkpoint before the kill, or it finished already: {first}\n{_tail(logs)}"

    _wait(_launch_pair(two, pretrained, cache, logs), logs)  # the same command again on both: resumes
    assert list(cache.glob("synthetic-*")) and not list(cache.glob("*.partial-*"))  # one copy, no partial left

    # the reference: one process, two simulated devices (the same two-device mesh)
    one = tmp_path / "one"
    r = subprocess.run(_train_cmd(one, pretrained) + ["--quiet"], env=_env(cache, XLA_FLAGS="--xla_force_host_platform_device_count=2"),
                       capture_output=True, text=True, timeout=TIMEOUT_S)
    assert r.returncode == 0, r.stderr[-3000:]
    text0 = (logs / "p0.log").read_text(errors="replace")
    assert f"resuming {two} from step {first[-1]}" in text0
    # progress and lines from process 0 only; the done line once
    text1 = (logs / "p1.log").read_text(errors="replace")
    assert "done:" in text0 and "done:" not in text1 and "finetune:" not in text1

    a, meta_a = _params(one)
    b, meta_b = _params(two)
    assert meta_a["step"] == meta_b["step"] == STEPS
    assert a.keys() == b.keys()
    worst = max(float(np.max(np.abs(a[k] - b[k]))) for k in a)
    assert worst < 1e-4, f"largest parameter difference {worst}"

    # one metrics.jsonl, written once per log step; the same validation medians as one process
    def lines(wd):
        return [json.loads(x) for x in (wd / "metrics.jsonl").read_text().splitlines()]

    la, lb = lines(one), lines(two)
    ka, kb = ([(r["step"], "val" in r) for r in rs] for rs in (la, lb))
    assert len(kb) == len(set(kb)), f"a metrics line written twice (by both processes?): {kb}"
    assert set(kb) <= set(ka)
    assert [k for k in kb if k[0] > first[-1]] == [k for k in ka if k[0] > first[-1]]
    va = [r["val"] for r in la if "val" in r][-1]
    vb = [r["val"] for r in lb if "val" in r][-1]
    assert va.keys() == vb.keys() and all(abs(va[k] - vb[k]) < 1e-3 for k in va)
    # run.json and the lock: written by process 0, naming it
    assert json.loads((two / "run.json").read_text())["stage"] == "finetune"
    assert len(list((two / "tb").iterdir())) >= 1
