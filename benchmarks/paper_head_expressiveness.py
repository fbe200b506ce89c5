"""Can the fc head's reconstruction layer express the GT F of a data set? And can descent reach it?

The paper's F-matrix reconstruction layer builds ``F_n = [f1 | f2 | α f1 + β f2]`` in the heads'
[-1, 1] coordinates (``fmat_jax.geometry.reconstruct_fc``, ``models.fc_head.fc_head_to_pixels``).
Such a matrix has the right null vector ``m = (α, β, −1)``: ``(−α, −β)`` is the epipole of image
1 in [-1, 1] units. So the layer expresses every rank-2 F whose epipole is finite, but an F whose
epipole lies ``d`` image half-widths away needs ``|α|`` or ``|β| ≈ d``: a near-rectified stereo F
(epipole at or near infinity along x) needs hundreds, while the head starts at ``α = β = 0``.

For every pair of a set this script computes, in the head's coordinates (``F_n = T2⁻ᵀ F T1⁻¹``,
max-abs normalized; the map ``T`` of each image onto [-1, 1]² makes ``F_n`` independent of the
input size), for each layer of :data:`fmat_jax.geometry.FC_PARAMETRIZATIONS` compared:

* ``coef``: the ``max(|α|, |β|)`` of the exact representation (``∞`` when the layer cannot
  express F at all: the pivot entry of the null vector is 0);
* ``residual``: the Frobenius distance from ``F_n`` to the closest F the layer can output with
  ``|α|, |β| <= --bound``, and its max-entry error. Default bound 1: the head starts at
  ``α = β = 0`` and the optimizer moves an output by about its learning rate (1e-3) per step;
  without a bound every rank-2 F is a limit of the layer and the residual is 0. For a column
  layer with pivot ``k`` and ``m = (…, m_k = −1, …)`` in the box the residual is ``min |F_n m̂|``
  (closest matrix ``F_n (I − m̂ m̂ᵀ)``), found exactly: the null vector when it is inside the box,
  else on an edge by a 2×2 generalized eigenproblem. ``svd`` has no bound to respect
  (``U diag(1, s, 0) Vᵀ`` with ``|s| <= 1``); its residual is computed through the layer itself
  (``fc_params_from_fundamental`` then ``reconstruct_fc``);
* ``M_ED`` (px² at the stored size): the mean squared symmetric epipolar distance of the best
  representable F on the pair's correspondences, the Frobenius fit refined by bounded least squares
  on the epipolar distances (``scipy.optimize.least_squares``). Correspondences: the set's GT
  matches where a local render has them (``--cache``), else virtual ones: a 20×10 grid in image 1,
  each matched to a uniformly drawn point of its GT epipolar line inside image 2.

Layers: ``paper``, ``transposed`` (rows), ``pivotK`` with ``K`` chosen by the set's training
prior (the axis of the largest entry of the prior's null vector, so the prior needs ``|α|, |β| <= 1``;
``pivot3`` is the paper's layer), ``svd``. The prior is the sign-aligned mean of the training pairs'
max-abs normalized ``F_n``, projected to rank 2; its own M_ED is printed for scale.

``--tables sweep`` (on by default) repeats the paper layer's residual and M_ED for the bounds of
``--sweep``. ``--tables descent`` adds a table: the head's outputs optimized directly (no network, the
path a last-layer bias takes) on the first ``--descent-pairs`` pairs, each at a model input of about 416×128
pixels, with the paper's loss (0.1 L1 + 0.01 L2 on max-abs normalized F + 0.001 l_e on the
correspondences) and the training optimizer (``train_lib.make_optimizer`` with ``configs/base.py``'s
``optim``), ``--descent-steps`` steps, from the layer's default start and from the prior
(``models.fc_head.fc_init_params``); it prints the median M_ED (stored size) reached.

Sets: the real manifests of ``--realdata`` (default ``../shared/realdata``: kitti_{train,val,test},
tum_{train,val,test}, photos_train, pairs) and 200 test pairs of each synthetic preset (kitti_stereo,
kitti_odometry, tum_indoor, walkaround; cameras from ``synthetic.pair_geometry``, nothing rendered).

Usage (2 CPU cores, another job running: ~4.5 min for the first, ~30 s for the second)::

    python benchmarks/paper_head_expressiveness.py --out /tmp/expressiveness.md
    python benchmarks/paper_head_expressiveness.py --tables descent \
        --sets kitti_stereo,kitti_odometry,tum_indoor,walkaround,kitti_test,photos_train
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import scipy.linalg
import scipy.optimize

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # configs/ is a top-level folder
    sys.path.insert(0, str(ROOT))

from fmat_jax.data import synthetic  # noqa: E402
from fmat_jax.data.manifest import PairRecord, load_matches, read_manifest  # noqa: E402
from fmat_jax.data.npgeom import (  # noqa: E402
    enforce_rank2_np,
    normalize_maxabs_np,
    rescale_fundamental_np,
    resize_matrix_np,
    symmetric_epipolar_sq,
    transform_points_np,
)
from fmat_jax.data.render import split_seed  # noqa: E402

REALDATA = ROOT.parent / "shared" / "realdata"
# real set -> the manifest whose pairs give its prior (its training split; pairs.jsonl has none)
REAL_SETS = {
    "kitti_train": "kitti_train", "kitti_val": "kitti_train", "kitti_test": "kitti_train",
    "tum_train": "tum_train", "tum_val": "tum_train", "tum_test": "tum_train",
    "photos_train": "photos_train", "pairs": "pairs",
}
SYNTHETIC_SETS = ("kitti_stereo", "kitti_odometry", "tum_indoor", "walkaround")
DEFAULT_SETS = tuple(REAL_SETS) + SYNTHETIC_SETS
INPUT_PIXELS = 416 * 128  # model input area of the descent (the paper configs' 416x128)
MAX_POINTS = 200  # correspondences per pair (the first of the GT matches; the virtual grid has 200)


@dataclasses.dataclass
class Pair:
    """One pair: ``F`` (3, 3) in stored pixels, sizes ``(W, H)``, correspondences ``(N, 2)``."""

    F: np.ndarray
    size1: tuple[int, int]
    size2: tuple[int, int]
    pts1: np.ndarray | None = None
    pts2: np.ndarray | None = None
    points: str = "virtual"


# ----------------------------------------------------------------------------- data


def _image_size(record: PairRecord, key: str) -> tuple[int, int]:
    if key in record.extra:
        return tuple(int(v) for v in record.extra[key])
    from PIL import Image

    with Image.open(record.image1 if key == "size1" else record.image2) as im:
        return int(im.size[0]), int(im.size[1])


def load_real(name: str, realdata: Path) -> list[Pair]:
    """The pairs of ``realdata/<name>.jsonl`` (their F and image sizes; no pixels are read)."""
    recs = read_manifest(realdata / f"{name}.jsonl", check_files=False)
    out = []
    for r in recs:
        p = Pair(r.F, _image_size(r, "size1"), _image_size(r, "size2"))
        if r.matches is not None and Path(r.matches).is_file():
            m = load_matches(r)
            p.pts1, p.pts2, p.points = m["points1"], m["points2"], "gt"
        out.append(p)
    return out


def load_synthetic(preset: str, split: str, num: int, cache: Path | None) -> list[Pair]:
    """``num`` pairs of the preset's split as ``render_splits`` draws them (seed 0), without rendering.

    The cameras come from ``synthetic.pair_geometry``; where ``cache/<preset>_s0_x1/<split>`` holds
    a render of the same pairs (checked: the same F), its GT matches are used.
    """
    seed = split_seed(0, split)
    manifest = None if cache is None else cache / f"{preset}_s0_x1" / split / "pairs.jsonl"
    recs = read_manifest(manifest, check_files=False) if manifest is not None and manifest.is_file() else []
    out = []
    for i in range(num):
        g = synthetic.pair_geometry(preset, seed, i)
        p = Pair(g["F"], tuple(g["size"]), tuple(g["size"]))
        if i < len(recs) and recs[i].matches is not None and np.allclose(recs[i].F, g["F"], atol=1e-12):
            m = load_matches(recs[i])
            p.pts1, p.pts2, p.points = m["points1"], m["points2"], "gt"
        out.append(p)
    return out


def load_set(name: str, realdata: Path, cache: Path | None, num_synthetic: int) -> tuple[list[Pair], list[Pair]]:
    """``(pairs, prior_pairs)``: a set's (test) pairs and the training pairs of its prior."""
    if name in REAL_SETS:
        return load_real(name, realdata), load_real(REAL_SETS[name], realdata)
    if name in SYNTHETIC_SETS:
        return (load_synthetic(name, "test", num_synthetic, cache),
                load_synthetic(name, "train", num_synthetic, None))
    raise ValueError(f"--sets: unknown set {name!r}; expected among {list(DEFAULT_SETS)}")


def _segment_in_box(line: np.ndarray, w: int, h: int) -> tuple[np.ndarray, np.ndarray] | None:
    """End points of the part of ``a x + b y + c = 0`` inside ``[0, w−1] × [0, h−1]`` (None if none)."""
    a, b, c = line
    pts = []
    if abs(b) > 1e-300:
        for x in (0.0, w - 1.0):
            pts.append((x, -(a * x + c) / b))
    if abs(a) > 1e-300:
        for y in (0.0, h - 1.0):
            pts.append((-(b * y + c) / a, y))
    eps = 1e-9 * max(w, h)
    pts = [p for p in pts if -eps <= p[0] <= w - 1 + eps and -eps <= p[1] <= h - 1 + eps]
    if len(pts) < 2:
        return None
    pts = np.asarray(pts)
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    i, j = np.unravel_index(np.argmax(d), d.shape)
    return pts[i], pts[j]


def virtual_points(pair: Pair, rng: np.random.Generator, grid: tuple[int, int] = (20, 10)) -> None:
    """Fill ``pair.pts1/pts2`` with exact virtual correspondences of its F (in place)."""
    (w1, h1), (w2, h2) = pair.size1, pair.size2
    xs, ys = np.meshgrid(np.linspace(0, w1 - 1, grid[0]), np.linspace(0, h1 - 1, grid[1]))
    p1, p2 = [], []
    for x, y in zip(xs.ravel(), ys.ravel()):
        seg = _segment_in_box(pair.F @ np.array([x, y, 1.0]), w2, h2)
        if seg is None:
            continue
        a, b = seg
        p1.append((x, y))
        p2.append(a + rng.uniform() * (b - a))
    pair.pts1, pair.pts2 = np.asarray(p1, np.float64).reshape(-1, 2), np.asarray(p2, np.float64).reshape(-1, 2)


# ----------------------------------------------------------------------------- geometry


def to_unit(size: Sequence[int]) -> np.ndarray:
    """``T`` of ``models.coords.normalization_matrix``: pixels of a ``(W, H)`` image onto [-1, 1]² (float64)."""
    sx, sy = 2.0 / size[0], 2.0 / size[1]
    return np.array([[sx, 0.0, 0.5 * sx - 1.0], [0.0, sy, 0.5 * sy - 1.0], [0.0, 0.0, 1.0]])


def head_F(pair: Pair) -> np.ndarray:
    """``F_n = T2⁻ᵀ F T1⁻¹`` (the head's coordinates), max-abs normalized."""
    return normalize_maxabs_np(np.linalg.inv(to_unit(pair.size2)).T @ pair.F @ np.linalg.inv(to_unit(pair.size1)))


def pixel_F(pair: Pair, Fn: np.ndarray) -> np.ndarray:
    return to_unit(pair.size2).T @ Fn @ to_unit(pair.size1)


def m_ed(pair: Pair, F: np.ndarray) -> float:
    return float(np.mean(symmetric_epipolar_sq(F, pair.pts1, pair.pts2)))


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


@functools.lru_cache(maxsize=None)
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


@functools.lru_cache(maxsize=None)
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


# ----------------------------------------------------------------------------- evaluation


@dataclasses.dataclass
class Row:
    set: str
    layer: str
    pairs: int
    points: str
    coef: np.ndarray
    residual: np.ndarray
    max_entry: np.ndarray
    med: np.ndarray
    prior_med: float


def evaluate_set(name: str, pairs: Sequence[Pair], prior_n: np.ndarray, bound: float, refine: bool = True) -> list[Row]:
    """One row per layer (paper, transposed, the prior's pivot, svd) of the expressiveness table."""
    k = prior_pivot(prior_n)
    layers = [LAYERS["paper"], LAYERS["transposed"]] + ([pivot_layer(k)] if k != 2 else [])
    points = "+".join(sorted({p.points for p in pairs}))
    prior_med = float(np.median([m_ed(p, pixel_F(p, prior_n)) for p in pairs]))
    rows = []
    for layer in layers:
        coef, res, mx, med = [], [], [], []
        for p in pairs:
            Fn = head_F(p)
            r, m = layer.best_m(Fn, bound)
            Fm = layer.fit(Fn, m)
            coef.append(layer.coef(Fn))
            res.append(r)
            mx.append(np.abs(Fm - Fn).max())
            if refine and coef[-1] > bound:  # inside the bound the fit is the exact representation
                Fm = refine_med(p, layer, Fn, m, bound)
            med.append(m_ed(p, pixel_F(p, Fm)))
        label = layer.name + (" (prior pivot)" if layer.name.startswith("pivot") else "")
        if layer.name == "paper" and k == 2:
            label += " (= prior pivot)"
        rows.append(Row(name, label, len(pairs), points, *map(np.asarray, (coef, res, mx, med)), prior_med))
    res, mx, med = [], [], []
    for p in pairs:
        Fn = head_F(p)
        M = svd_fit(Fn)
        res.append(np.linalg.norm(M - Fn))
        mx.append(np.abs(M - Fn).max())
        med.append(m_ed(p, pixel_F(p, M)))
    rows.append(Row(name, "svd", len(pairs), points, np.full(len(pairs), np.nan), *map(np.asarray, (res, mx, med)),
                    prior_med))
    return rows


def _g(x: float) -> str:
    if not np.isfinite(x):
        return "∞" if x > 0 else "–"
    return f"{x:.3g}" if abs(x) >= 1e-3 or x == 0 else f"{x:.1e}"


def _pct(a: np.ndarray, q: float) -> float:
    """Percentile without interpolation (an ∞ entry stays ∞)."""
    return float(np.percentile(a, q, method="higher"))


def expressiveness_table(rows: Sequence[Row], bound: float) -> list[str]:
    b = "∞" if not np.isfinite(bound) else f"{bound:g}"
    out = [
        f"| set | pairs | points | layer | coef needed med / p90 | residual med / p90 / max (bound {b}) | "
        f"frac > 0.1 | max-entry err med | M_ED med / p90 (px²) | prior M_ED med |",
        "|---|---:|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        coef = "–" if np.all(np.isnan(r.coef)) else f"{_g(_pct(r.coef, 50))} / {_g(_pct(r.coef, 90))}"
        out.append(
            f"| {r.set} | {r.pairs} | {r.points} | {r.layer} | {coef} | {_g(np.median(r.residual))} / "
            f"{_g(_pct(r.residual, 90))} / {_g(np.max(r.residual))} | {np.mean(r.residual > 0.1):.2f} | "
            f"{_g(np.median(r.max_entry))} | {_g(np.median(r.med))} / {_g(_pct(r.med, 90))} | {_g(r.prior_med)} |"
        )
    return out


def bound_sweep(name: str, pairs: Sequence[Pair], bounds: Sequence[float]) -> str:
    """Markdown row: the paper layer's median residual and M_ED (refined, as in the main table) per bound."""
    cells = []
    layer = LAYERS["paper"]
    for b in bounds:
        rs, meds = [], []
        for p in pairs:
            Fn = head_F(p)
            r, m = layer.best_m(Fn, b)
            rs.append(r)
            Fm = refine_med(p, layer, Fn, m, b) if layer.coef(Fn) > b else layer.fit(Fn, m)
            meds.append(m_ed(p, pixel_F(p, Fm)))
        cells.append(f"{_g(np.median(rs))} / {_g(np.median(meds))}")
    return f"| {name} | {len(pairs)} | " + " | ".join(cells) + " |"


# ----------------------------------------------------------------------------- descent


def _input_size(size: Sequence[int]) -> tuple[int, int]:
    s = np.sqrt(INPUT_PIXELS / (size[0] * size[1]))
    return max(8, int(round(size[0] * s / 8)) * 8), max(8, int(round(size[1] * s / 8)) * 8)


@functools.lru_cache(maxsize=None)
def _descent_runner(parametrization: str, steps: int):
    """Jitted, vmapped: ``steps`` optimizer steps of the paper loss on head outputs ``(D, P)`` (float32)."""
    import jax

    from configs import base
    from fmat_jax import geometry, losses, train_lib

    cfg = base.get_config("e2e")
    tx = train_lib.make_optimizer(cfg.optim, steps)
    w = cfg.loss

    def F_of(th, T):
        return geometry.normalize_maxabs(T.T @ geometry.reconstruct_fc(th, parametrization) @ T)

    def loss(th, T, Fg, a, b, mk):
        Fp = F_of(th, T)
        l1, l2 = losses.fmatrix_l1_l2(Fp, Fg)
        return w.l1 * l1 + w.l2 * l2 + w.epipolar * losses.epipolar_term(Fp, a, b, mk)

    def run(th, T, Fg, a, b, mk):
        def step(carry, _):
            th, st = carry
            g = jax.grad(loss)(th, T, Fg, a, b, mk)
            up, st = tx.update(g, st, th)
            return (th + up, st), None

        (th, _), _ = jax.lax.scan(step, (th, tx.init(th)), None, length=steps)
        return th, F_of(th, T)

    return jax.jit(jax.vmap(run))


def descent(pairs: Sequence[Pair], prior_n: np.ndarray, parametrization: str, start: str, steps: int,
            num_points: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """Optimize the head outputs of each pair directly with the paper loss; returns (M_ED, max|α, β|) per pair.

    ``start``: ``"default"`` (``fc_head.FC_INIT_PARAMS_BY_PARAMETRIZATION``) or ``"prior"``
    (``fc_head.fc_init_params`` of the prior in the pair's input frame). Pairs whose start the layer
    cannot express get NaN.
    """
    import jax.numpy as jnp

    from fmat_jax import geometry
    from fmat_jax.models import fc_head

    P = geometry.FC_PARAMETRIZATIONS[parametrization]
    th0, Ts, Fin, p1s, p2s, masks, S = [], [], [], [], [], [], []
    ok = []
    for p in pairs:
        size_in = _input_size(p.size1)
        S1, S2 = resize_matrix_np(p.size1, size_in), resize_matrix_np(p.size2, size_in)
        F_in = normalize_maxabs_np(rescale_fundamental_np(p.F, S1, S2))
        T = to_unit(size_in)
        if start == "default":
            th = np.asarray(fc_head.FC_INIT_PARAMS_BY_PARAMETRIZATION[parametrization], np.float64)
        else:
            try:
                th = np.asarray(fc_head.fc_init_params((T.T @ prior_n @ T).ravel(), parametrization, *size_in))
            except ValueError:
                th = np.full(P, np.nan)
        ok.append(np.all(np.isfinite(th)))
        th0.append(np.where(np.isfinite(th), th, 0.0))
        n = min(num_points, len(p.pts1))
        q1 = np.zeros((num_points, 2))
        q2 = np.zeros((num_points, 2))
        mk = np.zeros(num_points)
        q1[:n], q2[:n], mk[:n] = transform_points_np(S1, p.pts1[:n]), transform_points_np(S2, p.pts2[:n]), 1.0
        Ts.append(T)
        Fin.append(F_in)
        p1s.append(q1)
        p2s.append(q2)
        masks.append(mk)
        S.append((S1, S2))
    f32 = lambda a: jnp.asarray(np.stack(a), jnp.float32)  # noqa: E731
    th, F = _descent_runner(parametrization, steps)(*map(f32, (th0, Ts, Fin, p1s, p2s, masks)))
    th, F = np.asarray(th, np.float64), np.asarray(F, np.float64)
    meds, coefs = [], []
    for idx, p in enumerate(pairs):
        if not ok[idx]:
            meds.append(np.nan)
            coefs.append(np.nan)
            continue
        S1, S2 = S[idx]
        meds.append(m_ed(p, S2.T @ F[idx] @ S1))
        coefs.append(np.abs(th[idx, 6:8]).max() if parametrization != "svd" else np.nan)
    return np.asarray(meds), np.asarray(coefs)


def descent_table(named: Sequence[tuple[str, Sequence[Pair], np.ndarray]], num: int, steps: int) -> list[str]:
    out = [
        "| set | pairs | prior (the prior start) | paper | paper, prior start | prior pivot | prior pivot, prior start | "
        "svd | svd, prior start | paper max(|α|,|β|) reached / needed (med) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, pairs, prior_n in named:
        sub = list(pairs[:num])
        k = prior_pivot(prior_n)
        piv = "paper" if k == 2 else f"pivot{k + 1}"
        cells, reached = [], None
        for par, start in (("paper", "default"), ("paper", "prior"), (piv, "default"), (piv, "prior"),
                           ("svd", "default"), ("svd", "prior")):
            med, coef = descent(sub, prior_n, par, start, steps)
            if par == "paper" and start == "default":
                reached = np.nanmedian(coef)
            cells.append("n/a" if np.all(np.isnan(med)) else _g(np.nanmedian(med))
                         + ("" if np.all(np.isfinite(med)) else f" ({int(np.sum(np.isnan(med)))} n/a)"))
        needed = np.median([LAYERS["paper"].coef(head_F(p)) for p in sub])
        prior_med = np.median([m_ed(p, pixel_F(p, prior_n)) for p in sub])
        out.append(f"| {name} | {len(sub)} | {_g(prior_med)} | " + " | ".join(cells[:2]) + f" | {cells[2]} ({piv}) | {cells[3]} | "
                   + " | ".join(cells[4:]) + f" | {_g(reached)} / {_g(needed)} |")
    return out


# ----------------------------------------------------------------------------- main


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", default=",".join(DEFAULT_SETS), help="comma-separated sets (real manifests, synthetic presets)")
    ap.add_argument("--realdata", type=Path, default=REALDATA, help="folder of the real manifests")
    ap.add_argument("--cache", type=Path, default=ROOT / "data_cache", help="render cache with GT matches ('' = none)")
    ap.add_argument("--num-synthetic", type=int, default=200, help="test (and prior) pairs of a synthetic preset")
    ap.add_argument("--bound", type=float, default=1.0, help="max |alpha|, |beta| a column/row layer may use (inf: none)")
    ap.add_argument("--tables", default="main,sweep", help="tables to print, among main, sweep, descent")
    ap.add_argument("--sweep", default="0.1,1,10,100,1000,inf", help="bounds of the paper-layer sweep")
    ap.add_argument("--sweep-pairs", type=int, default=20, help="first pairs per set in the sweep")
    ap.add_argument("--sweep-sets", default="kitti_stereo,kitti_test,tum_indoor,walkaround",
                    help="sets of the sweep (those of --sets among them)")
    ap.add_argument("--no-refine", action="store_true", help="M_ED of the Frobenius fit, not refined on the points")
    ap.add_argument("--descent-pairs", type=int, default=20, help="first pairs per set of the descent table")
    ap.add_argument("--descent-steps", type=int, default=800, help="optimizer steps of the descent (800: the paper rows)")
    ap.add_argument("--out", type=Path, default=None, help="also write the printed tables here")
    args = ap.parse_args(argv)
    tables = {t.strip() for t in args.tables.split(",") if t.strip()}
    if not tables or tables - {"main", "sweep", "descent"}:
        ap.error(f"--tables: expected a comma-separated subset of main, sweep, descent; got {args.tables!r}")
    import jax

    jax.config.update("jax_enable_x64", True)  # float64 for the fits; the descent runs in float32
    t0 = time.time()
    cache = args.cache if str(args.cache) else None
    names = [s.strip() for s in args.sets.split(",") if s.strip()]
    rng = np.random.default_rng(0)
    loaded = []
    for name in names:
        pairs, prior_pairs = load_set(name, args.realdata, cache, args.num_synthetic)
        for p in pairs:
            if p.pts1 is None:
                virtual_points(p, rng)
            p.pts1, p.pts2 = p.pts1[:MAX_POINTS], p.pts2[:MAX_POINTS]
        pairs = [p for p in pairs if len(p.pts1) > 0]
        loaded.append((name, pairs, prior_head_F(prior_pairs)))
    lines = [f"Expressiveness of the fc heads' reconstruction layers (python benchmarks/paper_head_expressiveness.py "
             f"{' '.join(argv) if argv is not None else ' '.join(sys.argv[1:])})", ""]
    if "main" in tables:
        rows = []
        for name, pairs, prior_n in loaded:
            rows += evaluate_set(name, pairs, prior_n, args.bound, refine=not args.no_refine)
            print(f"[{time.time() - t0:.0f} s] {name}: {len(pairs)} pairs", file=sys.stderr, flush=True)
        lines += expressiveness_table(rows, args.bound)
        lines += ["", "coef: max(|α|, |β|) of the exact representation (the epipole's distance in image half-sizes "
                  "for paper); residual: Frobenius distance of the max-abs normalized F_n (head coordinates) to the "
                  f"closest output with |α|, |β| <= {args.bound:g}; M_ED: best such output, refined on the points, px² "
                  "at the stored size; points: gt = rendered GT matches, virtual = points on the GT epipolar lines; "
                  "prior: mean F_n of the set's training split."]
    if "sweep" in tables:
        bounds = [float(b) for b in args.sweep.split(",")]
        lines += ["", f"Paper layer: median residual / median M_ED (px², refined) per bound on |α|, |β| "
                  f"(first {args.sweep_pairs} pairs):", "", "| set | pairs | " + " | ".join(f"bound {b:g}" for b in bounds) + " |",
                  "|---|---:|" + "---:|" * len(bounds)]
        sweep_sets = {s.strip() for s in args.sweep_sets.split(",")}
        lines += [bound_sweep(name, pairs[:args.sweep_pairs], bounds) for name, pairs, _ in loaded if name in sweep_sets]
    if "descent" in tables:
        lines += ["", f"Descent on the head outputs (no network), {args.descent_steps} steps of the training optimizer, "
                  "paper loss, input ≈ 416×128 px: median M_ED (px², stored size) reached:", ""]
        lines += descent_table(loaded, args.descent_pairs, args.descent_steps)
    lines += ["", f"({time.time() - t0:.0f} s)"]
    text = "\n".join(lines)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
