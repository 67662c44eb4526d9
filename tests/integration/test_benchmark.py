"""The XLA flag study runs each flag set in its own process and compares descriptors with an in-process one."""

import pytest

from tools.benchmark_xla import xla_flag_study

pytestmark = pytest.mark.slow


def test_xla_flag_study_reports_time_and_difference_and_failures():
    res = xla_flag_study({"default": "", "im2col": "", "bogus": "--xla_cpu_no_such_flag=true"})
    # A child process with default flags computes what this process computes, to float noise.
    assert res["default"]["max_rel_diff_vs_reference"] < 1e-6
    assert res["default"]["ms"] > 0 and 0 < res["default"]["fraction_of_peak"]
    # The patch-matmul lowering is the same arithmetic in another order: close, not bitwise.
    assert res["im2col"]["max_rel_diff_vs_reference"] < 1e-5
    assert isinstance(res["bogus"], str) and res["bogus"].startswith("failed")
