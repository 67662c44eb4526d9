import os
import shutil
import tempfile
from pathlib import Path

import pytest

# One persistent XLA compilation cache for the whole session: this process, the pytest-xdist workers and every
# command a test starts inherit it through the environment. The suite compiles the same tiny models dozens of
# times, and a cached executable is the same program, so results are unchanged. (JAX writes entries in place:
# a process reading one while another writes it gets a warning and compiles again.) A cache the caller set is
# kept.
_OWN_XLA_CACHE = None
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _OWN_XLA_CACHE = os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="distillpose-test-xla-")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
import jax  # noqa: E402  (after the environment, which it reads at import)

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))
jax.config.update("jax_persistent_cache_min_entry_size_bytes", int(os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"]))


def pytest_sessionfinish(session, exitstatus):
    if _OWN_XLA_CACHE is not None:
        shutil.rmtree(_OWN_XLA_CACHE, ignore_errors=True)


ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"
SEVEN_SCENES_SAMPLE = SHARED_DATA / "7scenes-sample"
NNNET_SAMPLE = SHARED_DATA / "nnnet_pairs_sample.txt"


@pytest.fixture(scope="session")
def sample_root():
    if not (SEVEN_SCENES_SAMPLE / "redkitchen" / "TrainSplit.txt").is_file():
        pytest.skip(f"real 7-Scenes sample not found at {SEVEN_SCENES_SAMPLE} (CI has ../shared beside the checkout)")
    return SEVEN_SCENES_SAMPLE


@pytest.fixture(scope="session")
def nnnet_sample():
    if not NNNET_SAMPLE.is_file():
        pytest.skip(f"NN-Net pair excerpt not found at {NNNET_SAMPLE}")
    return NNNET_SAMPLE


@pytest.fixture(scope="session")
def tiny_synthetic(tmp_path_factory):
    """Two small synthetic scenes (3 sequences each: 2 train, 1 test) at 80x60."""
    from distillpose_jax.data.synthetic import SyntheticConfig, generate_dataset

    cfg = SyntheticConfig(num_scenes=2, sequences_per_scene=3, n_train=2, frames_per_sequence=16,
                          width=80, height=60, seed=3)
    root = tmp_path_factory.mktemp("synth")
    generate_dataset(root, cfg, verbose=False, workers=1)
    return root


@pytest.fixture(scope="session")
def tiny_cfg(tmp_path_factory):
    """configs/tiny.py with the synthetic data cached in a temporary folder."""
    from distillpose_jax.config import load_config

    os.environ["DISTILLPOSE_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    return load_config("tiny")


@pytest.fixture(scope="session")
def pretrained(tiny_cfg, tmp_path_factory):
    """A tiny pretrain workdir (one epoch of configs/tiny.py)."""
    from distillpose_jax.train import run_pretrain

    wd = tmp_path_factory.mktemp("runs") / "pretrain"
    run_pretrain(tiny_cfg, wd, progress=False)
    return wd


@pytest.fixture(scope="session")
def finetuned(tiny_cfg, pretrained):
    """A tiny 'L1 (PL+PA+H)' workdir fine-tuned from ``pretrained``."""
    from distillpose_jax.config import apply_overrides
    from distillpose_jax.train import run_finetune

    wd = pretrained.parent / "finetune-PL+PA+H"
    run_finetune(apply_overrides(tiny_cfg, ["aux.name=PA", "aux.homoscedastic=true"]), wd, pretrained, progress=False)
    return wd
