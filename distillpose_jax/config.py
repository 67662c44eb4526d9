"""Run configuration: nested dataclasses, Python config files and ``--set key=value`` overrides.

All of a run's identity lives here (data root, auxiliary loss, homoscedastic
weighting, encoder initialisation): command-line flags are shorthands for
fields, and a workdir's ``run.json`` records the resolved config.

A config file defines ``get_config() -> Config``; the shipped ones are package data
(``distillpose_jax/configs/``, also reachable as ``configs/`` in a checkout) and are
found by name (``--config paper``) or path. Variants import the default and override
fields with ``dataclasses.replace``. Unknown keys and badly typed values are rejected
with the list of valid choices.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import typing
from pathlib import Path

from distillpose_jax.auxiliary import AUX_NAMES
from distillpose_jax.data.camnet import CamNetConfig
from distillpose_jax.data.mining import NNNetPairConfig
from distillpose_jax.data.synthetic import SyntheticConfig
from distillpose_jax.infra.errors import ConfigError, check_range
from distillpose_jax.infra.errors import LocalizeError
from distillpose_jax.localize_options import CONFIG_NAMES, LocalizeOptions
from distillpose_jax.pnp.settings import PnPSettings

OPTIMIZERS = ("adam", "sgd")
PACKAGE_CONFIGS = Path(__file__).resolve().parent / "configs"


@dataclasses.dataclass(frozen=True)
class DataConfig:
    root: str = ""  # a folder in the 7-Scenes layout; "" = the synthetic default (generated once, cached)
    scenes: tuple[str, ...] = ()  # () = every scene folder under root
    synthetic: SyntheticConfig = SyntheticConfig()
    image_size: int = 64  # square network input (the paper: 224)
    frame: str = "world"  # relative translation frame: "world" (paper) or "camera"
    nnnet_pairs: str = ""  # an existing NN-Net list to train on; "" = generate from the data
    quadruplets: str = ""  # an existing CamNet list; "" = generate
    # Further datasets (7-Scenes layout) whose scenes join training only: their training frames add NN-Net pairs
    # and CamNet quadruplets beside the target scenes' (a head that must answer in several scenes cannot learn one
    # scene's poses), never validation, evaluation or a database. Their scenes are named "extraK-NAME".
    extra_roots: tuple[str, ...] = ()
    # The last fraction of every training sequence is held out of training (pairs, quadruplets) and is the
    # validation queries, so validation (and seed selection) never sees test frames; 0 = validate on test frames.
    holdout_fraction: float = 0.0


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    swap: bool = True  # random pair swap with the exact inverse label
    blur_prob: float = 0.5  # Gaussian blur, sigma uniform in [0.1, 2.0]
    color_jitter: float = 0.4  # brightness, contrast and saturation factors in [1 - j, 1 + j]


RESNET34_BLOCKS = (3, 4, 6, 3)  # residual blocks per stage of torchvision's resnet34: the paper's encoder


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    head_hidden: int = 128  # width of the hidden layer of every pose head P_i
    aux_hidden: int = 128  # width of the hidden layer of the PA / PF heads
    init: str = ""  # pretraining encoder initialisation: "" (random) or "imagenet=PATH" (torchvision resnet34 weights)
    stage_blocks: tuple[int, ...] = RESNET34_BLOCKS  # fewer only in configs/tiny.py (tests check plumbing)


@dataclasses.dataclass(frozen=True)
class AuxConfig:
    name: str = ""  # fine-tuning's auxiliary loss: "" (plain L_PL) or one of auxiliary.AUX_NAMES
    homoscedastic: bool = False  # learnable log-variance weighting of L_PL and the auxiliary loss


PRECISIONS = ("float32", "bfloat16")


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    optimizer: str = "adam"
    lr: float = 1e-4
    momentum: float = 0.9  # SGD only (the paper does not give it; 0.9 is the usual choice)
    weight_decay: float = 0.0  # decoupled; never applied to the homoscedastic log-variances
    batch_size: int = 128
    steps: int = 100_000  # optimizer steps: the schedule's length, whatever the size of the data
    time_budget_s: float = 0.0  # stop (with a checkpoint) once this much wall clock has passed; 0 = no budget
    schedule: str = "constant"  # learning rate after warm-up: "constant" or "cosine" (to lr * final_lr_fraction)
    final_lr_fraction: float = 0.01
    warmup_steps: int = 0
    grad_clip: float = 0.0  # global-norm clipping; 0 = off
    freeze_batchnorm: bool = False  # fine-tuning only: BatchNorm in inference mode with the pretrained statistics
    precision: str = "float32"  # encoder compute dtype: "float32" or "bfloat16" (mixed: float32 weights, BN, heads)


@dataclasses.dataclass(frozen=True)
class LossConfig:
    beta: float = 1.0  # weight of the quaternion term in L_PL
    margin: float = 0.5  # triplet margin m
    aux_weight: float = 1.0  # weight of the auxiliary loss without --homoscedastic (the paper: 1)
    init_log_var_pose: float = 0.0  # initial homoscedastic log-variances
    init_log_var_aux: float = 0.0


@dataclasses.dataclass(frozen=True)
class RunConfig:
    log_every: int = 50  # steps between metric fetches (metrics stay on device in between)
    checkpoint_every: int = 500  # steps between checkpoints (plus one at every epoch end)
    keep_checkpoints: int = 3
    eval_pairs: int = 256  # held-out pairs for the validation lines
    eval_every: int = 0  # steps between validation lines; 0 = eight per run
    seed: int = 0
    # bin/reproduce: pretrain seeds run.seed .. run.seed + n - 1 and fine-tune the one whose P1 scores best on the
    # validation pairs (t / 0.1 m + r / 10 deg); > 1 needs data.holdout_fraction > 0.
    pretrain_seeds: int = 1
    # bin/reproduce with pretrain_seeds = n > 1: also fine-tune every variant from every seed and add, per
    # variant, the row of the ensemble variant (inference.localize_ensemble); the paper's rows stay one model's
    # (the selected seed with held-out frames, else run.seed), so no held-out frames are needed.
    ensemble: bool = False


@dataclasses.dataclass(frozen=True)
class LocalizeConfig:
    """The extra rows of ``bin/reproduce`` beside the paper's (inference settings, no workdir's identity).

    ``head_step``: the '<row>, half step' row applies this fraction of the head's relative pose
    (``t = t_db + s t_rel``, ``q = q_db q_rel^s``): on frames the head has not seen its error is about the
    neighbour's, and the two estimates are averaged (docs/history.md, "Chosen on fold a (seed 0)").
    ``gate``: the '<row>, gated' row keeps the neighbour's pose where the confidence is below this (the query
    lies farther from the database than that fraction of the database's own frames do from each other).
    ``top_k``: the '<row>, top-10 fusion' row applies the head to the query's k nearest database frames and
    averages the k composed poses (docs/history.md, "Top-10 fusion").
    ``refine``: ``"pnp"`` adds the '<row>, PnP on database depth' row where the scenes have depth, '<row>, PnP on
    triangulated points' where they have none (ORB matches against the frames a bag of words retrieves, then PnP;
    ``pnp.solve``; docs/results.md, "The accurate path"); ``""``: no such row. ``pnp``: that row's PnP settings
    (``pnp.settings.PnPSettings``, each field's flag ``--pnp-*`` in ``bin/localize`` and ``bin/evaluate``), set by
    ``--set localize.pnp.candidates=5`` ('none' for a setting left to the database's points).
    """

    head_step: float = 0.5
    gate: float = 0.05
    top_k: int = 10
    refine: str = "pnp"
    pnp: PnPSettings = PnPSettings()


@dataclasses.dataclass(frozen=True)
class Config:
    data: DataConfig = DataConfig()
    nnnet: NNNetPairConfig = NNNetPairConfig()
    camnet: CamNetConfig = CamNetConfig()
    augment: AugmentConfig = AugmentConfig()
    model: ModelConfig = ModelConfig()
    loss: LossConfig = LossConfig()
    pretrain: OptimConfig = OptimConfig()
    finetune: OptimConfig = OptimConfig(optimizer="sgd", steps=20_000)
    aux: AuxConfig = AuxConfig()
    run: RunConfig = RunConfig()
    localize: LocalizeConfig = LocalizeConfig()


# The config groups (or single keys) that each stage reads: a workdir's identity is these, and only these,
# so changing a fine-tuning setting never invalidates a pretraining workdir.
# run.pretrain_seeds and run.ensemble are the study's choice (bin/reproduce), not a workdir's: each seed's
# workdir is a plain run.
_RUN_KEYS = tuple(f"run.{f.name}" for f in dataclasses.fields(RunConfig) if f.name not in ("pretrain_seeds", "ensemble"))
STAGE_KEYS = {
    "pretrain": ("data", "nnnet", "augment", "model.head_hidden", "model.init", "loss.beta", "pretrain") + _RUN_KEYS,
    "finetune": ("data", "nnnet", "camnet", "augment", "model.head_hidden", "model.aux_hidden", "loss", "finetune",
                 "aux") + _RUN_KEYS,
}




def _field_names(obj) -> list[str]:
    return [f.name for f in dataclasses.fields(obj)]


def _parse_value(raw: str, current, key: str, hint):
    if isinstance(current, bool):
        if raw.lower() in ("1", "true", "yes", "on"):
            return True
        if raw.lower() in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{key}: expected true/false, got {raw!r}")
    if isinstance(current, tuple):
        items = [x for x in raw.split(",") if x.strip()]
        args = typing.get_args(hint)
        elem = args[0] if args else str
        try:
            return tuple(elem(x.strip()) for x in items)
        except ValueError:
            raise ConfigError(f"{key}: expected a comma-separated list of {elem.__name__}, got {raw!r}") from None
    for typ in (int, float, str):
        if isinstance(current, typ):
            try:
                return typ(raw)
            except ValueError:
                raise ConfigError(f"{key}: expected {typ.__name__}, got {raw!r}") from None
    raise ConfigError(f"{key}: cannot set a field of type {type(current).__name__} from the command line")


def override(cfg, key: str, raw: str, _prefix: str = ""):
    """``cfg`` with the dotted ``key`` set from the string ``raw`` (typed like the current value)."""
    head, _, rest = key.partition(".")
    names = _field_names(cfg)
    if head not in names:
        raise ConfigError(f"unknown config key {_prefix + key!r}; valid keys here: {', '.join(_prefix + n for n in names)}")
    current = getattr(cfg, head)
    if rest:
        if not dataclasses.is_dataclass(current):
            raise ConfigError(f"{key}: {head} is a value, not a group")
        return dataclasses.replace(cfg, **{head: override(current, rest, raw, _prefix + head + ".")})
    if dataclasses.is_dataclass(current):
        raise ConfigError(f"{key} is a group; set one of its fields: {', '.join(head + '.' + n for n in _field_names(current))}")
    field = next(f for f in dataclasses.fields(cfg) if f.name == head)
    kind = field.metadata.get("kind")
    if kind is not None and kind is not bool:  # a field that says how its text reads (PnPSettings' flags)
        if raw.lower() == "none" and field.default is None:
            return dataclasses.replace(cfg, **{head: None})
        try:
            return dataclasses.replace(cfg, **{head: kind(raw)})
        except LocalizeError as e:
            raise ConfigError(f"{_prefix + key}: {e}") from None
        except ValueError:
            raise ConfigError(f"{_prefix + key}: expected {kind.__name__}{' or none' if field.default is None else ''}, "
                              f"got {raw!r}") from None
    if current is None:
        raise ConfigError(f"{_prefix + key}: cannot set a field of type NoneType from the command line")
    hints = typing.get_type_hints(type(cfg))
    return dataclasses.replace(cfg, **{head: _parse_value(raw, current, key, hints.get(head))})


def apply_overrides(cfg: Config, sets: list[str]) -> Config:
    for item in sets or []:
        key, eq, raw = item.partition("=")
        if not eq:
            raise ConfigError(f"--set expects key=value, got {item!r}")
        cfg = override(cfg, key.strip(), raw.strip())
    return validate(cfg)


def _check_optim(name: str, o: OptimConfig) -> None:
    """One stage's optimizer settings (``pretrain`` or ``finetune``)."""
    if o.optimizer not in OPTIMIZERS:
        raise ConfigError(f"{name}.optimizer must be one of {OPTIMIZERS}, got {o.optimizer!r}")
    if o.batch_size < 1 or o.steps < 1:
        raise ConfigError(f"{name}.batch_size and {name}.steps must be >= 1, got {o.batch_size} and {o.steps}")
    for field in ("lr", "momentum", "weight_decay", "grad_clip", "time_budget_s", "final_lr_fraction"):
        v = getattr(o, field)
        if not math.isfinite(v) or v < 0 or (field == "lr" and v == 0):
            raise ConfigError(f"{name}.{field} must be a finite number {'> 0' if field == 'lr' else '>= 0'}, got {v}")
    if o.warmup_steps < 0:
        raise ConfigError(f"{name}.warmup_steps must be >= 0, got {o.warmup_steps}")
    if o.schedule not in ("constant", "cosine"):
        raise ConfigError(f"{name}.schedule must be 'constant' or 'cosine', got {o.schedule!r}")
    if o.schedule == "cosine" and o.warmup_steps >= o.steps:
        raise ConfigError(f"{name}.warmup_steps ({o.warmup_steps}) must be fewer than {name}.steps ({o.steps}): the "
                          f"cosine decay needs steps after the warm-up (--set {name}.warmup_steps=N, N < {o.steps})")
    if o.precision not in PRECISIONS:
        raise ConfigError(f"{name}.precision must be one of {', '.join(PRECISIONS)}, got {o.precision!r}")


def validate(cfg: Config) -> Config:
    cfg.nnnet.check()
    cfg.camnet.check()
    cfg.data.synthetic.check()
    check_range("augment", cfg.augment, floats={"blur_prob": (0, 1), "color_jitter": (0, 1)})
    check_range("model", cfg.model, ints={"head_hidden": (1, 65536), "aux_hidden": (1, 65536)})
    if cfg.data.frame not in ("world", "camera"):
        raise ConfigError(f"data.frame must be 'world' or 'camera', got {cfg.data.frame!r}")
    for extra in cfg.data.extra_roots:
        if not extra or (cfg.data.root and extra.rstrip("/") == cfg.data.root.rstrip("/")):
            raise ConfigError(f"data.extra_roots names dataset folders other than data.root, got {extra!r}")
    for name in ("pretrain", "finetune"):
        _check_optim(name, getattr(cfg, name))
    if cfg.pretrain.freeze_batchnorm:
        raise ConfigError("pretrain.freeze_batchnorm: BatchNorm can only be frozen when fine-tuning (finetune.freeze_batchnorm)")
    if cfg.aux.name and cfg.aux.name not in AUX_NAMES:
        raise ConfigError(f"aux.name (--aux) must be one of {', '.join(AUX_NAMES)} (or empty for plain PL), got {cfg.aux.name!r}")
    if cfg.aux.homoscedastic and not cfg.aux.name:
        raise ConfigError("aux.homoscedastic (--homoscedastic) weighs the pose loss against an auxiliary loss: it needs --aux")
    blocks = cfg.model.stage_blocks
    if len(blocks) != 4 or not all(isinstance(b, int) and b >= 1 for b in blocks):
        raise ConfigError(f"model.stage_blocks must be 4 block counts >= 1 (ResNet34: {RESNET34_BLOCKS}), got {blocks!r}")
    if cfg.model.init:
        kind, eq, path = cfg.model.init.partition("=")
        if kind != "imagenet" or not eq or not path:
            raise ConfigError(f"model.init (--init) expects imagenet=PATH, got {cfg.model.init!r}")
        if tuple(blocks) != RESNET34_BLOCKS:
            raise ConfigError(f"model.init (--init) loads resnet34 weights: model.stage_blocks must be {RESNET34_BLOCKS}, got {blocks!r}")
    r = cfg.run
    for field in ("log_every", "checkpoint_every", "keep_checkpoints", "eval_pairs"):
        if getattr(r, field) < 1:
            raise ConfigError(f"run.{field} must be >= 1, got {getattr(r, field)}"
                              + (" (0 would delete every checkpoint)" if field == "keep_checkpoints" else ""))
    if r.eval_every < 0 or r.seed < 0:
        raise ConfigError(f"run.eval_every and run.seed must be >= 0, got {r.eval_every} and {r.seed}")
    for field in ("beta", "margin", "aux_weight", "init_log_var_pose", "init_log_var_aux"):
        if not math.isfinite(getattr(cfg.loss, field)):
            raise ConfigError(f"loss.{field} must be finite, got {getattr(cfg.loss, field)}")
    if r.pretrain_seeds < 1:
        raise ConfigError(f"run.pretrain_seeds must be >= 1, got {r.pretrain_seeds}")
    if not 0.0 <= cfg.data.holdout_fraction < 0.5:
        raise ConfigError(f"data.holdout_fraction must be in [0, 0.5), got {cfg.data.holdout_fraction}")
    if r.pretrain_seeds > 1 and cfg.data.holdout_fraction == 0 and not r.ensemble:
        raise ConfigError("run.pretrain_seeds > 1 selects a seed on the validation pairs; with data.holdout_fraction=0 "
                          "those are test frames, so set data.holdout_fraction (e.g. 0.1) to select on training frames, "
                          "or set run.ensemble=true to use every seed")
    if r.ensemble and r.pretrain_seeds < 2:
        raise ConfigError(f"run.ensemble needs run.pretrain_seeds >= 2 (its members), got {r.pretrain_seeds}")
    if cfg.data.image_size < 32:
        raise ConfigError(f"data.image_size must be >= 32 (the encoder downsamples by 4 before stage 1), got {cfg.data.image_size}")
    loc = cfg.localize  # the extra rows' values, each checked as localize checks it
    LocalizeOptions(head_step=loc.head_step, gate=loc.gate, top_k=loc.top_k).check(CONFIG_NAMES, ConfigError)
    if loc.refine not in ("", "pnp"):
        raise ConfigError(f"localize.refine must be '' or 'pnp', got {loc.refine!r}")
    try:
        loc.pnp.check()
    except LocalizeError as e:
        raise ConfigError(f"localize.pnp: {e}") from None
    return cfg


def shipped_config_names() -> list[str]:
    return sorted(f.stem for f in PACKAGE_CONFIGS.glob("*.py") if f.stem != "__init__")


def resolve_config_path(name: str | None) -> Path:
    """A config file: an existing path, or the name of a shipped config ('default', 'paper', 'tiny[.py]')."""
    if name is None:
        return PACKAGE_CONFIGS / "default.py"
    p = Path(name)
    shipped = PACKAGE_CONFIGS / (p.name if p.suffix == ".py" else p.name + ".py")
    # A bare shipped name ('tiny') means the shipped config, even where a file of that name happens to lie in
    # the working folder; a file is named with its suffix or a folder ('./tiny.py', 'my/tiny').
    if p.suffix != ".py" and p.parent == Path(".") and shipped.is_file():
        return shipped
    if p.is_file():
        return p
    if p.parent == Path(".") or p.parent.name == "configs":
        if shipped.is_file():
            return shipped
    names = ", ".join(shipped_config_names())
    raise ConfigError(f"{name}: config file not found (shipped configs: {names})")


def load_config(path: str | None = None) -> Config:
    """``get_config()`` of a config file (default: the shipped ``configs/default.py``)."""
    p = resolve_config_path(path)
    spec = importlib.util.spec_from_file_location(f"distillpose_config_{p.stem}", p)
    if spec is None or spec.loader is None:
        raise ConfigError(f"{p}: not a Python config file (name it NAME.py)")
    mod = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(mod)
    except SyntaxError as e:
        raise ConfigError(f"{p}: line {e.lineno}: {e.msg}") from None
    except Exception as e:  # noqa: BLE001 - a user's config raising anything is that config's fault, named as such
        raise ConfigError(f"{p}: running it failed ({type(e).__name__}: {e})") from None
    if not hasattr(mod, "get_config"):
        raise ConfigError(f"{p}: a config file must define get_config()")
    try:
        cfg = mod.get_config()
    except Exception as e:  # noqa: BLE001
        raise ConfigError(f"{p}: get_config() failed ({type(e).__name__}: {e})") from None
    if not isinstance(cfg, Config):
        raise ConfigError(f"{p}: get_config() must return a distillpose_jax.config.Config, got {type(cfg).__name__}")
    return validate(cfg)


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def _tuples(v):
    """A JSON list (of lists) as the tuple (of tuples) a frozen config holds."""
    return tuple(_tuples(x) for x in v) if isinstance(v, list) else v


def from_dict(cls, d: dict):
    """Inverse of ``to_dict`` (for configs saved in a workdir)."""
    kwargs = {}
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name not in d:
            continue
        v = d[f.name]
        typ = hints[f.name]
        if dataclasses.is_dataclass(typ):
            v = from_dict(typ, v)
        elif isinstance(v, list):
            v = _tuples(v)
        kwargs[f.name] = v
    return cls(**kwargs)


