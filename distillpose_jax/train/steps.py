"""Pure train and eval steps: ``(state, batch) -> (state, metrics)``; static settings bound with ``bind``.

Batches (see ``data.pipeline``):
* pairs: ``img_db, img_q`` (B, S, S, 3) uint8, ``t`` (B, 3), ``q`` (B, 4), ``seed`` (B,), ``mask`` (B,)
* quadruplets: ``images`` (B, 4, S, S, 3) (anchor, easy, medium, hard), ``t`` (B, 3, 3), ``q`` (B, 3, 4),
  ``alpha``, ``d1``, ``d2`` (B, 3) per partner, ``swap`` (B,), ``seed``, ``mask``

Parameters are ``{'model': ..., ['log_vars': {'pose', 'aux'}]}``: the homoscedastic
log-variances live beside the model's weights, are trained with them, never get
weight decay, and are reported in the metrics.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from flax.training import train_state

from distillpose_jax import auxiliary
from distillpose_jax import geometry
from distillpose_jax import losses
from distillpose_jax.data.pipeline import augment_images


class TrainState(train_state.TrainState):
    batch_stats: Any = None


@dataclasses.dataclass(frozen=True)
class Bound:
    """A step with its static settings, equal (and hashing equal) to another with the same step and settings:
    unlike a ``functools.partial``, a second run of the same configuration in one process then finds its
    jitted step already traced and compiled (``Trainer``)."""

    fn: Callable
    settings: tuple[tuple[str, Any], ...]

    def __call__(self, *args):
        return self.fn(*args, **dict(self.settings))


def bind(fn: Callable, **settings) -> Bound:
    """``fn`` with keyword ``settings`` bound; each must be hashable (modules, configs, numbers, strings), as
    ``jax.jit`` hashes the function it compiles."""
    for name, value in settings.items():
        try:
            hash(value)
        except TypeError:
            raise TypeError(f"{getattr(fn, '__name__', fn)}: setting {name!r} is not hashable "
                            f"({type(value).__name__}); pass arrays in the batch or the state") from None
    return Bound(fn, tuple(sorted(settings.items())))


@functools.lru_cache(maxsize=64)
def make_optimizer(opt_cfg, has_log_vars: bool = False) -> optax.GradientTransformation:
    """Adam or SGD (with momentum), optional warm-up and cosine decay, clipping, and decoupled weight decay (not on
    the log-variances). One object per setting (the transformation is pure): the optimizer is part of a
    ``TrainState``'s structure, so runs of one configuration share their jitted steps."""
    lr = opt_cfg.lr
    if opt_cfg.schedule == "cosine":
        lr = optax.warmup_cosine_decay_schedule(0.0, opt_cfg.lr, max(opt_cfg.warmup_steps, 1), max(opt_cfg.steps, 2),
                                                end_value=opt_cfg.lr * opt_cfg.final_lr_fraction)
    elif opt_cfg.warmup_steps:
        lr = optax.linear_schedule(0.0, opt_cfg.lr, opt_cfg.warmup_steps)
    parts = []
    if opt_cfg.grad_clip:
        parts.append(optax.clip_by_global_norm(opt_cfg.grad_clip))
    if not opt_cfg.weight_decay:
        parts.append(optax.adam(lr) if opt_cfg.optimizer == "adam" else optax.sgd(lr, momentum=opt_cfg.momentum or None))
        return optax.chain(*parts)
    # Decoupled (AdamW / SGDW, Loshchilov & Hutter): the decay is added after Adam's scaling, so every weight
    # shrinks by lr * weight_decay * w a step whatever its gradient statistics.
    mask = lambda p: {k: jax.tree_util.tree_map(lambda _: k != "log_vars", v) for k, v in p.items()}  # noqa: E731
    if opt_cfg.optimizer == "adam":
        parts.append(optax.scale_by_adam())
    elif opt_cfg.momentum:
        parts.append(optax.trace(decay=opt_cfg.momentum))
    parts += [optax.add_decayed_weights(opt_cfg.weight_decay, mask=mask), optax.scale_by_learning_rate(lr)]
    return optax.chain(*parts)


def _augment(batch_images, seeds, augment_cfg, salt: int):
    if augment_cfg is None:
        return batch_images.astype(jnp.float32)
    return augment_images(seeds, batch_images, augment_cfg.color_jitter, augment_cfg.blur_prob, salt)


# ------------------------------------------------------------------ pretraining (layerwise)

def pretrain_loss(params, batch_stats, batch, *, model, beta, augment_cfg, train: bool = True):
    imgs = _augment(jnp.stack([batch["img_db"], batch["img_q"]], 1), batch["seed"], augment_cfg if train else None, 1)
    variables = {"params": params["model"], "batch_stats": batch_stats}
    if train:
        out, upd = model.apply(variables, imgs[:, 0], imgs[:, 1], train=True, mutable=["batch_stats"])
        new_stats = upd["batch_stats"]
    else:
        out, new_stats = model.apply(variables, imgs[:, 0], imgs[:, 1], train=False), batch_stats
    per_head = [losses.pose_loss(t, q, batch["t"], batch["q"], beta, batch["mask"]) for t, q in out["poses"]]
    loss = sum(per_head)
    metrics = {"loss": loss, **{f"loss_P{i + 1}": v for i, v in enumerate(per_head)}}
    return loss, (new_stats, metrics, out)


def pretrain_step(state: TrainState, batch, *, model, beta: float, augment_cfg):
    grad_fn = jax.value_and_grad(pretrain_loss, has_aux=True)
    (_, (stats, metrics, _)), grads = grad_fn(state.params, state.batch_stats, batch, model=model, beta=beta,
                                               augment_cfg=augment_cfg)
    state = state.apply_gradients(grads=grads, batch_stats=stats)
    metrics["grad_norm"] = optax.tree.norm(grads)
    return state, metrics


def pose_errors(t_hat, q_hat, t, q):
    """Retrieval-free errors of a relative pose: metres and degrees (= absolute errors after composing)."""
    return geometry.translation_error(t_hat, t), geometry.rotation_error_deg(q_hat, q)


def pretrain_eval_step(state: TrainState, batch, *, model):
    """Per-example errors of every head (masked rows carry mask = 0)."""
    variables = {"params": state.params["model"], "batch_stats": state.batch_stats}
    out = model.apply(variables, batch["img_db"], batch["img_q"], train=False)
    errs = {}
    for i, (t_hat, q_hat) in enumerate(out["poses"]):
        errs[f"P{i + 1}_t"], errs[f"P{i + 1}_r"] = pose_errors(t_hat, q_hat, batch["t"], batch["q"])
    errs["mask"] = batch["mask"]
    return errs


# ------------------------------------------------------------------ fine-tuning (distilled + auxiliary)

def finetune_loss(params, batch_stats, batch, *, model, aux: str | None, homoscedastic: bool, beta: float,
                  margin: float, aux_weight: float, augment_cfg, freeze_batchnorm: bool = False):
    """L_PL on the easy pair, plus the auxiliary loss on the pairs the paper names, combined plainly or with H.

    Plain: L = L_PL + w L_aux. Homoscedastic (H): L = L_PL exp(-s_p) + s_p + L_aux exp(-s_a) + s_a.
    """
    imgs = _augment(batch["images"], batch["seed"], augment_cfg, 2)
    b = imgs.shape[0]
    variables = {"params": params["model"], "batch_stats": batch_stats}
    flat = imgs.reshape((-1,) + imgs.shape[2:])
    if freeze_batchnorm:  # normalise with the pretrained running statistics and keep them as they are
        feats, upd = model.apply(variables, flat, train=False, method=type(model).embed), {"batch_stats": batch_stats}
    else:
        feats, upd = model.apply(variables, flat, train=True, method=type(model).embed, mutable=["batch_stats"])
    f = feats.reshape(b, 4, -1)
    fa, partners = f[:, 0], f[:, 1:]
    mask = batch["mask"]
    swap = batch["swap"][:, None]
    f_db = jnp.where(swap, partners[:, 0], fa)
    f_q = jnp.where(swap, fa, partners[:, 0])
    pmodel = {"params": params["model"]}
    t_hat, q_hat = model.apply(pmodel, f_db, f_q, method=type(model).pose)
    l_pose = losses.pose_loss(t_hat, q_hat, batch["t"][:, 0], batch["q"][:, 0], beta, mask)
    metrics = {"loss_PL": l_pose}
    l_aux = jnp.zeros(())
    if aux is not None:
        spec = auxiliary.get(aux)
        preds = ([model.apply(pmodel, fa, partners[:, j], method=type(model).predict_aux) for j in spec.partners]
                 if spec.head_outputs else None)
        l_aux = auxiliary.aux_loss(aux, fa, partners, preds, batch, margin, mask)
    if aux is None:
        loss = l_pose
    elif homoscedastic:
        lv = params["log_vars"]
        loss = losses.homoscedastic([l_pose, l_aux], [lv["pose"], lv["aux"]])
        metrics.update(log_var_pose=lv["pose"], log_var_aux=lv["aux"])
    else:
        loss = l_pose + aux_weight * l_aux
    if aux is not None:
        metrics[f"loss_{aux}"] = l_aux
    metrics["loss"] = loss
    return loss, (upd["batch_stats"], metrics)


def finetune_step(state: TrainState, batch, **kw):
    grad_fn = jax.value_and_grad(finetune_loss, has_aux=True)
    (_, (stats, metrics)), grads = grad_fn(state.params, state.batch_stats, batch, **kw)
    state = state.apply_gradients(grads=grads, batch_stats=stats)
    metrics["grad_norm"] = optax.tree.norm(grads)
    return state, metrics


def distilled_eval_step(state: TrainState, batch, *, model):
    """Errors of P1 of the distilled model on held-out pairs (same batch format as pretraining)."""
    variables = {"params": state.params["model"], "batch_stats": state.batch_stats}
    out = model.apply(variables, batch["img_db"], batch["img_q"], train=False)
    t_hat, q_hat = out["pose"]
    e_t, e_r = pose_errors(t_hat, q_hat, batch["t"], batch["q"])
    return {"P1_t": e_t, "P1_r": e_r, "mask": batch["mask"]}


def sum_metrics(acc, metrics):
    """Device-side accumulation between log steps (no host transfer)."""
    if acc is None:
        return jax.tree_util.tree_map(lambda x: x.astype(jnp.float32), dict(metrics, count=jnp.ones(())))
    return jax.tree_util.tree_map(lambda a, m: a + m, acc, dict(metrics, count=jnp.ones(())))

