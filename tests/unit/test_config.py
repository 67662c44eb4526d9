"""Config files, overrides, validation, the aux registry and the per-stage workdir identity."""

import dataclasses

import pytest

from distillpose_jax import auxiliary, models
from distillpose_jax import workdir as workdirs
from distillpose_jax.config import (
    Config,
    ConfigError,
    apply_overrides,
    load_config,
    resolve_config_path,
    to_dict,
)


def test_shipped_configs_load_by_name_and_path():
    default = load_config()
    assert load_config("default") == default == load_config(str(resolve_config_path("default.py")))
    assert default.data.image_size == 32 and default != Config()  # the shipped default, never the bare dataclass
    assert load_config("paper").data.image_size == 224
    assert load_config("configs/tiny.py") == load_config("tiny")
    with pytest.raises(ConfigError, match=r"nope.py: config file not found \(shipped configs: default, paper, real, tiny\)"):
        load_config("nope.py")


def test_overrides_and_validation():
    cfg = load_config("tiny")
    with pytest.raises(ConfigError, match=r"unknown config key 'pretrain.lrr'; valid keys here: pretrain.optimizer"):
        apply_overrides(cfg, ["pretrain.lrr=1"])
    with pytest.raises(ConfigError, match="expected int"):
        apply_overrides(cfg, ["pretrain.batch_size=many"])
    with pytest.raises(ConfigError, match="optimizer must be one of"):
        apply_overrides(cfg, ["finetune.optimizer=lamb"])
    with pytest.raises(ConfigError, match=r"aux.name \(--aux\) must be one of PA, PF, EA, EF, ATL, FTL"):
        apply_overrides(cfg, ["aux.name=XX"])
    with pytest.raises(ConfigError, match="needs --aux"):
        apply_overrides(cfg, ["aux.homoscedastic=true"])
    with pytest.raises(ConfigError, match=r"model.init \(--init\) expects imagenet=PATH"):
        apply_overrides(cfg, ["model.init=resnet.pth"])
    with pytest.raises(ConfigError, match=r"model.stage_blocks must be 4 block counts >= 1 \(ResNet34: \(3, 4, 6, 3\)\), got \(1, 0, 1, 1\)"):
        apply_overrides(cfg, ["model.stage_blocks=1,0,1,1"])
    with pytest.raises(ConfigError, match=r"model.init \(--init\) loads resnet34 weights: model.stage_blocks must be \(3, 4, 6, 3\), got \(1, 1, 1, 1\)"):
        apply_overrides(cfg, ["model.init=imagenet=r.npz"])
    assert apply_overrides(cfg, ["model.stage_blocks=3,4,6,3", "model.init=imagenet=r.npz"]).model.stage_blocks == (3, 4, 6, 3)
    assert apply_overrides(cfg, ["aux.name=PA", "aux.homoscedastic=yes"]).aux.homoscedastic is True
    with pytest.raises(ConfigError, match=r"localize.head_step must be in \[0, 1\], got 1.5"):
        apply_overrides(cfg, ["localize.head_step=1.5"])
    with pytest.raises(ConfigError, match=r"localize.gate must be in \[0, 1\] \(a confidence\), got nan"):
        apply_overrides(cfg, ["localize.gate=nan"])
    with pytest.raises(ConfigError, match=r"localize.top_k must be an integer >= 1, got 0"):
        apply_overrides(cfg, ["localize.top_k=0"])
    real = load_config("real")  # a short run of the real recipe: refused in one line, not an optax traceback
    with pytest.raises(ConfigError) as e:
        apply_overrides(real, ["pretrain.steps=40"])
    assert str(e.value) == (f"pretrain.warmup_steps ({real.pretrain.warmup_steps}) must be fewer than pretrain.steps (40): "
                            "the cosine decay needs steps after the warm-up (--set pretrain.warmup_steps=N, N < 40)")


def test_real_config_docstring_lists_every_difference_from_the_default():
    """configs/real.py overrides single fields of the default, and its docstring names each one."""
    import importlib

    from distillpose_jax.config import to_dict

    def flat(d, prefix=""):
        for k, v in d.items():
            yield from (flat(v, f"{prefix}{k}.") if isinstance(v, dict) else [(prefix + k, v)])

    real, default = dict(flat(to_dict(load_config("real")))), dict(flat(to_dict(load_config("default"))))
    differing = {k for k in real if real[k] != default[k]}
    assert differing == {"nnnet.pairs_per_frame", "nnnet.stride", "camnet.medium_min_rotation_deg", "camnet.stride",
                         "pretrain.steps", "pretrain.schedule", "pretrain.warmup_steps", "finetune.schedule", "finetune.lr"}
    doc = importlib.import_module("distillpose_jax.configs.real").__doc__
    assert all(f"``{k}" in doc for k in differing), [k for k in differing if f"``{k}" not in doc]


def test_registry_drives_heads_and_partners():
    assert auxiliary.AUX_NAMES == ("PA", "PF", "EA", "EF", "ATL", "FTL")
    assert {n: a.head_outputs for n, a in auxiliary.AUX_LOSSES.items() if a.head_outputs} == {"PA": 1, "PF": 2}
    assert auxiliary.get("FTL").partners == (0, 2) and auxiliary.get("PF").partners == (0, 1, 2)
    cfg = apply_overrides(load_config("tiny"), ["aux.name=EA"])
    assert models.distilled_model(cfg).aux is None  # EA acts on descriptors: no head
    assert models.distilled_model(apply_overrides(cfg, ["aux.name=PF"])).aux == "PF"
    assert workdirs.run_name(apply_overrides(cfg, ["aux.homoscedastic=true"])) == "L1 (PL+EA+H)"
    assert workdirs.run_name(dataclasses.replace(cfg, aux=Config().aux)) == "L1 (PL, fine-tuned)"


def test_stage_identity_holds_only_what_the_stage_reads():
    cfg = load_config("tiny")
    other = apply_overrides(cfg, ["camnet.medium_min_rotation_deg=20", "finetune.lr=0.5", "aux.name=PA"])
    assert workdirs.identity("pretrain", to_dict(cfg)) == workdirs.identity("pretrain", to_dict(other))
    assert workdirs.identity("finetune", to_dict(cfg)) != workdirs.identity("finetune", to_dict(other))
    moved = apply_overrides(cfg, ["data.root=/elsewhere"])
    assert workdirs.identity("pretrain", to_dict(cfg)) != workdirs.identity("pretrain", to_dict(moved))
    seeds = apply_overrides(cfg, ["data.holdout_fraction=0.1"])
    assert workdirs.identity("pretrain", to_dict(seeds)) != workdirs.identity("pretrain", to_dict(cfg))
    # the study's seed count is not a workdir's identity: each seed's workdir is a plain run
    many = apply_overrides(seeds, ["run.pretrain_seeds=3"])
    assert workdirs.identity("pretrain", to_dict(many)) == workdirs.identity("pretrain", to_dict(seeds))


def test_a_workdir_from_before_a_new_field_still_resumes(tmp_path):
    """run.json written before a config field existed compares as that field's default, not as a change."""
    import json

    cfg = load_config("tiny")
    info = {"stage": "pretrain", "config": to_dict(cfg)}
    old = json.loads(json.dumps(info))
    del old["config"]["data"]["holdout_fraction"], old["config"]["pretrain"]["precision"]
    (tmp_path / "checkpoints" / "5").mkdir(parents=True)
    (tmp_path / "run.json").write_text(json.dumps(old))
    workdirs.check_workdir(tmp_path, info)  # no error
    changed = {"stage": "pretrain", "config": to_dict(apply_overrides(cfg, ["pretrain.precision=bfloat16"]))}
    with pytest.raises(workdirs.WorkdirError, match=r"pretrain.precision: 'float32' -> 'bfloat16'"):
        workdirs.check_workdir(tmp_path, changed)


def test_seed_selection_needs_held_out_training_frames():
    cfg = load_config("tiny")
    with pytest.raises(ConfigError, match=r"^run.pretrain_seeds > 1 selects a seed on the validation pairs; with "
                                          r"data.holdout_fraction=0 those are test frames"):
        apply_overrides(cfg, ["run.pretrain_seeds=2"])
    with pytest.raises(ConfigError, match=r"^data.holdout_fraction must be in \[0, 0.5\), got 0.5$"):
        apply_overrides(cfg, ["data.holdout_fraction=0.5"])
    with pytest.raises(ConfigError, match=r"^run.pretrain_seeds must be >= 1, got 0$"):
        apply_overrides(cfg, ["run.pretrain_seeds=0"])
    assert apply_overrides(cfg, ["data.holdout_fraction=0.1", "run.pretrain_seeds=2"]).run.pretrain_seeds == 2
    assert apply_overrides(cfg, ["run.pretrain_seeds=3", "run.ensemble=true"]).run.ensemble  # no selection: no holdout
    with pytest.raises(ConfigError, match=r"^run.ensemble needs run.pretrain_seeds >= 2 \(its members\), got 1$"):
        apply_overrides(cfg, ["run.ensemble=true"])


def test_bad_config_files_are_one_line(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "tiny").write_text("not python at all")  # a stray file does not shadow the shipped name
    assert load_config("tiny") == load_config(str(resolve_config_path("tiny")))
    (tmp_path / "syntax.py").write_text("def get_config(:\n")
    with pytest.raises(ConfigError, match=r"syntax.py: line 1: "):
        load_config("syntax.py")
    (tmp_path / "answer.py").write_text("def get_config():\n    return 42\n")
    with pytest.raises(ConfigError, match="answer.py: get_config\\(\\) must return a distillpose_jax.config.Config, got int"):
        load_config("answer.py")
    (tmp_path / "boom.py").write_text("import not_a_module_anywhere\n")
    with pytest.raises(ConfigError, match="boom.py: running it failed \\(ModuleNotFoundError"):
        load_config("boom.py")
    (tmp_path / "raises.py").write_text("def get_config():\n    raise KeyError('x')\n")
    with pytest.raises(ConfigError, match="raises.py: get_config\\(\\) failed \\(KeyError"):
        load_config("raises.py")


@pytest.mark.parametrize("override, message", [
    ("nnnet.stride=0", "nnnet.stride must be an integer >= 1, got 0"),
    ("augment.blur_prob=2", "augment.blur_prob must be a finite number in [0, 1], got 2.0"),
    ("nnnet.assumed_depth_m=-1", "nnnet.assumed_depth_m must be a finite number >= 0, got -1.0"),
    ("camnet.assumed_depth_m=nan", "camnet.assumed_depth_m must be a finite number >= 0, got nan"),
    ("camnet.hard_min_overlap=0.5", "camnet.hard_min_overlap (0.5) must not exceed camnet.hard_max_overlap (0.3)"),
    ("nnnet.min_overlap=1.5", "nnnet.min_overlap must be a finite number in [0, 1], got 1.5"),
    ("data.synthetic.n_train=5", "data.synthetic.n_train (5) must be fewer than data.synthetic.sequences_per_scene (3): "
                                 "the rest are the test sequences"),
])
def test_every_config_group_checks_its_ranges(override, message):
    with pytest.raises(ConfigError) as e:
        apply_overrides(load_config("tiny"), [override])
    assert str(e.value) == message


def test_the_pnp_settings_live_in_the_config_and_read_back():
    """``localize.pnp`` is ``PnPSettings``: set by ``--set`` (each field read as its flag reads it, 'none' for one
    left to the database's points), checked by ``validate``, and through a workdir's JSON unchanged."""
    import json

    from distillpose_jax.config import Config, apply_overrides, from_dict, to_dict
    from distillpose_jax.pnp.settings import PnPSettings

    cfg = apply_overrides(Config(), ["localize.pnp.candidates=4", "localize.pnp.guided_rounds=10:100",
                                     "localize.pnp.ransac=classic"])
    assert cfg.localize.pnp == PnPSettings(candidates=4, guided_rounds=((10, 100),), ransac="classic")
    assert from_dict(Config, json.loads(json.dumps(to_dict(cfg)))) == cfg
    assert apply_overrides(cfg, ["localize.pnp.candidates=none"]).localize.pnp.candidates is None
    for item, message in [("localize.pnp.candidates=0", "localize.pnp: PnP candidates must be an integer >= 1, got 0"),
                          ("localize.pnp.candidates=x", "localize.pnp.candidates: expected int or none, got 'x'"),
                          ("localize.pnp.ransac=foo", "localize.pnp: PnP ransac must be one of usac, classic, got 'foo'"),
                          ("localize.pnp.guided_rounds=3", "localize.pnp.guided_rounds: PnP guided rounds must be "
                                                           "'RADIUS:BITS,...' (e.g. '10:100,3:64') or 'none', got '3'")]:
        with pytest.raises(ConfigError) as e:
            apply_overrides(Config(), [item])
        assert str(e.value) == message
