import fcntl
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


@pytest.fixture(autouse=True)
def _notes_said_afresh():
    """``errors.note`` prints a line once per process; each test sees its own notes."""
    from distillpose_jax.infra.errors import forget_notes

    forget_notes()


@pytest.fixture(autouse=True)
def _no_stop_request_outlives_its_test():
    """A test that requests a stop (a simulated SIGTERM) leaves none for the next: a stop request refuses writes."""
    from distillpose_jax.infra import interrupt

    yield
    interrupt.clear()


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
def shared_tmp(tmp_path_factory, worker_id):
    """A folder the session's pytest-xdist workers share (this process's own without xdist): the tiny runs
    below are built once for the whole session, not once per worker."""
    base = tmp_path_factory.getbasetemp()
    return base if worker_id == "master" else base.parent


def build_once(path: Path, build) -> Path:
    """``build(path)`` unless another worker of this test run did: under an exclusive ``flock`` on
    ``path.lock``, so a second worker waits for the first one's run and reuses it. A run cut short (no
    ``.built`` marker) is removed and built again. The tests read the result; one that writes copies it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(f"{path}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        marker = path.parent / f"{path.name}.built"
        if not marker.is_file():
            shutil.rmtree(path, ignore_errors=True)
            build(path)
            marker.touch()
    return path


@pytest.fixture(scope="session")
def tiny_cfg(shared_tmp):
    """configs/tiny.py with the synthetic data cached in a temporary folder (one for all workers: the cache is
    safe for several processes at once, data/defaults.ensure_synthetic)."""
    from distillpose_jax.config import load_config

    os.environ["DISTILLPOSE_CACHE"] = str(shared_tmp / "cache")
    return load_config("tiny")


@pytest.fixture(scope="session")
def pretrained(tiny_cfg, shared_tmp):
    """A tiny pretrain workdir (one epoch of configs/tiny.py), shared by the session's workers."""
    from distillpose_jax.train import run_pretrain

    return build_once(shared_tmp / "runs" / "pretrain", lambda wd: run_pretrain(tiny_cfg, wd, progress=False))


@pytest.fixture(scope="session")
def finetuned(tiny_cfg, pretrained):
    """A tiny 'L1 (PL+PA+H)' workdir fine-tuned from ``pretrained``, shared by the session's workers."""
    from distillpose_jax.config import apply_overrides
    from distillpose_jax.train import run_finetune

    cfg = apply_overrides(tiny_cfg, ["aux.name=PA", "aux.homoscedastic=true"])
    return build_once(pretrained.parent / "finetune-PL+PA+H", lambda wd: run_finetune(cfg, wd, pretrained, progress=False))


# The longest tests first (from `pytest --durations`, docs/benchmarks.md "Test suite"), so that with two xdist
# workers and `--dist worksteal` no long test starts last while the other worker idles. Order only: every
# test still runs, and one missing from this list simply keeps its place.
LONGEST_FIRST = (
    "tests/integration/test_multihost.py::",
    "tests/integration/test_cli.py::test_reproduce_reduced_end_to_end",
    "tests/unit/test_steps.py::test_sharded_step_on_four_devices_equals_single_device",
    "tests/integration/test_hostile.py::test_damaged_latest_checkpoint_falls_back_with_a_warning",
    "tests/integration/test_benchmark.py::test_gpu_section_skips_on_cpu_and_runs_small_when_forced",
    "tests/integration/test_train.py::test_resume_equals_uninterrupted",
    "tests/integration/test_benchmark.py::test_xla_flag_study_reports_time_and_difference_and_failures",
    "tests/integration/test_hostile.py::test_localize_keeps_good_images_and_refuses_colliding_pose_files",
    "tests/unit/test_steps.py::test_loss_decreases_on_a_fixed_batch",
)


def pytest_collection_modifyitems(session, config, items):
    def rank(item):
        return next((i for i, prefix in enumerate(LONGEST_FIRST) if item.nodeid.startswith(prefix)), len(LONGEST_FIRST))

    items.sort(key=rank)  # stable: the rest keep pytest's order
