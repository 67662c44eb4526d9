"""XLA:CPU settings for the L1 encoder (``bin/benchmark --xla-flags``): each flag set in a fresh process.

Every run embeds the same random 224x224 image with the same random weights, reports the median
latency, the GFLOP/s against a 4096^2 matmul measured in that process, and the largest difference
from the default flags' descriptor relative to its largest entry, so a faster but different lowering shows.
'im2col' keeps the default flags and computes every convolution as one patch matmul.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

FLAG_SETS = {
    "default": "",
    "oneDNN thunks": "--xla_cpu_use_onednn=true",
    "oneDNN + dot/eltwise fusions": "--xla_cpu_use_onednn=true --xla_cpu_experimental_onednn_fusion_type=dot,eltwise",
    "XNNPACK graph fusion (greedy)": "--xla_cpu_experimental_xnn_graph_fusion_mode=XNN_GRAPH_FUSION_MODE_GREEDY",
    "XNN fusions dot/eltwise/reduce": "--xla_cpu_experimental_xnn_fusion_type=dot,eltwise,reduce",
    "YNN fusions dot/eltwise/reduce": "--xla_cpu_experimental_ynn_fusion_type=dot,eltwise,reduce",
    "XNNPACK off": "--xla_cpu_use_xnnpack=false",
    "fast math": "--xla_cpu_enable_fast_math=true",
    "512-bit vectors": "--xla_cpu_prefer_vector_width=512",
    "single-threaded Eigen": "--xla_cpu_multi_thread_eigen=false",
    "im2col": "",
}

_CHILD = r'''
import json, sys
import jax, jax.numpy as jnp, numpy as np
from distillpose_jax import models
from tools.bench_common import L1_GFLOP_224, jax_matmul_gflops, median_time
from distillpose_jax.inference.model import random_model

if sys.argv[1] == "im2col":  # the encoder's own patch-matmul lowering, for every convolution
    class PatchConv(models.Conv):
        def uses_patch_matmul(self, x):
            return True
    models.Conv = PatchConv
size, repeats, peak_n = (int(v) for v in sys.argv[3:6])
m = random_model("distilled", size)
x = jnp.asarray(np.random.default_rng(0).integers(0, 256, (1, size, size, 3)), jnp.uint8)
t = median_time(lambda: m.embed(x), repeats=repeats, warmup=3)
np.save(sys.argv[2], np.asarray(m.embed(x)))
gflop = L1_GFLOP_224 * (size / 224) ** 2  # convolution FLOPs scale with the pixel count
print(json.dumps({"ms": 1000 * t, "gflops": gflop / t, "peak_gflops": jax_matmul_gflops(peak_n)}))
'''


def reference_descriptor(size: int = 224) -> np.ndarray:
    """The study's input through the same random model in this process (default flags): what every child is
    compared against, so a child whose flags change the arithmetic shows a difference."""
    import jax.numpy as jnp

    from distillpose_jax.inference.model import random_model

    m = random_model("distilled", size)
    x = jnp.asarray(np.random.default_rng(0).integers(0, 256, (1, size, size, 3)), jnp.uint8)
    return np.asarray(m.embed(x))


def xla_flag_study(flag_sets: dict[str, str] = FLAG_SETS, reference: np.ndarray | None = None, size: int = 224,
                   repeats: int = 30, peak_n: int = 4096) -> dict:
    """Time the L1 encoder under each flag set in a fresh process (``size`` x ``size`` input, median of
    ``repeats``; the peak from a ``peak_n``^2 matmul); descriptors compared with ``reference`` (default: the
    in-process ``reference_descriptor(size)``). Tests pass small sizes: the same code path, seconds not minutes."""
    repo = str(Path(__file__).resolve().parents[1])
    out: dict[str, dict | str] = {}
    with tempfile.TemporaryDirectory() as tmp:
        ref = reference_descriptor(size) if reference is None else reference
        for name, flags in flag_sets.items():
            path = os.path.join(tmp, f"{len(out)}.npy")
            env = dict(os.environ, XLA_FLAGS=flags, PYTHONPATH=repo + os.pathsep + os.environ.get("PYTHONPATH", ""))
            p = subprocess.run([sys.executable, "-c", _CHILD, "im2col" if name == "im2col" else "conv", path,
                                str(size), str(repeats), str(peak_n)],
                               env=env, capture_output=True, text=True)
            if p.returncode:
                out[name] = "failed: " + (p.stderr.strip().splitlines() or ["?"])[-1][:200]
                continue
            r = json.loads(p.stdout.strip().splitlines()[-1])
            desc = np.load(path)
            r["fraction_of_peak"] = r["gflops"] / r["peak_gflops"]
            r["max_rel_diff_vs_reference"] = float(np.max(np.abs(desc - ref)) / np.max(np.abs(ref)))
            r["flags"] = flags
            out[name] = r
            print(f"xla {name}: {r['ms']:.2f} ms, {100 * r['fraction_of_peak']:.0f} % of peak, "
                  f"rel. diff {r['max_rel_diff_vs_reference']:.1e}", file=sys.stderr, flush=True)
    return out
