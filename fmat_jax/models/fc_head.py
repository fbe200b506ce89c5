"""The fully connected F head: its layers, their start, and the reconstruction layer to pixels."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from fmat_jax import geometry
from fmat_jax.models.coords import normalization_matrix

__all__ = [
    "FCHead",
    "FC_INIT_PARAMS",
    "FC_INIT_PARAMS_BY_PARAMETRIZATION",
    "FC_INIT_MAX_COEFFICIENT",
    "check_fc_parametrization",
    "fc_init_params",
    "fc_head_to_pixels",
]


# The fc heads start near F_n = [t]ₓ with t = (0, 0, 1) (forward motion, epipoles at the image
# centres) in [-1, 1] coordinates: columns f1 = (0, 1, 0), f2 = (−1, 0, 0), f3 = 0·f1 + 0·f2.
FC_INIT_PARAMS = (0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0)

# The start of every parametrization of geometry.reconstruct_fc with an untrained head: F_n = [e_k]ₓ
# with k the axis whose epipole makes α = β = 0 (the forward-motion F above for "paper",
# "transposed" and "svd"; sideways motion along x for "pivot1", along y for "pivot2").
FC_INIT_PARAMS_BY_PARAMETRIZATION = {
    "paper": FC_INIT_PARAMS,
    "transposed": (0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0),
    "pivot1": (0.0, 0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0),
    "pivot2": (0.0, 0.0, -1.0, 1.0, 0.0, 0.0, 0.0, 0.0),
    "svd": (0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0),
}

# |α|, |β| above which fc_init_params refuses an F (float32 cannot carry the cancellation it needs)
FC_INIT_MAX_COEFFICIENT = 1e4


def check_fc_parametrization(parametrization: str, field: str = "model.fc_parametrization") -> None:
    """``ValueError`` naming ``field`` unless ``parametrization`` is a key of ``geometry.FC_PARAMETRIZATIONS``."""
    if parametrization not in geometry.FC_PARAMETRIZATIONS:
        raise ValueError(f"{field}: expected one of {sorted(geometry.FC_PARAMETRIZATIONS)}, got {parametrization!r}")


def fc_init_params(F: Sequence[float], parametrization: str, width: int, height: int) -> tuple[float, ...]:
    """The head outputs (last-layer bias) whose F in model-input pixels is ``F`` (up to scale).

    ``F_n = T⁻ᵀ F T⁻¹`` in the heads' [-1, 1] coordinates
    (:func:`~fmat_jax.models.coords.normalization_matrix`), then
    ``geometry.fc_params_from_fundamental(F_n, parametrization)`` (rank-2 part of ``F``), so that
    :func:`fc_head_to_pixels` of the result is ``enforce_rank2(F) / max|·|`` with ``F``'s sign.
    Evaluated eagerly (also inside a trace): the result is a constant of the model.

    Args:
      F: 9 numbers, row-major, ``x2ᵀ F x1 = 0`` in model-input pixels (e.g. the training set's
        prior, ``evaluation.compute_prior(...).at(size, size)`` for ``size = (W, H)``).
      parametrization: a key of ``geometry.FC_PARAMETRIZATIONS``.
      width, height: model input size.
    Returns:
      ``FC_PARAMETRIZATIONS[parametrization]`` floats.
    Raises:
      ValueError: ``F`` is not 9 finite numbers, is zero, or the parametrization cannot express it
        with ``|α|, |β| <=`` :data:`FC_INIT_MAX_COEFFICIENT` (its epipole is at or near infinity
        along the pivot: e.g. a rectified-stereo F with ``"paper"``; ``"pivot1"`` or ``"svd"`` can).
    """
    check_fc_parametrization(parametrization)
    Fa = np.asarray(F, np.float64).reshape(-1)
    if Fa.shape != (9,) or not np.all(np.isfinite(Fa)) or not np.any(Fa != 0):
        raise ValueError(f"model.fc_init_F: expected 9 finite numbers, not all zero (row-major F), got {tuple(F)!r}")
    with jax.ensure_compile_time_eval():
        Ti = np.linalg.inv(np.asarray(normalization_matrix(width, height), np.float64))
        Fn = Ti.T @ Fa.reshape(3, 3) @ Ti
        Fn = Fn / np.abs(Fn).max()
        p = np.asarray(geometry.fc_params_from_fundamental(jnp.asarray(Fn, jnp.float32), parametrization), np.float64)
    if parametrization != "svd":
        coef = np.abs(p[6:8])
        if not np.all(np.isfinite(coef)) or coef.max() > FC_INIT_MAX_COEFFICIENT:
            raise ValueError(
                f"model.fc_init_F: the {parametrization!r} reconstruction layer cannot start at this F: it needs "
                f"|alpha|, |beta| = {tuple(float(c) for c in coef)} (the epipole in [-1, 1] coordinates), above "
                f"{FC_INIT_MAX_COEFFICIENT:g}; use model.fc_parametrization = 'svd' (any rank-2 F) or the pivot "
                f"of the largest entry of F's null vector ('pivot1' for sideways motion)"
            )
    return tuple(float(v) for v in p)


class FCHead(nn.Module):
    """Fully connected layers to the parameters of the reconstruction layer (``[f1, f2, α, β]`` for the paper's).

    ``Dense(hidden[0]) → ReLU → … → Dense(P)`` with ``P = geometry.FC_PARAMETRIZATIONS[parametrization]``;
    the last layer has small weights (std ``1e-3``) and the bias ``init_params`` (None:
    :data:`FC_INIT_PARAMS_BY_PARAMETRIZATION`, for the paper's layer :data:`FC_INIT_PARAMS`), so
    training starts from a finite rank-2 F; the output for a zero input is exactly the bias.

    Call with ``x: (B, K)``; returns ``(B, P)``.
    """

    hidden: Sequence[int] = (512, 256)
    parametrization: str = "paper"
    init_params: Sequence[float] | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        check_fc_parametrization(self.parametrization)
        n_out = geometry.FC_PARAMETRIZATIONS[self.parametrization]
        init = FC_INIT_PARAMS_BY_PARAMETRIZATION[self.parametrization] if self.init_params is None else self.init_params
        if len(init) != n_out:
            raise ValueError(
                f"FCHead.init_params: expected {n_out} numbers for parametrization "
                f"{self.parametrization!r}, got {len(init)}"
            )
        for i, c in enumerate(self.hidden):
            x = nn.relu(nn.Dense(c, name=f"dense{i}")(x))
        bias = jnp.asarray(init, jnp.float32)
        return nn.Dense(
            n_out,
            kernel_init=nn.initializers.normal(1e-3),
            bias_init=lambda *_: bias,
            name="params_out",
        )(x)


def fc_head_to_pixels(params: jax.Array, width: int, height: int, parametrization: str = "paper") -> jax.Array:
    """Reconstruction layer, de-normalization and max-abs normalization of the fc heads.

    ``F_n = geometry.reconstruct_fc(params, parametrization)`` in [-1, 1] coordinates (the
    paper's ``[f1, f2, α f1 + β f2]`` by default), ``F = Tᵀ F_n T`` (both images have the
    model-input size, so ``T1 = T2 = T``), ``F / max|F|``.

    Args:
      params: ``(B, P)``, ``P = geometry.FC_PARAMETRIZATIONS[parametrization]``.
      parametrization: a key of ``geometry.FC_PARAMETRIZATIONS`` (static).
    Returns:
      ``(B, 3, 3)`` F in model-input pixels.
    """
    T = normalization_matrix(width, height)
    Fn = jax.vmap(lambda p: geometry.reconstruct_fc(p, parametrization))(params)
    F = jnp.einsum("ji,bjk,kl->bil", T, Fn, T)
    return jax.vmap(geometry.normalize_maxabs)(F)
