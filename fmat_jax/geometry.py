# Over 500 lines only through its docstrings: one cohesive set of pure jnp two-view functions.
"""Two-view geometry in pure ``jax.numpy``: one example per call, ``jax.vmap`` for batches.

Conventions (see ``docs/ARCHITECTURE.md``):

* ``x2ᵀ F x1 = 0`` with ``x1``, ``x2`` homogeneous pixel coordinates of images 1 and 2;
  ``F`` maps a point of image 1 to its epipolar line ``l2 = F x1`` in image 2.
* Relative pose ``X_cam2 = R X_cam1 + t``; ``F = K2⁻ᵀ [t]ₓ R K1⁻¹`` (Hartley & Zisserman,
  2nd ed., eq. 9.12 with ``P1 = K1 [I | 0]``, ``P2 = K2 [R | t]``).
* Points are ``(N, 2)`` arrays of ``(x, y)``; sizes are ``(width, height)``.

Every function checks the shapes of its arguments when it is traced and raises a
``ValueError`` that names the argument, so a wrong shape never broadcasts silently.
All functions are differentiable; the eigen-decompositions use a custom JVP whose
eigen-gaps are clamped, so gradients stay finite for degenerate input (zero weights,
fewer than eight correspondences, collinear or repeated points, repeated eigenvalues).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp

__all__ = [
    "skew",
    "to_homogeneous",
    "point_line_distance",
    "transform_points",
    "fundamental_from_pose",
    "fundamental_from_projections",
    "normalize_maxabs",
    "normalize_frobenius",
    "align_sign",
    "reconstruct_rank2",
    "FC_PARAMETRIZATIONS",
    "reconstruct_rank2_pivoted",
    "orthonormal_pair_from_6d",
    "rank2_from_svd_params",
    "reconstruct_fc",
    "fc_params_from_fundamental",
    "smallest_eigenvector",
    "enforce_rank2",
    "hartley_normalize",
    "weighted_eight_point",
    "sampson_residual",
    "consensus_eight_point",
    "epipolar_lines",
    "resize_matrix",
    "rescale_fundamental",
    "unit_square_map",
    "essential_from_fundamental",
    "singular_value_ratio",
]

_TINY = 1e-12


def _check_shape(x: jax.Array, shape: Sequence[int | None], name: str) -> jax.Array:
    """Return ``x`` as an array, raising ``ValueError`` unless its shape matches ``shape``.

    ``None`` in ``shape`` matches any length on that axis.
    """
    x = jnp.asarray(x)
    ok = x.ndim == len(shape) and all(s is None or s == d for s, d in zip(shape, x.shape))
    if not ok:
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {tuple(x.shape)}")
    return x


def _check_same_length(a: jax.Array, b: jax.Array, name_a: str, name_b: str) -> None:
    if a.shape[0] != b.shape[0]:
        raise ValueError(
            f"{name_a} and {name_b} must have the same number of points, got "
            f"{a.shape[0]} and {b.shape[0]}"
        )


def _float(x: jax.Array) -> jax.Array:
    """Promote integer input to the default float dtype; keep float32/float64 as given."""
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))


def skew(v: jax.Array) -> jax.Array:
    """Cross-product matrix ``[v]ₓ`` with ``[v]ₓ u = v × u`` (H&Z A4.5).

    Args:
      v: ``(3,)``.
    Returns:
      ``(3, 3)`` skew-symmetric matrix.
    """
    v = _float(_check_shape(v, (3,), "v"))
    z = jnp.zeros((), v.dtype)
    return jnp.array(
        [[z, -v[2], v[1]], [v[2], z, -v[0]], [-v[1], v[0], z]], dtype=v.dtype
    )


def to_homogeneous(pts: jax.Array) -> jax.Array:
    """``(N, 2)`` points to ``(N, 3)`` homogeneous points ``(x, y, 1)``."""
    pts = _float(_check_shape(pts, (None, 2), "pts"))
    return jnp.concatenate([pts, jnp.ones_like(pts[:, :1])], axis=1)


def transform_points(T: jax.Array, pts: jax.Array) -> jax.Array:
    """Apply a ``(3, 3)`` projective map to ``(N, 2)`` points (dehomogenized, safe for w≈0)."""
    T = _float(_check_shape(T, (3, 3), "T"))
    h = to_homogeneous(pts) @ T.T
    w = h[:, 2:]
    w = jnp.where(jnp.abs(w) < _TINY, jnp.where(w < 0, -_TINY, _TINY), w)
    return h[:, :2] / w


def fundamental_from_pose(K1: jax.Array, K2: jax.Array, R: jax.Array, t: jax.Array) -> jax.Array:
    """Fundamental matrix of a calibrated pair, ``F = K2⁻ᵀ [t]ₓ R K1⁻¹`` (H&Z eq. 9.12).

    Args:
      K1, K2: ``(3, 3)`` intrinsics of cameras 1 and 2.
      R: ``(3, 3)`` rotation and t: ``(3,)`` translation with ``X_cam2 = R X_cam1 + t``.
    Returns:
      ``(3, 3)`` F (not normalized) with ``x2ᵀ F x1 = 0``.
    """
    K1 = _float(_check_shape(K1, (3, 3), "K1"))
    K2 = _float(_check_shape(K2, (3, 3), "K2"))
    R = _float(_check_shape(R, (3, 3), "R"))
    t = _float(_check_shape(t, (3,), "t"))
    E = skew(t) @ R
    return jnp.linalg.inv(K2).T @ E @ jnp.linalg.inv(K1)


def fundamental_from_projections(P1: jax.Array, P2: jax.Array) -> jax.Array:
    """Fundamental matrix of two ``3×4`` cameras (H&Z 17.1, the bilinear-determinant form).

    ``F[i, j] = (-1)^(i+j) det([~P1_j; ~P2_i])`` where ``~P_k`` is ``P`` without row ``k``;
    equal (up to scale) to ``[e2]ₓ P2 P1⁺`` with ``e2 = P2 C1`` (H&Z eq. 9.1), and well
    defined and differentiable everywhere.

    Args:
      P1, P2: ``(3, 4)`` projection matrices.
    Returns:
      ``(3, 3)`` F (not normalized) with ``x2ᵀ F x1 = 0``.
    """
    P1 = _float(_check_shape(P1, (3, 4), "P1"))
    P2 = _float(_check_shape(P2, (3, 4), "P2"))
    # rows kept when deleting row k, in the cyclic order that absorbs the sign (-1)^k
    keep = ((1, 2), (2, 0), (0, 1))
    rows = []
    for i in range(3):
        row = []
        for j in range(3):
            m = jnp.concatenate([P1[jnp.array(keep[j])], P2[jnp.array(keep[i])]], axis=0)
            row.append(jnp.linalg.det(m))
        rows.append(jnp.stack(row))
    return jnp.stack(rows)


def normalize_maxabs(F: jax.Array) -> jax.Array:
    """``F / max|F_ij|`` (the paper's normalization). An all-zero F is returned unchanged.

    Args:
      F: ``(3, 3)``.
    Returns:
      ``(3, 3)`` with largest absolute entry 1 (sign kept).
    """
    F = _float(_check_shape(F, (3, 3), "F"))
    m = jnp.max(jnp.abs(F))
    return F / jnp.where(m > _TINY, m, 1.0)


def normalize_frobenius(F: jax.Array) -> jax.Array:
    """``F / ‖F‖_F``. An all-zero F is returned unchanged. ``F: (3, 3)``."""
    F = _float(_check_shape(F, (3, 3), "F"))
    n2 = jnp.sum(F * F)
    safe = jnp.where(n2 > _TINY**2, n2, 1.0)
    return F / jnp.sqrt(safe)


def align_sign(F: jax.Array, F_ref: jax.Array) -> jax.Array:
    """Return ``F`` or ``-F``, whichever is closer to ``F_ref`` (F and −F are the same geometry)."""
    F = _float(_check_shape(F, (3, 3), "F"))
    F_ref = _check_shape(F_ref, (3, 3), "F_ref")
    s = jnp.where(jnp.sum(F * F_ref) < 0, -1.0, 1.0).astype(F.dtype)
    return s * F


def reconstruct_rank2(params: jax.Array) -> jax.Array:
    """The paper's F-matrix reconstruction layer (after DeepF, Poursaeed et al. 2018).

    Args:
      params: ``(8,)`` = ``[f1 (3), f2 (3), α, β]``; ``f1``, ``f2`` are the first two
        **columns** of F.
    Returns:
      ``(3, 3)`` ``[f1 | f2 | α f1 + β f2]``, rank ≤ 2 by construction.
    """
    params = _float(_check_shape(params, (8,), "params"))
    f1, f2 = params[0:3], params[3:6]
    f3 = params[6] * f1 + params[7] * f2
    return jnp.stack([f1, f2, f3], axis=1)


# number of head outputs of each F parametrization of reconstruct_fc (the fc heads' last layer width)
FC_PARAMETRIZATIONS = {"paper": 8, "transposed": 8, "pivot1": 8, "pivot2": 8, "svd": 13}


def reconstruct_rank2_pivoted(params: jax.Array, pivot: int = 2, transpose: bool = False) -> jax.Array:
    """The reconstruction layer with a chosen dependent column (or row).

    Column ``pivot`` is ``α g1 + β g2`` where ``g1``, ``g2`` are the two other columns, in
    increasing index order; ``pivot = 2`` is the paper's layer (:func:`reconstruct_rank2`).
    ``transpose``: the same with rows (``r_pivot = α r_i + β r_j``).

    Which F it can express: exactly the rank ≤ 2 matrices whose right null vector ``n``
    (``F n = 0``, the epipole of image 1; the left null vector, epipole of image 2, with
    ``transpose``) has ``n_pivot ≠ 0``, and then ``α = −n_i/n_pivot``, ``β = −n_j/n_pivot``: for
    the paper's layer, ``(−α, −β)`` *is* the epipole of image 1 in the head's coordinates. A
    rectified-stereo F (epipoles at infinity along x, ``n = (1, 0, 0)``) is only the limit
    ``|α| → ∞`` of the paper's layer, and is ``pivot = 0`` with ``α = β = 0``.

    Args:
      params: ``(8,)`` = ``[g1 (3), g2 (3), α, β]``.
      pivot: 0, 1 or 2 (static).
      transpose: rows instead of columns (static).
    Returns:
      ``(3, 3)``, rank ≤ 2 by construction.
    """
    if pivot not in (0, 1, 2):
        raise ValueError(f"pivot: expected 0, 1 or 2, got {pivot!r}")
    params = _float(_check_shape(params, (8,), "params"))
    g1, g2 = params[0:3], params[3:6]
    vecs = [None, None, None]
    i, j = (k for k in range(3) if k != pivot)
    vecs[i], vecs[j] = g1, g2
    vecs[pivot] = params[6] * g1 + params[7] * g2
    return jnp.stack(vecs, axis=0 if transpose else 1)


def _safe_unit(v: jax.Array) -> jax.Array:
    """``v / |v|`` with ``0 ↦ 0`` and finite gradients at 0."""
    n2 = jnp.sum(v * v)
    ok = n2 > _TINY**2
    return v / jnp.where(ok, jnp.sqrt(jnp.where(ok, n2, 1.0)), 1.0)


def orthonormal_pair_from_6d(v: jax.Array) -> jax.Array:
    """Gram–Schmidt of two 3-vectors: the continuous 6-D rotation representation.

    Zhou et al., "On the Continuity of Rotation Representations in Neural Networks", CVPR 2019:
    ``b1 = a1/|a1|``, ``b2 = (a2 − (b1·a2) b1)/|…|`` (``b3 = b1 × b2`` completes the rotation).
    Degenerate input (a zero vector, parallel vectors) gives a zero vector in place of the unit one
    it cannot define, with finite gradients.

    Args:
      v: ``(6,)`` = ``[a1 (3), a2 (3)]``.
    Returns:
      ``(3, 2)`` columns ``[b1, b2]`` (orthonormal for non-degenerate input).
    """
    v = _float(_check_shape(v, (6,), "v"))
    b1 = _safe_unit(v[0:3])
    a2 = v[3:6]
    b2 = _safe_unit(a2 - jnp.dot(b1, a2) * b1)
    return jnp.stack([b1, b2], axis=1)


def rank2_from_svd_params(params: jax.Array) -> jax.Array:
    """``F = U diag(1, s, 0) Vᵀ`` from 13 numbers: a complete rank-2 parametrization.

    ``U``, ``V`` rotations in the 6-D representation (:func:`orthonormal_pair_from_6d`; only their
    first two columns enter, ``F = s1 u1 v1ᵀ + s u2 v2ᵀ``), ``s`` the ratio of the two non-zero
    singular values (a negative ``s`` is the reflection that ``U``, ``V`` ∈ SO(3) lack). Every
    rank-2 F is ``c · rank2_from_svd_params(p)`` for some ``p`` with ``|s| ≤ 1`` and ``c > 0``
    (take its SVD); no parameter has to be large, whatever the epipoles, and rank ≤ 2 holds by
    construction, as the paper's reconstruction layer intends.

    Args:
      params: ``(13,)`` = ``[u (6), v (6), s]``.
    Returns:
      ``(3, 3)``.
    """
    params = _float(_check_shape(params, (13,), "params"))
    U = orthonormal_pair_from_6d(params[0:6])
    V = orthonormal_pair_from_6d(params[6:12])
    sv = jnp.stack([jnp.ones_like(params[12]), params[12]])
    return (U * sv[None, :]) @ V.T


def _pivot_of(parametrization: str) -> tuple[int, bool]:
    return {"paper": (2, False), "transposed": (2, True), "pivot1": (0, False), "pivot2": (1, False)}[parametrization]


def _check_parametrization(parametrization: str) -> None:
    if parametrization not in FC_PARAMETRIZATIONS:
        raise ValueError(
            f"parametrization: expected one of {sorted(FC_PARAMETRIZATIONS)}, got {parametrization!r}"
        )


def reconstruct_fc(params: jax.Array, parametrization: str = "paper") -> jax.Array:
    """The fc heads' F-matrix reconstruction layer, by name (:data:`FC_PARAMETRIZATIONS`).

    * ``"paper"``: ``[f1 | f2 | α f1 + β f2]`` (:func:`reconstruct_rank2`; Zhang et al., after
      DeepF), 8 numbers;
    * ``"transposed"``: rows, ``r3 = α r1 + β r2``, 8 numbers;
    * ``"pivot1"`` / ``"pivot2"``: column 1 / column 2 is ``α·`` + ``β·`` the other two
      (:func:`reconstruct_rank2_pivoted`), 8 numbers; ``pivot1`` suits sideways motion
      (stereo: ``α = β = 0``), ``paper`` forward motion;
    * ``"svd"``: ``U diag(1, s, 0) Vᵀ`` (:func:`rank2_from_svd_params`), 13 numbers, complete.

    Args:
      params: ``(P,)`` with ``P = FC_PARAMETRIZATIONS[parametrization]``.
      parametrization: a key of :data:`FC_PARAMETRIZATIONS` (static).
    Returns:
      ``(3, 3)`` rank ≤ 2 (not normalized).
    """
    _check_parametrization(parametrization)
    params = _check_shape(params, (FC_PARAMETRIZATIONS[parametrization],), "params")
    if parametrization == "svd":
        return rank2_from_svd_params(params)
    pivot, transpose = _pivot_of(parametrization)
    return reconstruct_rank2_pivoted(params, pivot, transpose)


def fc_params_from_fundamental(F: jax.Array, parametrization: str = "paper") -> jax.Array:
    """Closed-form inverse of :func:`reconstruct_fc`: parameters whose F is ``F``'s rank-2 part.

    ``F`` is projected to rank 2 (SVD) and scaled to max-abs 1; for the column/row layers the
    two free vectors are its columns/rows and ``(α, β) = (−n_i, −n_j)/n_pivot`` from its null
    vector ``n``; for ``"svd"`` the first two singular vectors and ``s = σ2/σ1``. Then
    ``reconstruct_fc(p) = c · enforce_rank2(F)`` with ``c > 0``. Where the layer cannot express
    ``F`` (``n_pivot = 0``: e.g. rectified stereo with ``"paper"``), ``α``, ``β`` are inf/NaN:
    check the result with ``isfinite``.

    Args:
      F: ``(3, 3)`` in the coordinates of the head (the fc heads: [-1, 1], see
        ``models.fc_head.fc_head_to_pixels``).
      parametrization: a key of :data:`FC_PARAMETRIZATIONS` (static).
    Returns:
      ``(P,)``.
    """
    _check_parametrization(parametrization)
    F = _float(_check_shape(F, (3, 3), "F"))
    U, s, Vt = jnp.linalg.svd(F)
    if parametrization == "svd":
        ratio = s[1] / jnp.where(s[0] > _TINY, s[0], 1.0)
        return jnp.concatenate([U[:, 0], U[:, 1], Vt[0], Vt[1], ratio[None]])
    pivot, transpose = _pivot_of(parametrization)
    F2 = normalize_maxabs((U * s.at[2].set(0.0)[None, :]) @ Vt)
    if transpose:
        F2, n = F2.T, U[:, 2]
    else:
        n = Vt[2]
    i, j = (k for k in range(3) if k != pivot)
    return jnp.concatenate([F2[:, i], F2[:, j], jnp.stack([-n[i] / n[pivot], -n[j] / n[pivot]])])


def _gap_floor(w: jax.Array) -> jax.Array:
    # relative eigen-gap clamp (1e-6 λmax) with an absolute floor; callers
    # pass matrices with entries of order one (normalized coordinates, max-abs scaled F)
    return jnp.maximum(1e-6 * jnp.max(jnp.abs(w)), 1e-6)


@jax.custom_jvp
def smallest_eigenvector(A: jax.Array) -> jax.Array:
    """Unit eigenvector of the smallest eigenvalue of a symmetric matrix, with a safe gradient.

    The value is ``jnp.linalg.eigh(A)[1][:, 0]`` with its sign fixed so that its
    largest-magnitude entry is positive. The derivative is first-order perturbation
    theory, ``dv = Σ_{k>0} v_kᵀ dA v / (λ_0 − λ_k) v_k``, with each gap clamped to at least
    ``max(1e-6 λ_max, 1e-6)`` in magnitude, so repeated eigenvalues (which make the plain
    ``eigh`` gradient NaN) give finite gradients.

    Args:
      A: ``(n, n)`` symmetric.
    Returns:
      ``(n,)`` unit vector.
    """
    _, V = jnp.linalg.eigh(A)
    v = V[:, 0]
    return v * _sign_of_largest(v)


def _sign_of_largest(v: jax.Array) -> jax.Array:
    i = jnp.argmax(jnp.abs(v))
    return jnp.where(v[i] < 0, -1.0, 1.0).astype(v.dtype)


@smallest_eigenvector.defjvp
def _smallest_eigenvector_jvp(primals, tangents):
    (A,), (dA,) = primals, tangents
    w, V = jnp.linalg.eigh(A)
    s = _sign_of_largest(V[:, 0])
    v = V[:, 0] * s
    gaps = w[0] - w[1:]  # ≤ 0
    floor = _gap_floor(w)
    gaps = -jnp.maximum(-gaps, floor)
    dA = 0.5 * (dA + dA.T)
    coeff = (V[:, 1:].T @ (dA @ v)) / gaps
    dv = V[:, 1:] @ coeff
    return v, dv


def enforce_rank2(F: jax.Array) -> jax.Array:
    """Closest rank-2 matrix in Frobenius norm (H&Z 11.1.1): drop the smallest singular value.

    Computed as ``F − (F v₃) v₃ᵀ`` with ``v₃`` the smallest eigenvector of ``FᵀF`` (so
    ``F v₃ = σ₃ u₃``), which is the SVD projection with the safe gradient of
    :func:`smallest_eigenvector`.

    Args:
      F: ``(3, 3)``.
    Returns:
      ``(3, 3)`` of rank ≤ 2.
    """
    F = _float(_check_shape(F, (3, 3), "F"))
    scale = jnp.max(jnp.abs(F))
    scale = jnp.where(scale > _TINY, scale, 1.0)
    Fs = F / scale  # conditioning: FᵀF squares the scale
    v3 = smallest_eigenvector(Fs.T @ Fs)
    return (Fs - jnp.outer(Fs @ v3, v3)) * scale


def hartley_normalize(pts: jax.Array, weights: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Weighted isotropic normalization (H&Z 4.4.4, Algorithm 11.1 step (i)).

    Translates the weighted centroid to the origin and scales so that the weighted mean
    distance to it is ``√2``. Zero total weight or coincident points give a finite ``T``.

    Args:
      pts: ``(N, 2)`` points.
      weights: ``(N,)`` non-negative weights, or ``None`` for all ones.
    Returns:
      ``(pts_n, T)``: ``(N, 2)`` normalized points and the ``(3, 3)`` map with
      ``pts_n = T ⊗ pts`` (homogeneous).
    """
    pts = _float(_check_shape(pts, (None, 2), "pts"))
    if weights is None:
        weights = jnp.ones(pts.shape[0], pts.dtype)
    weights = _check_shape(weights, (None,), "weights")
    _check_same_length(pts, weights, "pts", "weights")
    w = jnp.maximum(weights.astype(pts.dtype), 0.0)
    wsum = jnp.sum(w)
    wn = w / jnp.where(wsum > _TINY, wsum, 1.0)
    # zero total weight: fall back to the unweighted statistics
    wn = jnp.where(wsum > _TINY, wn, jnp.full_like(wn, 1.0 / max(pts.shape[0], 1)))
    c = jnp.sum(wn[:, None] * pts, axis=0)
    d = jnp.sqrt(jnp.sum((pts - c[None, :]) ** 2, axis=1) + _TINY)
    mean_d = jnp.sum(wn * d)
    s = jnp.sqrt(2.0) / jnp.maximum(mean_d, 1e-8)
    zero = jnp.zeros((), pts.dtype)
    one = jnp.ones((), pts.dtype)
    T = jnp.array(
        [[s, zero, -s * c[0]], [zero, s, -s * c[1]], [zero, zero, one]], dtype=pts.dtype
    )
    return (pts - c[None, :]) * s, T


def weighted_eight_point(
    pts1: jax.Array,
    pts2: jax.Array,
    weights: jax.Array,
    *,
    rank2: bool = True,
) -> jax.Array:
    """Differentiable weighted normalized 8-point algorithm (H&Z Alg. 11.1; Ranftl & Koltun 2018).

    Minimizes ``Σ_i w_i (x2ᵢᵀ F x1ᵢ)²`` over ``‖F‖ = 1`` in Hartley-normalized coordinates:
    the smallest eigenvector of ``XᵀWX`` (``X`` the ``N×9`` design matrix), then the rank-2
    projection (optional) and de-normalization ``F = T2ᵀ F̂ T1``.

    The normalizing transforms are treated as constants in the gradient; the eigenvector
    uses :func:`smallest_eigenvector`'s clamped-gap JVP,
    so degenerate input (all weights zero, fewer than eight non-zero weights, collinear or
    duplicated points) gives a finite value and a finite gradient.

    Args:
      pts1, pts2: ``(N, 2)`` correspondences in pixels of images 1 and 2.
      weights: ``(N,)`` non-negative weights (negative values are treated as 0).
      rank2: project the solution to rank 2 (the classical algorithm) when True.
    Returns:
      ``(3, 3)`` F with ``x2ᵀ F x1 ≈ 0``, max-abs normalized.
    """
    pts1 = _float(_check_shape(pts1, (None, 2), "pts1"))
    pts2 = _float(_check_shape(pts2, (None, 2), "pts2"))
    weights = _check_shape(weights, (None,), "weights")
    _check_same_length(pts1, pts2, "pts1", "pts2")
    _check_same_length(pts1, weights, "pts1", "weights")
    dtype = jnp.result_type(pts1, pts2)
    w = jnp.maximum(weights.astype(dtype), 0.0)
    _, T1 = hartley_normalize(jax.lax.stop_gradient(pts1), jax.lax.stop_gradient(w))
    _, T2 = hartley_normalize(jax.lax.stop_gradient(pts2), jax.lax.stop_gradient(w))
    x1 = to_homogeneous(pts1) @ T1.T
    x2 = to_homogeneous(pts2) @ T2.T
    X = (x2[:, :, None] * x1[:, None, :]).reshape(-1, 9)  # row-major vec(F)
    wsum = jnp.sum(w)
    wn = w / jnp.where(wsum > _TINY, wsum, 1.0)
    A = X.T @ (wn[:, None] * X)
    A = A + 1e-9 * jnp.eye(9, dtype=dtype)
    Fn = smallest_eigenvector(A).reshape(3, 3)
    if rank2:
        Fn = enforce_rank2(Fn)
    return normalize_maxabs(T2.T @ Fn @ T1)


def sampson_residual(F: jax.Array, pts1: jax.Array, pts2: jax.Array) -> jax.Array:
    """Sampson distance (first-order geometric error, H&Z eq. 11.9), not squared.

    :func:`fmat_jax.metrics.sampson_distance_sq` is its square (with F max-abs normalized first).

    Args:
      F: ``(3, 3)``; pts1, pts2: ``(N, 2)`` in the coordinates of ``F``.
    Returns:
      ``(N,)`` ``|x2ᵀ F x1| / sqrt((F x1)₀² + (F x1)₁² + (Fᵀ x2)₀² + (Fᵀ x2)₁²)`` (``+1e-12``
      inside both roots, so it is finite and differentiable at zero residual and for F = 0).
    """
    F = _float(_check_shape(F, (3, 3), "F"))
    pts1 = _float(_check_shape(pts1, (None, 2), "pts1"))
    pts2 = _float(_check_shape(pts2, (None, 2), "pts2"))
    _check_same_length(pts1, pts2, "pts1", "pts2")
    x1, x2 = to_homogeneous(pts1), to_homogeneous(pts2)
    l2 = x1 @ F.T
    l1 = x2 @ F
    r = jnp.sum(x2 * l2, axis=1)
    den = l2[:, 0] ** 2 + l2[:, 1] ** 2 + l1[:, 0] ** 2 + l1[:, 1] ** 2
    return jnp.sqrt(r**2 / (den + _TINY) + _TINY)


def consensus_eight_point(
    pts1: jax.Array,
    pts2: jax.Array,
    weights: jax.Array,
    key: jax.Array,
    *,
    hypotheses: int = 512,
    threshold: float = 2.0,
    top: int = 8,
    refine_iters: int = 4,
    rank2: bool = True,
) -> tuple[jax.Array, jax.Array]:
    """Weight-guided hypothesize-and-verify 8-point with local refinement, all in ``jnp``.

    A fixed-budget RANSAC whose sampling and scoring use learned weights, so it jits, vmaps
    and has a gradient through its final refit:

    1. ``hypotheses`` minimal sets of 8 correspondences, drawn without replacement with
       probability ∝ ``weights`` (Gumbel top-k; the weight-guided sampling of NG-RANSAC,
       Brachmann & Rother 2019), each solved by the normalized 8-point (H&Z Alg. 11.1).
    2. Score of a hypothesis: ``Σ_i w_i max(0, 1 − (d_i/τ)²)``, ``d_i`` the Sampson distance
       (H&Z eq. 11.9, :func:`sampson_residual`) and ``τ = threshold`` (MSAC's truncated
       quadratic, Torr & Zisserman 2000, weighted by the learned weights).
    3. The ``top`` best are refined by ``refine_iters`` rounds of :func:`weighted_eight_point`
       with weights ``w_i max(0, 1 − (d_i/τ)²)`` under the current estimate (the local
       optimization of LO-RANSAC, Chum et al. 2003), re-scored, and the best is returned.

    The choice of hypothesis is piecewise constant in the inputs; the gradient flows through
    the chosen hypothesis and its refinement (finite for degenerate input, as for
    :func:`weighted_eight_point`). Fewer than 8 non-zero weights, or none, still give a
    finite F (the sets then contain zero-weight points).

    Args:
      pts1, pts2: ``(N, 2)`` correspondences, ``N >= 8``, in the units of ``threshold``.
      weights: ``(N,)`` non-negative (negative values are treated as 0).
      key: PRNG key of the sampling (a fixed key gives a deterministic estimator).
      hypotheses: number of minimal sets (static).
      threshold: ``τ``, inlier scale of the Sampson distance in the points' units.
      top: how many of the best hypotheses are refined (static, ``<= hypotheses``).
      refine_iters: refinement rounds per refined hypothesis (static, ``>= 0``).
      rank2: rank-2 projection in every 8-point solve.
    Returns:
      ``(F, w_final)``: ``(3, 3)`` max-abs normalized F and the ``(N,)`` weights
      ``w_i max(0, 1 − (d_i/τ)²)`` of its correspondences.
    Raises:
      ValueError: bad shapes, ``N < 8``, or bad ``hypotheses`` / ``top`` / ``refine_iters`` /
        ``threshold``.
    """
    pts1 = _float(_check_shape(pts1, (None, 2), "pts1"))
    pts2 = _float(_check_shape(pts2, (None, 2), "pts2"))
    weights = _check_shape(weights, (None,), "weights")
    _check_same_length(pts1, pts2, "pts1", "pts2")
    _check_same_length(pts1, weights, "pts1", "weights")
    n = pts1.shape[0]
    if n < 8:
        raise ValueError(f"consensus_eight_point: needs at least 8 correspondences, got {n}")
    if int(hypotheses) < 1 or not 1 <= int(top) <= int(hypotheses) or int(refine_iters) < 0:
        raise ValueError(f"consensus_eight_point: expected hypotheses >= 1, 1 <= top <= hypotheses and "
                         f"refine_iters >= 0; got hypotheses={hypotheses}, top={top}, refine_iters={refine_iters}")
    if not isinstance(threshold, jax.Array) and not float(threshold) > 0:
        raise ValueError(f"consensus_eight_point: threshold must be > 0, got {threshold}")
    dtype = jnp.result_type(pts1, pts2)
    w = jnp.maximum(weights.astype(dtype), 0.0)
    # sampling: Gumbel top-k of log w = 8 draws without replacement, p ∝ w
    logw = jnp.log(jnp.maximum(jax.lax.stop_gradient(w), 1e-30))
    gumbel = jax.random.gumbel(key, (int(hypotheses), n), dtype)
    _, idx = jax.lax.top_k(logw[None, :] + gumbel, 8)  # (K, 8)
    ones = jnp.ones(8, dtype)
    Fk = jax.vmap(lambda i: weighted_eight_point(pts1[i], pts2[i], ones, rank2=rank2))(idx)

    def kernel(F):
        d = sampson_residual(F, pts1, pts2)
        return w * jnp.maximum(1.0 - (d / threshold) ** 2, 0.0)

    def score(F):
        return jnp.sum(kernel(F))

    s = jax.vmap(score)(jax.lax.stop_gradient(Fk))
    _, best = jax.lax.top_k(s, int(top))

    def refine(F):
        for _ in range(int(refine_iters)):
            F = weighted_eight_point(pts1, pts2, kernel(F), rank2=rank2)
        return F

    Fr = jax.vmap(refine)(Fk[best])
    F = Fr[jnp.argmax(jax.vmap(score)(jax.lax.stop_gradient(Fr)))]
    return F, kernel(F)


def epipolar_lines(F: jax.Array, pts: jax.Array) -> jax.Array:
    """Epipolar lines ``l = F x`` (H&Z 9.2.2) of ``(N, 2)`` points, as ``(N, 3)`` ``(a, b, c)``.

    For points of image 1 pass ``F`` (lines in image 2); for points of image 2 pass ``F.T``.
    """
    F = _float(_check_shape(F, (3, 3), "F"))
    return to_homogeneous(pts) @ F.T


def point_line_distance(pts: jax.Array, lines: jax.Array) -> jax.Array:
    """Distance of each of ``(N, 2)`` points from its own line of ``(N, 3)`` ``(a, b, c)``:
    ``|a x + b y + c| / sqrt(a² + b²)`` (H&Z 2.2.1; a line with a zero normal: divided by 1e-6, not 0).

    With :func:`epipolar_lines` it is the one-sided term of the symmetric epipolar distance (H&Z 11.4.3).
    """
    num = jnp.abs(jnp.sum(to_homogeneous(pts) * lines, axis=1))
    return num / jnp.sqrt(jnp.maximum(lines[:, 0] ** 2 + lines[:, 1] ** 2, 1e-12))


def resize_matrix(size_from: Sequence[float], size_to: Sequence[float]) -> jax.Array:
    """Affine pixel map of a resize from ``(W, H)`` to ``(W', H')``.

    ``x' = (x + 0.5) W'/W − 0.5`` (pixel centres, as ``cv2.resize``), likewise for ``y``.

    Returns:
      ``(3, 3)`` matrix ``S`` with ``x'_h = S x_h``.
    """
    size_from = _float(_check_shape(size_from, (2,), "size_from"))
    size_to = _float(_check_shape(size_to, (2,), "size_to"))
    sx = size_to[0] / size_from[0]
    sy = size_to[1] / size_from[1]
    z = jnp.zeros((), sx.dtype)
    return jnp.array(
        [[sx, z, 0.5 * sx - 0.5], [z, sy, 0.5 * sy - 0.5], [z, z, jnp.ones((), sx.dtype)]]
    )


def rescale_fundamental(F: jax.Array, scale1: jax.Array, scale2: jax.Array) -> jax.Array:
    """F of transformed images: ``F' = S2⁻ᵀ F S1⁻¹`` for pixel maps ``x_i' = S_i x_i``.

    Args:
      F: ``(3, 3)`` in the original pixels.
      scale1, scale2: ``(3, 3)`` maps of images 1 and 2 (e.g. :func:`resize_matrix`).
    Returns:
      ``(3, 3)`` F in the new pixels (same scale as ``F``, not normalized).
    """
    F = _float(_check_shape(F, (3, 3), "F"))
    S1 = _float(_check_shape(scale1, (3, 3), "scale1"))
    S2 = _float(_check_shape(scale2, (3, 3), "scale2"))
    return jnp.linalg.inv(S2).T @ F @ jnp.linalg.inv(S1)


def unit_square_map(size: jax.Array) -> jax.Array:
    """``(3, 3)`` map of the pixels of a ``size = (W, H)`` image onto ``[-1, 1]²``: ``x_n = (2x + 1)/W − 1``.

    The pixel area ``[-0.5, W − 0.5]`` onto ``[-1, 1]``, likewise ``y``, in the dtype of ``size``:
    the coordinates the networks see (``fmat_jax.models.coords.normalization_matrix`` is this map in
    float32).
    """
    size = _float(_check_shape(size, (2,), "size"))
    z, one = jnp.zeros((), size.dtype), jnp.ones((), size.dtype)
    sx, sy = 2.0 / size[0], 2.0 / size[1]
    return jnp.array([[sx, z, 0.5 * sx - one], [z, sy, 0.5 * sy - one], [z, z, one]])


def singular_value_ratio(F: jax.Array, size1: Sequence[float], size2: Sequence[float]) -> jax.Array:
    """``σ₂/σ₁`` of F in coordinates where each image spans ``[-1, 1]²``: a degeneracy test.

    ``F_n = T₂⁻ᵀ F T₁⁻¹`` with ``x_n = (2x + 1)/W − 1`` (likewise ``y``; the map of
    ``fmat_jax.models.coords.normalization_matrix``), then the ratio of its two largest singular
    values. A fundamental matrix has rank 2 (H&Z §9.2.4) and, for cameras whose focal length is
    comparable to the image size, two comparable singular values there (1 for an essential
    matrix, H&Z §9.6); an estimate near 0 is close to rank 1 and its epipolar lines hardly
    depend on the point (the failure of a fit to matches that lie near one line). Invariant to the
    scale and sign of F. A test on estimates, not a loss: no gradient is needed or promised.

    Args:
      F: ``(3, 3)`` in the pixels of images of ``size1 = (W1, H1)`` and ``size2 = (W2, H2)``.
    Returns:
      scalar in ``[0, 1]`` (0 for F = 0).
    """
    F = _float(_check_shape(F, (3, 3), "F"))
    size1 = _float(_check_shape(size1, (2,), "size1"))
    size2 = _float(_check_shape(size2, (2,), "size2"))
    s = jnp.linalg.svd(rescale_fundamental(F, unit_square_map(size1), unit_square_map(size2)), compute_uv=False)
    return jnp.where(s[0] > 0, s[1] / jnp.where(s[0] > 0, s[0], 1.0), 0.0)


def essential_from_fundamental(F: jax.Array, K1: jax.Array, K2: jax.Array) -> jax.Array:
    """``E = K2ᵀ F K1`` (H&Z eq. 9.12). All arguments ``(3, 3)``."""
    F = _float(_check_shape(F, (3, 3), "F"))
    K1 = _float(_check_shape(K1, (3, 3), "K1"))
    K2 = _float(_check_shape(K2, (3, 3), "K2"))
    return K2.T @ F @ K1
