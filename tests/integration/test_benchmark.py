"""The XLA flag study runs each flag set in its own process and compares descriptors with an in-process one."""

import numpy as np
import pytest

from tools.benchmark_xla import xla_flag_study

pytestmark = pytest.mark.slow


def test_xla_flag_study_reports_time_and_difference_and_failures():
    res = xla_flag_study({"default": "", "im2col": "", "bogus": "--xla_cpu_no_such_flag=true"}, size=64, repeats=3,
                         peak_n=512)
    # A child process with default flags computes what this process computes, to float noise.
    assert res["default"]["max_rel_diff_vs_reference"] < 1e-6
    assert res["default"]["ms"] > 0 and 0 < res["default"]["fraction_of_peak"]
    # The patch-matmul lowering is the same arithmetic in another order: close, not bitwise.
    assert res["im2col"]["max_rel_diff_vs_reference"] < 1e-5
    assert isinstance(res["bogus"], str) and res["bogus"].startswith("failed")


def test_gpu_section_skips_on_cpu_and_runs_small_when_forced():
    import jax

    from tools.benchmark import gpu_section, main

    if jax.default_backend() == "cpu":
        assert gpu_section()["skipped"].startswith("no GPU")
    # bfloat16 only: the float32 step rates are the CPU train section's code path; one block a stage (the tiny
    # config's): the section's code, not ResNet34's compile time
    res = gpu_section(force=True, size=32, pre_batch=4, ft_batch=2, n_db=64, encoder_batch=8, precisions=("bfloat16",),
                      blocks=(1, 1, 1, 1))
    assert res["localize_distillpose_ms_batch1"] > 0 and res["localize_nnnet_ms_batch1"] > 0
    for precision in ("bfloat16",):
        assert res[f"pretrain_pairs_per_s (batch 4, 32x32, {precision})"] > 0
        assert res[f"finetune_quadruplets_per_s (batch 2, 32x32, {precision})"] > 0
        assert f"peak_memory_gb after {precision} training" in res
    from distillpose_jax.config import ConfigError
    from tools.benchmark import cli

    with pytest.raises(ConfigError, match="unknown section"):
        main(["--section", "nope"])
    with pytest.raises(SystemExit) as e:  # a user error exits 2, as every command's
        cli(["--section", "nope"])
    assert e.value.code == 2


def test_gemm_peak_is_the_best_of_the_float32_backends():
    from tools.bench_common import CPU_FLAGS, gemm_peaks

    every_unit = {"flags": list(CPU_FLAGS), "summary": "a CPU with every unit"}
    res = gemm_peaks(256, cpu=every_unit)
    rates = {k: v for k, v in res["float32"].items() if isinstance(v, float)}
    assert {"numpy", "jax", "onnxruntime"} <= set(rates) and all(v > 0 for v in rates.values())
    assert res["peak_gflops"] == max(rates.values()) and res["peak_from"] in rates
    assert res["bfloat16"]["jax"] > 0 and res["int8"]["onnxruntime"] > 0 and res["cpu"] == "a CPU with every unit"
    # a CPU without bfloat16 and int8 units: those products are timed small and skipped at size, with the reason
    res = gemm_peaks(256, cpu={"flags": ["avx2", "fma"], "summary": "AVX2 only"})
    assert res["bfloat16"]["jax"].startswith("skipped at 256: this CPU has none of avx512_bf16, amx_bf16; ")
    assert res["int8"]["onnxruntime"] > 0  # AVX2 multiplies bytes (no VNNI): measured at size
    assert isinstance(res["peak_gflops"], float)


def test_a_slow_low_precision_probe_is_skipped_at_size():
    import time

    from tools.bench_common import sized_probe

    slow = sized_probe(lambda m: (lambda: time.sleep(0.02)), 4096, ("avx2",), {"flags": ["avx2"]})
    assert slow.startswith("skipped at 4096: ") and " predicts " in slow


def test_cpu_info_names_the_model_and_its_units():
    from tools.bench_common import cpu_info

    from tools.bench_common import CPU_FLAGS

    info = cpu_info()
    assert info["model"] and info["cores"] >= 1 and set(info["flags"]) <= set(CPU_FLAGS)
    assert info["model"] in info["summary"]


def test_torch_training_peer_runs_when_torch_is_installed():
    pytest.importorskip("torch", reason="torch is an optional extra (CI installs torch==2.13.0)")
    import torch

    from tools.torch_reference import TorchLayerwise, pretrain_step_rate

    outs = TorchLayerwise()(torch.rand(2, 3, 32, 32), torch.rand(2, 3, 32, 32))
    assert [tuple(o.shape) for o in outs] == [(2, 7)] * 4
    steps = []

    def one_step(fn, **_):  # one real Adam step instead of the timed repeats
        loss = fn()
        steps.append(float(loss))
        return 0.5

    assert pretrain_step_rate(2, 32, one_step) == 4.0 and np.isfinite(steps).all() and len(steps) == 1


def test_pnp_section_times_the_paths_on_real_frames(finetuned, sample_root):
    from tools.bench_inference import pnp_latency

    res = pnp_latency(str(finetuned), str(sample_root), queries=3)
    assert set(res) == {"redkitchen"}
    r = res["redkitchen"]
    assert r["queries"] == 3 and r["image"] == [480, 640] and r["points"] == "database depth"
    assert r["encoder_blocks"] == [1]  # the tiny config's stage 1 (the paper's has 3)
    assert r["localize_pnp_p90_ms"] >= r["localize_pnp_ms"] and r["localize_pnp_faster_p90_ms"] >= r["localize_pnp_faster_ms"]
    assert min(r["encoder_ms"], r["localize_ms"], r["localize_pnp_ms"], r["query_orb_ms"], r["geometry_build_ms_per_frame"]) > 0
    assert r["pnp_over_localize"] == pytest.approx(r["localize_pnp_ms"] / r["localize_ms"])
    assert r["pnp_over_encoder"] == pytest.approx(r["localize_pnp_ms"] / r["encoder_ms"])
    assert r["pnp_over_unguided"] == pytest.approx(r["localize_pnp_ms"] / r["localize_pnp_unguided_ms"])
    assert r["pnp_over_classic_ransac"] == pytest.approx(r["localize_pnp_ms"] / r["localize_pnp_classic_ransac_ms"])
    assert r["faster_over_orb"] == pytest.approx(r["localize_pnp_faster_ms"] / r["query_orb_ms"])
    assert r["pnp_over_orb"] == pytest.approx(r["localize_pnp_ms"] / r["query_orb_ms"])
