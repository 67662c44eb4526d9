"""The cached encoder export's file handling (``inference/onnx.cached_encoder_file``), with the exporter
replaced by a writer of small files: several processes on one cache, a lost race, a failed export."""

import os
import socket
from types import SimpleNamespace

import pytest

from distillpose_jax.deploy import onnx as onnx_mod

jax2onnx = pytest.importorskip("jax2onnx", reason="ONNX export needs jax2onnx (in the test extra)")

MODEL = SimpleNamespace(fingerprint="abc123", layer=1, model=None, variables=None, image_size=32)


def _fake_export(text, fail=False):
    def to_onnx(fn, shapes, return_mode, output_path, **kw):
        if fail:
            raise RuntimeError("exporter failed")
        with open(output_path, "w") as f:
            f.write(text)
        with open(os.path.join(os.path.dirname(output_path), "weights.data"), "w") as f:  # an external weights file
            f.write(text + " weights")
    return to_onnx


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("DISTILLPOSE_CACHE", str(tmp_path))
    monkeypatch.setattr(onnx_mod, "clean_onnx", lambda path, fingerprint=None: None)
    return tmp_path / "onnx"


def test_export_moves_every_file_and_leaves_no_partial(cache, monkeypatch):
    monkeypatch.setattr(jax2onnx, "to_onnx", _fake_export("mine"))
    path = onnx_mod.cached_encoder_file(MODEL)
    assert path == cache / "abc123-L1.onnx" and path.read_text() == "mine"
    assert sorted(p.name for p in cache.iterdir()) == ["abc123-L1.onnx", "weights.data"]
    monkeypatch.setattr(jax2onnx, "to_onnx", _fake_export("again", fail=True))
    assert onnx_mod.cached_encoder_file(MODEL).read_text() == "mine"  # cached: not exported again


def test_a_process_that_loses_the_race_keeps_the_winners_file(cache, monkeypatch):
    monkeypatch.setattr(jax2onnx, "to_onnx", _fake_export("mine"))

    def other_process_finishes(path, fingerprint=None):
        (cache / "abc123-L1.onnx").write_text("theirs")  # between this process's check and its rename

    monkeypatch.setattr(onnx_mod, "clean_onnx", other_process_finishes)
    path = onnx_mod.cached_encoder_file(MODEL)
    assert path.read_text() == "theirs" and sorted(p.name for p in cache.iterdir()) == ["abc123-L1.onnx"]


def test_a_failed_export_leaves_nothing_and_dead_partials_are_removed(cache, monkeypatch):
    host = socket.gethostname()
    dead, other = cache / f"abc123-L1.onnx.partial-{host}-{2 ** 22 + 1}", cache / "abc123-L1.onnx.partial-another-host-7"
    for d in (dead, other):
        d.mkdir(parents=True)
    monkeypatch.setattr(jax2onnx, "to_onnx", _fake_export("mine", fail=True))
    with pytest.raises(RuntimeError, match="exporter failed"):
        onnx_mod.cached_encoder_file(MODEL)
    assert sorted(p.name for p in cache.iterdir()) == [other.name]  # another host's is not this host's to remove
