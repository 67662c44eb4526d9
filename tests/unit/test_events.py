"""TensorBoard events written through tensorboardX without importing PyTorch (``distillpose_jax.infra.events``)."""

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_summary_writer_writes_events_without_importing_torch_and_leaves_torch_importable(tmp_path):
    pytest.importorskip("tensorboardX")
    code = textwrap.dedent(f"""
        import importlib.util, sys
        from distillpose_jax.infra.events import summary_writer
        with summary_writer({str(tmp_path)!r}) as w:
            w.add_scalar("loss", 0.5, 3)
        print("torch imported:", "torch" in sys.modules)
        if importlib.util.find_spec("torch") is not None:
            import torch  # unhidden again: a later import works
            print("torch importable:", hasattr(torch, "tensor"))
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "torch imported: False" in r.stdout
    assert "torch importable: False" not in r.stdout
    events = list(tmp_path.glob("events.out.tfevents.*"))
    assert len(events) == 1 and events[0].stat().st_size > 0
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # TensorBoard's own reader

    acc = EventAccumulator(str(tmp_path))
    acc.Reload()
    assert [(e.step, e.value) for e in acc.Scalars("loss")] == [(3, 0.5)]
