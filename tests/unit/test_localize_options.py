"""``LocalizeOptions``: the method and the extra variants checked once, each bad value in one line naming it as
its user wrote it (the API's keyword, the command's flag, the config's field)."""

import math

import numpy as np
import pytest

from distillpose_jax.infra.errors import ConfigError, LocalizeError
from distillpose_jax.localize_options import API_NAMES, CONFIG_NAMES, FLAG_NAMES, LocalizeOptions


def test_good_options_come_back_as_plain_numbers():
    o = LocalizeOptions("distillpose", np.float32(0.5), 0, np.int64(10), "pnp").check()
    assert (o.head_step, o.gate, o.top_k) == (0.5, 0.0, 10)
    assert type(o.head_step) is float and type(o.gate) is float and type(o.top_k) is int
    assert o.variants() == ["head_step", "gate", "top_k", "refine"]
    assert LocalizeOptions().check().variants() == [] and LocalizeOptions("nnnet").check().method == "nnnet"


@pytest.mark.parametrize("field,value,message", [
    ("method", "posenet", "{method} must be 'distillpose' or 'nnnet', got 'posenet'"),
    ("refine", "icp", "{refine} must be None or 'pnp', got 'icp'"),
    ("head_step", 1.5, "{head_step} must be in [0, 1], got 1.5"),
    ("head_step", math.nan, "{head_step} must be in [0, 1], got nan"),
    ("head_step", "0.5", "{head_step} must be in [0, 1], got '0.5'"),
    ("gate", -0.1, "{gate} must be in [0, 1] (a confidence), got -0.1"),
    ("gate", True, "{gate} must be in [0, 1] (a confidence), got True"),
    ("top_k", 0, "{top_k} must be an integer >= 1, got 0"),
    ("top_k", 2.5, "{top_k} must be an integer >= 1, got 2.5"),
    ("top_k", True, "{top_k} must be an integer >= 1, got True"),
])
def test_each_bad_value_is_one_line_naming_it(field, value, message):
    for names, error in ((API_NAMES, LocalizeError), (FLAG_NAMES, LocalizeError), (CONFIG_NAMES, ConfigError)):
        with pytest.raises(error) as e:
            LocalizeOptions(**{field: value}).check(names, error)
        assert str(e.value) == message.format(**names)


def test_variants_are_refused_for_nnnet():
    for variant in ({"head_step": 0.5}, {"gate": 0.1}, {"top_k": 3}, {"refine": "pnp"}):
        with pytest.raises(LocalizeError) as e:
            LocalizeOptions("nnnet", **variant).check(FLAG_NAMES)
        assert str(e.value) == ("--head-step, --gate, --top-k and --refine are variants of --method 'distillpose', "
                                "not of NN-Net's filtering")
