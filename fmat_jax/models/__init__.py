"""Flax Linen networks: E2E (fc / weighted 8-point head), DeepF, SIFT + PointCN.

Every model is called as ``model.apply({"params": params}, inputs)`` with ``inputs`` the batch
dict of ``docs/ARCHITECTURE.md`` (``image1``, ``image2`` ``(B, H, W)`` in [0, 1]; optional
``query1`` ``(B, Q, 2)`` for E2E; ``sift1``, ``sift2``, ``sift_mask`` for ``sift_pointcn``) and
returns a dict with at least ``F`` ``(B, 3, 3)``: the estimate in model-input pixels
(``x2ᵀ F x1 = 0``), max-abs normalized. There are no mutable collections (no BatchNorm): the
pairs of a batch never influence each other.

Usage::

    cfg = default_model_config("e2e")          # ml_collections.ConfigDict, one comment per field
    cfg.head = "fc"
    model = build_model(cfg)
    params = init_params(model, jax.random.key(0), image_size=(128, 416))
    out = model.apply({"params": params}, batch)
"""

from __future__ import annotations

from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections

from fmat_jax.models import deepf, e2e, sift_pointcn
from fmat_jax.models.deepf import DeepF
from fmat_jax.models.e2e import E2E
from fmat_jax.models.sift_pointcn import SiftPointCN

__all__ = [
    "MODELS",
    "E2E",
    "DeepF",
    "SiftPointCN",
    "build_model",
    "default_model_config",
    "tiny_model_config",
    "init_params",
    "param_shape_differences",
    "dummy_inputs",
]

# name -> (module class, default-config function)
MODELS: dict[str, tuple[type[nn.Module], Callable[[], ml_collections.ConfigDict]]] = {
    "e2e": (E2E, e2e.default_config),
    "deepf": (DeepF, deepf.default_config),
    "sift_pointcn": (SiftPointCN, sift_pointcn.default_config),
}

# field overrides of the "tiny" setting used by the tests (image size about (32, 96))
_TINY = {
    "e2e": dict(
        encoder_channels=(8, 16, 16), descriptor_dim=16, pointcn_channels=32, pointcn_blocks=2,
        fc_hidden=(32, 16), reweight_iters=0,
    ),
    "deepf": dict(encoder_channels=(8, 16, 16), post_channels=(16, 16), fc_hidden=(32,)),
    "sift_pointcn": dict(pointcn_channels=32, pointcn_blocks=2, reweight_iters=0),
}


def _check_name(name: str) -> None:
    if name not in MODELS:
        raise ValueError(f"model.name: unknown model {name!r}; expected one of {sorted(MODELS)}")


def default_model_config(name: str) -> ml_collections.ConfigDict:
    """All architecture fields of model ``name`` with their defaults (and ``name`` itself).

    Raises:
      ValueError: ``name`` is not one of :data:`MODELS`.
    """
    _check_name(name)
    return MODELS[name][1]()


def tiny_model_config(name: str, **overrides) -> ml_collections.ConfigDict:
    """:func:`default_model_config` shrunk for fast tests at about (32, 96).

    Channels 8–32, 2 PointCN blocks of 32 and no reweighting rounds (they dominate the compile
    time; ``w8pt_head.weighted_eight_point_head`` is tested with them); ``overrides`` are set last.
    """
    cfg = default_model_config(name)
    cfg.update(_TINY[name])
    cfg.update(overrides)
    return cfg


def build_model(model_cfg: ml_collections.ConfigDict) -> nn.Module:
    """The Linen module described by ``model_cfg`` (``name`` plus architecture fields).

    Fields missing from ``model_cfg`` take their defaults; a field the model does not have is an
    error (so a typo is never silently ignored).

    Raises:
      ValueError: unknown ``name`` or unknown fields.
    """
    if "name" not in model_cfg:
        raise ValueError(f"model config: missing field 'name'; expected one of {sorted(MODELS)}")
    name = model_cfg["name"]
    _check_name(name)
    cls, defaults_fn = MODELS[name]
    defaults = defaults_fn()
    unknown = sorted(set(model_cfg.keys()) - set(defaults.keys()))
    if unknown:
        raise ValueError(
            f"model config for {name!r}: unknown fields {unknown}; expected a subset of {sorted(defaults.keys())}"
        )
    kwargs = {}
    for key in defaults.keys():
        if key == "name":
            continue
        value = model_cfg[key] if key in model_cfg else defaults[key]
        kwargs[key] = tuple(value) if isinstance(value, list | tuple) else value
    return cls(**kwargs)


def dummy_inputs(
    model: nn.Module,
    image_size: tuple[int, int],
    batch: int = 1,
    *,
    num_sift: int = 512,
    num_queries: int | None = None,
) -> dict[str, jax.Array]:
    """An all-zero batch of the shapes ``model`` expects (for initialization and tracing).

    Args:
      model: a module from :func:`build_model`.
      image_size: ``(H, W)`` of the model input.
      batch: ``B``.
      num_sift: ``M`` of ``sift1``/``sift2``/``sift_mask`` (``sift_pointcn`` only).
      num_queries: ``Q`` of a ``query1`` (E2E only; None: no ``query1``, the grid is used).
    """
    h, w = image_size
    inputs = {
        "image1": jnp.zeros((batch, h, w), jnp.float32),
        "image2": jnp.zeros((batch, h, w), jnp.float32),
    }
    if isinstance(model, SiftPointCN):
        inputs["sift1"] = jnp.zeros((batch, num_sift, 2), jnp.float32)
        inputs["sift2"] = jnp.zeros((batch, num_sift, 2), jnp.float32)
        inputs["sift_mask"] = jnp.zeros((batch, num_sift), jnp.float32)
    if isinstance(model, E2E) and num_queries is not None:
        inputs["query1"] = jnp.zeros((batch, num_queries, 2), jnp.float32)
    return inputs


def init_params(
    model: nn.Module,
    rng: jax.Array,
    image_size: tuple[int, int],
    batch: int = 1,
    *,
    num_sift: int = 512,
    num_queries: int | None = None,
    compiler_options: dict | None = None,
) -> dict:
    """Initialize ``model`` for inputs of ``image_size = (H, W)``; returns the ``params`` pytree.

    The parameter shapes depend on the image size only through the flattening layers (E2E's
    fc head, DeepF), and never on ``batch``, ``num_sift`` or ``num_queries``.

    Args:
      compiler_options: passed to ``jax.jit`` (tests use
        ``{"xla_backend_optimization_level": 0}``, which halves the CPU compile time).
    """
    inputs = dummy_inputs(model, image_size, batch, num_sift=num_sift, num_queries=num_queries)
    variables = jax.jit(model.init, compiler_options=compiler_options)(rng, inputs)
    extra = sorted(set(variables) - {"params"})
    if extra:
        raise ValueError(f"model {type(model).__name__}: unexpected variable collections {extra}")
    return variables["params"]


def param_shape_differences(expected, got, limit: int = 6) -> list[tuple[str, tuple[int, ...]]]:
    """The first ``limit`` (path, shape) entries in one parameter tree and not the other; [] if they fit.

    ``expected`` / ``got``: pytrees of arrays or ``ShapeDtypeStruct`` (anything with a shape).
    """
    def shapes(tree):
        return {jax.tree_util.keystr(k): tuple(jnp.shape(v)) for k, v in jax.tree_util.tree_flatten_with_path(tree)[0]}

    a, b = shapes(expected), shapes(got)
    return [] if a == b else sorted(set(a.items()) ^ set(b.items()))[:limit]
