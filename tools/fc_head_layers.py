"""The fc heads' reconstruction layers of ``tools/paper_head_expressiveness.py`` in NumPy: the column
/ row layers (``Layer``: exact coefficients, the bounded closest output, the fit refined on a pair's
points), the svd layer through ``fmat_jax.geometry``, and a set's prior F with its pivot."""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import numpy as np
import scipy.linalg
import scipy.optimize

from fmat_jax.data.npgeom import (
    enforce_rank2_np,
    normalize_maxabs_np,
)
from tools.fc_head_sets import MAX_POINTS, Pair, head_F, to_unit


@dataclasses.dataclass(frozen=True)
class Layer:
    """A column/row layer: column (row) ``pivot`` (0-based) depends on the other two."""

    name: str
    pivot: int
    transpose: bool

    @property
    def free(self) -> tuple[int, int]:
        i, j = (k for k in range(3) if k != self.pivot)
        return i, j

    def coef(self, Fn: np.ndarray) -> float:
        """``max(|α|, |β|)`` of the exact representation of ``F_n`` (inf if it has none)."""
        U, _, Vt = np.linalg.svd(Fn)
        n = U[:, 2] if self.transpose else Vt[2]
        i, j = self.free
        return float(max(abs(n[i]), abs(n[j])) / abs(n[self.pivot])) if n[self.pivot] != 0 else float("inf")

    def best_m(self, Fn: np.ndarray, bound: float) -> tuple[float, np.ndarray]:
        """``(residual, m)``: the ``m`` (``m_pivot = −1``, ``|m_i|, |m_j| <= bound``) minimizing ``|F_n m̂|``."""
        A = Fn.T if self.transpose else Fn
        G = A.T @ A
        _, sv, Vt = np.linalg.svd(A)
        v = Vt[2]
        i, j = self.free
        k = self.pivot

        def res(m):
            return float(np.linalg.norm(A @ m) / np.linalg.norm(m))

        if not np.isfinite(bound):  # the closure: the smallest singular value (attained when v_k != 0)
            m = -v / v[k] if abs(v[k]) > 1e-300 else v
            return float(sv[2]), m
        if abs(v[k]) > 1e-300 and max(abs(v[i]), abs(v[j])) / abs(v[k]) <= bound:
            m = -v / v[k]
            return res(m), m
        best = (np.inf, None)
        for fixed, other in ((i, j), (j, i)):
            for val in (-bound, bound):
                p = np.zeros(3)
                p[fixed], p[k] = val, -1.0
                q = np.zeros(3)
                q[other] = 1.0
                M = np.stack([p, q], axis=1)
                ts = [-bound, bound]
                _, X = scipy.linalg.eigh(M.T @ G @ M, M.T @ M)
                ts += [x[1] / x[0] for x in X.T if abs(x[0]) > 1e-300 and abs(x[1] / x[0]) <= bound]
                for t in ts:
                    m = p + t * q
                    r = res(m)
                    if r < best[0]:
                        best = (r, m)
        return best

    def fit(self, Fn: np.ndarray, m: np.ndarray) -> np.ndarray:
        """The closest matrix to ``F_n`` with null vector ``m`` (right, or left with ``transpose``)."""
        u = m / np.linalg.norm(m)
        P = np.eye(3) - np.outer(u, u)
        return P @ Fn if self.transpose else Fn @ P

    def params_of(self, Fm: np.ndarray, m: np.ndarray) -> np.ndarray:
        A = Fm.T if self.transpose else Fm
        i, j = self.free
        return np.concatenate([A[:, i], A[:, j], [m[i], m[j]]])

    def build(self, p: np.ndarray) -> np.ndarray:
        cols = [None, None, None]
        i, j = self.free
        cols[i], cols[j] = p[0:3], p[3:6]
        cols[self.pivot] = p[6] * p[0:3] + p[7] * p[3:6]
        return np.stack(cols, axis=0 if self.transpose else 1)


LAYERS = {
    "paper": Layer("paper", 2, False),
    "transposed": Layer("transposed", 2, True),
    "pivot1": Layer("pivot1", 0, False),
    "pivot2": Layer("pivot2", 1, False),
}


def algebraic_fit(pair: Pair, layer: Layer, m: np.ndarray) -> np.ndarray:
    """The F_n with null vector ``m`` (right; left with ``transpose``) minimizing the algebraic error on the points."""
    x1 = np.c_[pair.pts1, np.ones(len(pair.pts1))] @ to_unit(pair.size1).T
    x2 = np.c_[pair.pts2, np.ones(len(pair.pts2))] @ to_unit(pair.size2).T
    A = np.linalg.svd(m[None, :])[2][1:]  # (2, 3): orthonormal rows spanning m's complement
    if layer.transpose:  # F = Aᵀ Y, residual (A x2)ᵀ Y x1
        Z = np.einsum("ni,nj->nij", x2 @ A.T, x1).reshape(len(x1), 6)
        return A.T @ np.linalg.svd(Z)[2][-1].reshape(2, 3)
    Z = np.einsum("ni,nj->nij", x2, x1 @ A.T).reshape(len(x1), 6)  # F = X A, residual x2ᵀ X (A x1)
    return np.linalg.svd(Z)[2][-1].reshape(3, 2) @ A


@functools.cache
def _residual_fns(pivot: int, transpose: bool):
    """Jitted ``(residuals, jacobian)`` of the per-point symmetric epipolar distance of a layer's F (float64)."""
    import jax
    import jax.numpy as jnp

    from fmat_jax import geometry

    def resid(x, T1, T2, p1, p2, mask):
        F = T2.T @ geometry.reconstruct_rank2_pivoted(x, pivot, transpose) @ T1
        h1 = jnp.concatenate([p1, jnp.ones_like(p1[:, :1])], axis=1)
        h2 = jnp.concatenate([p2, jnp.ones_like(p2[:, :1])], axis=1)
        l2, l1 = h1 @ F.T, h2 @ F
        r = jnp.sum(h2 * l2, axis=1)
        d = r**2 * (1.0 / (l2[:, 0] ** 2 + l2[:, 1] ** 2 + 1e-300) + 1.0 / (l1[:, 0] ** 2 + l1[:, 1] ** 2 + 1e-300))
        return mask * jnp.sqrt(d + 1e-30)

    return jax.jit(resid), jax.jit(jax.jacfwd(resid))


def refine_med(pair: Pair, layer: Layer, Fn: np.ndarray, m: np.ndarray, bound: float) -> np.ndarray:
    """The best F_n of the layer with ``|α|, |β| <= bound`` for the M_ED on the points.

    Bounded least squares on the symmetric epipolar distances, started from the best (lowest M_ED)
    of the Frobenius fit and the algebraic fits at its ``m`` and at the true null vector clipped
    radially into the box; returned max-abs normalized.
    """
    i, j, k = *layer.free, layer.pivot
    U, _, Vt = np.linalg.svd(Fn)
    v = U[:, 2] if layer.transpose else Vt[2]
    ms = [m]
    if abs(v[k]) > 1e-300:
        e = -v / v[k]
        ms.append(e if max(abs(e[i]), abs(e[j])) <= bound else
                  np.r_[e[:k], 0.0, e[k + 1:]] * bound / max(abs(e[i]), abs(e[j])) + np.eye(3)[k] * -1.0)
    else:  # epipole at infinity: the radial direction of v at the box's boundary
        e = v * bound / max(abs(v[i]), abs(v[j]))
        e[k] = -1.0
        ms.append(e)
    starts = [layer.params_of(layer.fit(Fn, m), m)] + [layer.params_of(algebraic_fit(pair, layer, mm), mm) for mm in ms]
    lo = np.r_[np.full(6, -np.inf), -bound, -bound]
    hi = -lo
    res_fn, jac_fn = _residual_fns(layer.pivot, layer.transpose)
    n = len(pair.pts1)
    pad = MAX_POINTS - n
    args = (to_unit(pair.size1), to_unit(pair.size2), np.pad(pair.pts1, ((0, pad), (0, 0))),
            np.pad(pair.pts2, ((0, pad), (0, 0))), np.r_[np.ones(n), np.zeros(pad)])

    def resid(x):
        return np.asarray(res_fn(x, *args))

    def jac(x):
        return np.asarray(jac_fn(x, *args))

    def cost(x):
        c = float(np.sum(resid(x) ** 2))
        return c if np.isfinite(c) else np.inf

    starts = [np.r_[x[:6] / np.abs(x[:6]).max(), np.clip(x[6:8], -bound, bound)] for x in starts]
    x = min(starts, key=cost)
    try:
        sol = scipy.optimize.least_squares(resid, x, jac=jac, bounds=(lo, hi), x_scale="jac", max_nfev=100).x
        x = sol if cost(sol) < cost(x) else x
    except (ValueError, np.linalg.LinAlgError):
        pass
    return normalize_maxabs_np(layer.build(x))


@functools.cache
def _svd_layer():
    import jax

    from fmat_jax import geometry

    return jax.jit(lambda F: geometry.reconstruct_fc(geometry.fc_params_from_fundamental(F, "svd"), "svd"))


def svd_fit(Fn: np.ndarray) -> np.ndarray:
    """The closest F of the ``svd`` layer, through ``geometry.fc_params_from_fundamental`` and ``reconstruct_fc``."""
    M = np.asarray(_svd_layer()(Fn), np.float64)
    return M * np.sum(M * Fn) / np.sum(M * M)


def prior_head_F(pairs: Sequence[Pair]) -> np.ndarray:
    """Sign-aligned mean of the pairs' max-abs normalized ``F_n``, projected to rank 2, max-abs normalized."""
    Fs = np.stack([head_F(p) for p in pairs])
    ref = Fs[0]
    for _ in range(2):
        signs = np.where(np.einsum("kij,ij->k", Fs, ref) < 0, -1.0, 1.0)
        ref = np.mean(signs[:, None, None] * Fs, axis=0)
    return normalize_maxabs_np(enforce_rank2_np(ref))


def prior_pivot(prior_n: np.ndarray) -> int:
    """The column of the largest entry of the prior's right null vector (0-based)."""
    return int(np.argmax(np.abs(np.linalg.svd(prior_n)[2][2])))


def pivot_layer(k: int) -> Layer:
    return LAYERS["paper"] if k == 2 else LAYERS[f"pivot{k + 1}"]
