"""The train state and its steps: mesh, optimizer, ``{"params", "opt_state", "step"}``, the train
and eval step functions (the caller jits them), and parameters started from another run.

The state is a plain pytree (big_vision style) updated with ``tx.update`` and
``optax.apply_updates``; ``train.trainable`` names the top-level parameter modules that train
(the others get a zero update and no backward pass). :mod:`fmat_jax.train_lib` runs the loop.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from jax.sharding import Mesh

from fmat_jax import metrics as M
from fmat_jax.losses import batch_loss
from fmat_jax.models import init_params

__all__ = [
    "EVAL_TERMS",
    "make_mesh",
    "make_optimizer",
    "model_inputs",
    "num_query",
    "create_train_state",
    "init_params_from",
    "trainable_modules",
    "make_train_step",
    "make_eval_step",
]

Batch = Mapping[str, Any]

# the per-pair metrics of make_eval_step (metrics.aggregate reduces them into the val/ names)
EVAL_TERMS = ("M_EC", "M_ED", "M_EA", "n_inliers", "n_points", "NSGD")


def make_mesh(devices: list[Any] | None = None) -> Mesh:
    """A 1-D ``("data",)`` mesh over all (global) devices."""
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), ("data",))


def make_optimizer(optim: ml_collections.ConfigDict, num_steps: int,
                   trainable: Sequence[str] = ()) -> optax.GradientTransformation:
    """AdamW with linear warmup + cosine decay and global-norm clipping; non-finite updates skipped.

    ``trainable``: top-level parameter modules that train (``train.trainable``); the others get a
    zero update (no step, no weight decay). Empty: all of them.
    """
    warmup = int(min(optim.warmup_steps, max(num_steps - 1, 0)))
    schedule = optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=optim.learning_rate,
        warmup_steps=warmup,
        decay_steps=max(num_steps, warmup + 1),
        end_value=optim.learning_rate * optim.end_lr_fraction,
    )
    tx = optax.chain(
        optax.clip_by_global_norm(optim.clip_norm),
        optax.adamw(schedule, weight_decay=optim.weight_decay),
    )
    if trainable:
        keep = frozenset(trainable)
        tx = optax.multi_transform(
            {"train": tx, "frozen": optax.set_to_zero()},
            lambda params: {k: jax.tree.map(lambda _, k=k: "train" if k in keep else "frozen", v)
                            for k, v in params.items()},
        )
    # a step whose gradient is not finite is skipped (its loss still stops the run if non-finite)
    return optax.apply_if_finite(tx, max_consecutive_errors=1_000_000)


def model_inputs(batch: Batch, model_name: str, train: bool) -> dict[str, Any]:
    """The keys of a batch that the model reads (dense queries only for E2E during training)."""
    out = {"image1": batch["image1"], "image2": batch["image2"]}
    if model_name == "sift_pointcn":
        out.update(sift1=batch["sift1"], sift2=batch["sift2"], sift_mask=batch["sift_mask"])
    if model_name == "e2e" and train and "query1" in batch and batch["query1"].shape[1] > 0:
        out["query1"] = batch["query1"]
    return out


def num_query(config: ml_collections.ConfigDict) -> int:
    """The number of dense queries a training batch carries (``data.num_query`` for E2E, else 0)."""
    return int(config.data.num_query) if config.model.name == "e2e" else 0


def create_train_state(config: ml_collections.ConfigDict, model: Any,
                       tx: optax.GradientTransformation) -> dict[str, Any]:
    """``{"params", "opt_state", "step"}`` initialized from ``config.seed``."""
    params = init_params(
        model,
        jax.random.PRNGKey(config.seed),
        tuple(config.data.image_size),
        num_sift=int(config.data.num_sift),
        num_queries=num_query(config) or None,
    )
    return {"params": params, "opt_state": tx.init(params), "step": jnp.zeros((), jnp.int32)}


def init_params_from(path: str | os.PathLike, like: Any, fresh: Sequence[str] = ()) -> Any:
    """The parameters of the run at ``path`` (best if kept, else latest), checked against ``like``.

    ``path`` may also name a shipped model (``fmat_jax.pretrained.names()``, e.g. ``"quickstart"``).

    For fine-tuning (``train.init_from``): e.g. a size-free E2E-w8pt trained at 128x416, continued
    at 256x832. The optimizer state starts fresh.

    ``fresh``: top-level modules that may be missing from the run at ``path`` (the trainable ones,
    ``train.trainable``): those keep their value in ``like`` (staged training: e.g. an fc head on
    the matcher and PointCN of a w8pt run, whose head has no parameters). Every other module
    must be there with the same shapes; a module the run has and this model does not is refused.

    Raises:
      FileNotFoundError / ValueError: no checkpoint at ``path``, or parameters of another model
        (the first differing paths and shapes are named).
    """
    from fmat_jax import pretrained
    from fmat_jax.checkpoint import restore_for_inference
    from fmat_jax.models import param_shape_differences

    if isinstance(path, str) and pretrained.is_name(path):
        path = pretrained.path(path)  # a shipped model (ValueError listing them if unknown)
    params, _ = restore_for_inference(path)
    params = dict(params)
    for k in fresh:
        if k in like and k not in params:
            params[k] = like[k]
    diff = param_shape_differences(like, params)
    if diff:
        raise ValueError(f"train.init_from={path}: its parameters do not fit this config's model; first "
                         f"differences (path, shape): {diff}")
    return jax.tree.map(lambda new, old: np.asarray(new, dtype=old.dtype), params, like)


def trainable_modules(config: ml_collections.ConfigDict) -> tuple[str, ...]:
    """``train.trainable`` as a tuple of top-level parameter module names (``()``: all train)."""
    return tuple(str(v) for v in (config.train.get("trainable") or ()))


def make_train_step(model: Any, tx: optax.GradientTransformation, config: ml_collections.ConfigDict) -> Callable:
    """``train_step(state, batch) -> (state, terms)``: one optimizer step on the batch mean loss.

    With ``train.trainable`` set, the gradient is taken with respect to those modules only (the
    frozen ones enter the loss as constants, so their backward pass is not computed) and is zero
    for the others; ``tx`` (:func:`make_optimizer` with the same list) leaves them unchanged.
    """
    loss_cfg = dict(config.loss)
    num_steps = int(config.train.num_steps)
    name = config.model.name
    keep = frozenset(trainable_modules(config))

    def train_step(state, batch):
        progress = state["step"].astype(jnp.float32) / max(num_steps, 1)
        params_all = state["params"]
        frozen = {k: jax.lax.stop_gradient(v) for k, v in params_all.items() if keep and k not in keep}

        def loss_fn(train_params):
            out = model.apply({"params": {**frozen, **train_params}}, model_inputs(batch, name, train=True))
            return batch_loss(out, batch, loss_cfg, progress)

        train_params = {k: v for k, v in params_all.items() if k not in frozen}
        (loss, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(train_params)
        grads = {k: (grads[k] if k in grads else jax.tree.map(jnp.zeros_like, v)) for k, v in params_all.items()}
        updates, opt_state = tx.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(params)]))
        terms = dict(terms, grad_norm=optax.tree.norm(grads), params_finite=finite.astype(jnp.float32))
        return {"params": params, "opt_state": opt_state, "step": state["step"] + 1}, terms

    return train_step


def make_eval_step(model: Any, config: ml_collections.ConfigDict) -> Callable:
    """``eval_step(params, batch) -> per-pair metrics`` at the model's input resolution."""
    H, W = (int(v) for v in config.data.image_size)
    size = jnp.array([W, H], jnp.float32)
    name = config.model.name

    def per_pair(F, ex, key):
        p1, p2, mask = ex["points1"], ex["points2"], ex["points_mask"]
        angle, n_in = M.inlier_epipolar_angle(F, ex["F"], p1, p2, mask)
        return {
            "M_EC": M.epipolar_constraint(F, p1, p2, mask),
            "M_ED": M.symmetric_epipolar_distance(F, p1, p2, mask),
            "M_EA": angle,
            "n_inliers": n_in,
            "n_points": jnp.sum(mask),
            "NSGD": M.nsgd(ex["F"], F, size, size, key),
        }

    def eval_step(params, batch):
        out = model.apply({"params": params}, model_inputs(batch, name, train=False))
        keys = jax.random.split(jax.random.PRNGKey(0), out["F"].shape[0])
        ex = {k: batch[k] for k in ("F", "points1", "points2", "points_mask")}
        return jax.vmap(per_pair)(out["F"], ex, keys)

    return eval_step
