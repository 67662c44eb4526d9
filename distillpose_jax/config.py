"""Run configuration: nested dataclasses, Python config files and ``--set key=value`` overrides.

A config file in ``configs/`` defines ``get_config() -> Config``; variants import
the default and override fields with ``dataclasses.replace`` or ``override``.
Unknown keys and badly typed values are rejected with the list of valid choices.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import typing
from pathlib import Path

from distillpose_jax.data.mining import CamNetConfig, NNNetPairConfig
from distillpose_jax.data.synthetic import SyntheticConfig

AUX_CHOICES = ("PA", "PF", "EA", "EF", "ATL", "FTL")
STAGES = ("pretrain", "finetune")
OPTIMIZERS = ("adam", "sgd")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    root: str = ""  # a folder in the 7-Scenes layout; "" = the synthetic default (generated once, cached)
    scenes: tuple[str, ...] = ()  # () = every scene folder under root
    synthetic: SyntheticConfig = SyntheticConfig()
    image_size: int = 64  # square network input (the paper: 224)
    frame: str = "world"  # relative translation frame: "world" (paper) or "camera"
    nnnet_pairs: str = ""  # an existing NN-Net list to train on; "" = generate from the data
    quadruplets: str = ""  # an existing CamNet list; "" = generate


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    swap: bool = True  # random pair swap with the exact inverse label
    blur_prob: float = 0.5  # Gaussian blur, sigma uniform in [0.1, 2.0]
    color_jitter: float = 0.4  # brightness, contrast and saturation factors in [1 - j, 1 + j]


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    head_hidden: int = 128  # width of the hidden layer of every pose head P_i
    aux_hidden: int = 128  # width of the hidden layer of the PA / PF heads


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    optimizer: str = "adam"
    lr: float = 1e-4
    momentum: float = 0.9  # SGD only (the paper does not give it; 0.9 is the usual choice)
    weight_decay: float = 0.0  # decoupled; never applied to the homoscedastic log-variances
    batch_size: int = 128
    epochs: int = 300
    warmup_steps: int = 0
    grad_clip: float = 0.0  # global-norm clipping; 0 = off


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
    eval_pairs: int = 256  # held-out pairs for the per-epoch validation line
    seed: int = 0


@dataclasses.dataclass(frozen=True)
class Config:
    data: DataConfig = DataConfig()
    nnnet: NNNetPairConfig = NNNetPairConfig()
    camnet: CamNetConfig = CamNetConfig()
    augment: AugmentConfig = AugmentConfig()
    model: ModelConfig = ModelConfig()
    loss: LossConfig = LossConfig()
    pretrain: OptimConfig = OptimConfig()
    finetune: OptimConfig = OptimConfig(optimizer="sgd", epochs=75)
    run: RunConfig = RunConfig()


class ConfigError(ValueError):
    pass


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
    hints = typing.get_type_hints(type(cfg))
    return dataclasses.replace(cfg, **{head: _parse_value(raw, current, key, hints.get(head))})


def apply_overrides(cfg: Config, sets: list[str]) -> Config:
    for item in sets or []:
        key, eq, raw = item.partition("=")
        if not eq:
            raise ConfigError(f"--set expects key=value, got {item!r}")
        cfg = override(cfg, key.strip(), raw.strip())
    return validate(cfg)


def validate(cfg: Config) -> Config:
    if cfg.data.frame not in ("world", "camera"):
        raise ConfigError(f"data.frame must be 'world' or 'camera', got {cfg.data.frame!r}")
    for name in ("pretrain", "finetune"):
        o = getattr(cfg, name)
        if o.optimizer not in OPTIMIZERS:
            raise ConfigError(f"{name}.optimizer must be one of {OPTIMIZERS}, got {o.optimizer!r}")
        if o.batch_size < 1 or o.epochs < 1 or o.lr <= 0:
            raise ConfigError(f"{name}: batch_size and epochs must be >= 1 and lr > 0")
    if cfg.data.image_size < 32:
        raise ConfigError(f"data.image_size must be >= 32 (the encoder downsamples by 4 before stage 1), got {cfg.data.image_size}")
    return cfg


def load_config(path: str | None = None) -> Config:
    """``get_config()`` of a Python config file (default: ``configs/default.py`` of this checkout, else built-in)."""
    if path is None:
        default = Path(__file__).resolve().parents[1] / "configs" / "default.py"
        if not default.is_file():
            return Config()
        path = str(default)
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{path}: config file not found")
    spec = importlib.util.spec_from_file_location(f"distillpose_config_{p.stem}", p)
    mod = importlib.util.module_from_spec(spec)
    import sys

    sys.path.insert(0, str(p.parent))
    try:
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(str(p.parent))
    if not hasattr(mod, "get_config"):
        raise ConfigError(f"{path}: a config file must define get_config()")
    return validate(mod.get_config())


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def to_json(cfg) -> str:
    return json.dumps(to_dict(cfg), indent=1, sort_keys=True)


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
            v = tuple(v)
        kwargs[f.name] = v
    return cls(**kwargs)


