"""The PnP settings, declared once: each field's flag, help and row label, the same from every command."""

import argparse
import dataclasses

import pytest

from distillpose_jax.infra.errors import LocalizeError
from distillpose_jax.pnp import settings
from distillpose_jax.pnp.settings import PnPSettings

EVERY = PnPSettings(retrieval="descriptor", candidates=4, second_pass=False, min_inliers=25, query_features=1000,
                    min_angle_deg=0, second_candidates=6, ransac_seed=3, correction_frames=0, guided_rounds=(),
                    guided_frames=1, ransac="classic")
ARGV = ["--pnp-retrieval", "descriptor", "--pnp-candidates", "4", "--pnp-one-pass", "--pnp-min-inliers", "25",
        "--pnp-query-features", "1000", "--pnp-min-angle", "0", "--pnp-second-candidates", "6", "--pnp-ransac-seed", "3",
        "--pnp-correction-frames", "0", "--pnp-guided-rounds", "none", "--pnp-guided-frames", "1", "--pnp-ransac", "classic"]


def parsed(argv, prefix=settings.FLAG_PREFIX, exclude=()):
    ap = argparse.ArgumentParser()
    settings.add_flags(ap, prefix, exclude)
    return settings.from_flags(ap.parse_args(argv), prefix, exclude=exclude)


def test_every_setting_has_a_flag_and_a_label_and_round_trips():
    assert {f.name for f in dataclasses.fields(PnPSettings)} == set(settings.LABEL_ORDER)
    assert parsed([]) == PnPSettings()
    assert parsed(ARGV) == EVERY
    assert settings.labels(PnPSettings()) == ()
    assert settings.labels(EVERY) == ("descriptor retrieval", "4 candidates", "one pass", "6 nearest again", "25 inliers",
                                      "1000 query keypoints", "0 deg first", "RANSAC draw 3", "no correction",
                                      "guided none", "guided on 1 frames", "classic RANSAC")
    # a research tool's own prefix gives the same settings
    tool = [a.replace("--pnp-", "--") for a in ARGV[2:]]
    assert parsed(tool, "--", exclude=("retrieval",)) == dataclasses.replace(EVERY, retrieval="bow")


def test_a_bad_setting_from_a_flag_is_one_line():
    with pytest.raises(LocalizeError, match=r"^PnP candidates must be an integer >= 1, got 0$"):
        parsed(["--pnp-candidates", "0"])
    with pytest.raises(LocalizeError, match=r"^PnP guided rounds must be 'RADIUS:BITS,...'"):
        parsed(["--pnp-guided-rounds", "10"])


def test_bin_localize_and_bin_evaluate_take_the_same_flags():
    from distillpose_jax.cli import evaluate, localize

    for module in (evaluate, localize):
        with pytest.raises(SystemExit) as e:
            module.main(["--help"])
        assert e.value.code == 0
    with pytest.raises(LocalizeError, match=r"^--pnp-\* settings are the PnP path's: add --refine pnp"):
        localize.main(["--workdir", "w", "--db", "d.npz", "--pnp-candidates", "4", "q.png"])
