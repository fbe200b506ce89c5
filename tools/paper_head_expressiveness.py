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
(``models.fc_head.fc_init_params``); it prints the median M_ED (stored size) reached. ``--f-frame
normalized`` compares the F of the [-1, 1] coordinates in the L1 and L2 terms (``loss.f_frame``).

Sets: the real manifests of ``--realdata`` (default ``../shared/realdata``: kitti_{train,val,test},
tum_{train,val,test}, photos_train, pairs) and 200 test pairs of each synthetic preset (kitti_stereo,
kitti_odometry, tum_indoor, walkaround; cameras from ``synthetic.pair_geometry``, nothing rendered).

Usage (2 CPU cores, another job running: ~4.5 min for the first, ~30 s for the second)::

    python tools/paper_head_expressiveness.py --out /tmp/expressiveness.md
    python tools/paper_head_expressiveness.py --tables descent \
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

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # configs/ and tools/ are top-level folders
    sys.path.insert(0, str(ROOT))

from fmat_jax.data.npgeom import (  # noqa: E402
    normalize_maxabs_np,
    rescale_fundamental_np,
    resize_matrix_np,
    transform_points_np,
)
from tools.fc_head_layers import LAYERS, pivot_layer, prior_head_F, prior_pivot, refine_med, svd_fit  # noqa: E402
from tools.fc_head_sets import (  # noqa: E402
    DEFAULT_SETS,
    MAX_POINTS,
    REALDATA,
    Pair,
    head_F,
    load_set,
    m_ed,
    pixel_F,
    to_unit,
    virtual_points,
)

INPUT_PIXELS = 416 * 128  # model input area of the descent (the paper configs' 416x128)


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


@functools.cache
def _descent_runner(parametrization: str, steps: int, f_frame: str = "pixels"):
    """Jitted, vmapped: ``steps`` optimizer steps of the paper loss on head outputs ``(D, P)`` (float32).

    ``f_frame``: the coordinates of the L1 and L2 terms (``losses.LOSS_FIELDS["f_frame"]``).
    """
    import jax

    from configs import base
    from fmat_jax import geometry, losses, train_lib

    cfg = base.get_config("e2e")
    tx = train_lib.make_optimizer(cfg.optim, steps)
    w = cfg.loss
    normalized = f_frame == "normalized"

    def in_pixels(Fn, T):
        return geometry.normalize_maxabs(T.T @ Fn @ T)

    def loss(th, T, Fg_cmp, a, b, mk):
        Fn = geometry.reconstruct_fc(th, parametrization)  # the head's F of [-1, 1] coordinates
        Fp = in_pixels(Fn, T)
        # in [-1, 1] coordinates the head's own F_n is compared (T⁻ᵀ Fp T⁻¹ up to scale)
        l1, l2 = losses.fmatrix_l1_l2(Fn if normalized else Fp, Fg_cmp)
        return w.l1 * l1 + w.l2 * l2 + w.epipolar * losses.epipolar_term(Fp, a, b, mk)

    def run(th, T, Fg, a, b, mk):
        Fg_cmp = geometry.rescale_fundamental(Fg, T, T) if normalized else Fg  # once, not per step

        def step(carry, _):
            th, st = carry
            g = jax.grad(loss)(th, T, Fg_cmp, a, b, mk)
            up, st = tx.update(g, st, th)
            return (th + up, st), None

        (th, _), _ = jax.lax.scan(step, (th, tx.init(th)), None, length=steps)
        return th, in_pixels(geometry.reconstruct_fc(th, parametrization), T)

    return jax.jit(jax.vmap(run))


def descent(pairs: Sequence[Pair], prior_n: np.ndarray, parametrization: str, start: str, steps: int,
            num_points: int = 100, f_frame: str = "pixels") -> tuple[np.ndarray, np.ndarray]:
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
    th, F = _descent_runner(parametrization, steps, f_frame)(*map(f32, (th0, Ts, Fin, p1s, p2s, masks)))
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


def descent_table(named: Sequence[tuple[str, Sequence[Pair], np.ndarray]], num: int, steps: int,
                  f_frame: str = "pixels") -> list[str]:
    out = [
        "| set | pairs | prior (the prior start) | paper | paper, prior start | prior pivot | "
        "prior pivot, prior start | svd | svd, prior start | paper max(|α|,|β|) reached / needed (med) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, pairs, prior_n in named:
        sub = list(pairs[:num])
        k = prior_pivot(prior_n)
        piv = "paper" if k == 2 else f"pivot{k + 1}"
        cells, reached = [], None
        for par, start in (("paper", "default"), ("paper", "prior"), (piv, "default"), (piv, "prior"),
                           ("svd", "default"), ("svd", "prior")):
            med, coef = descent(sub, prior_n, par, start, steps, f_frame=f_frame)
            if par == "paper" and start == "default":
                reached = np.nanmedian(coef)
            cells.append("n/a" if np.all(np.isnan(med)) else _g(np.nanmedian(med))
                         + ("" if np.all(np.isfinite(med)) else f" ({int(np.sum(np.isnan(med)))} n/a)"))
        needed = np.median([LAYERS["paper"].coef(head_F(p)) for p in sub])
        prior_med = np.median([m_ed(p, pixel_F(p, prior_n)) for p in sub])
        out.append(f"| {name} | {len(sub)} | {_g(prior_med)} | " + " | ".join(cells[:2])
                   + f" | {cells[2]} ({piv}) | {cells[3]} | " + " | ".join(cells[4:])
                   + f" | {_g(reached)} / {_g(needed)} |")
    return out


# ----------------------------------------------------------------------------- main


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", default=",".join(DEFAULT_SETS),
                    help="comma-separated sets (real manifests, synthetic presets)")
    ap.add_argument("--realdata", type=Path, default=REALDATA, help="folder of the real manifests")
    ap.add_argument("--cache", type=Path, default=ROOT / "data_cache", help="render cache with GT matches ('' = none)")
    ap.add_argument("--num-synthetic", type=int, default=200, help="test (and prior) pairs of a synthetic preset")
    ap.add_argument("--bound", type=float, default=1.0,
                    help="max |alpha|, |beta| a column/row layer may use (inf: none)")
    ap.add_argument("--tables", default="main,sweep", help="tables to print, among main, sweep, descent")
    ap.add_argument("--sweep", default="0.1,1,10,100,1000,inf", help="bounds of the paper-layer sweep")
    ap.add_argument("--sweep-pairs", type=int, default=20, help="first pairs per set in the sweep")
    ap.add_argument("--sweep-sets", default="kitti_stereo,kitti_test,tum_indoor,walkaround",
                    help="sets of the sweep (those of --sets among them)")
    ap.add_argument("--no-refine", action="store_true", help="M_ED of the Frobenius fit, not refined on the points")
    ap.add_argument("--descent-pairs", type=int, default=20, help="first pairs per set of the descent table")
    ap.add_argument("--descent-steps", type=int, default=800,
                    help="optimizer steps of the descent (800: the paper rows)")
    ap.add_argument("--f-frame", default="pixels", choices=("pixels", "normalized"),
                    help="coordinates of the descent's L1 and L2 terms (loss.f_frame)")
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
    lines = [f"Expressiveness of the fc heads' reconstruction layers (python tools/paper_head_expressiveness.py "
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
                  f"(first {args.sweep_pairs} pairs):", "",
                  "| set | pairs | " + " | ".join(f"bound {b:g}" for b in bounds) + " |",
                  "|---|---:|" + "---:|" * len(bounds)]
        sweep_sets = {s.strip() for s in args.sweep_sets.split(",")}
        lines += [bound_sweep(name, pairs[:args.sweep_pairs], bounds)
                  for name, pairs, _ in loaded if name in sweep_sets]
    if "descent" in tables:
        lines += ["", f"Descent on the head outputs (no network), {args.descent_steps} steps of the training "
                  f"optimizer, paper loss (L1 and L2 in {args.f_frame} coordinates), input ≈ 416×128 px: median "
                  "M_ED (px², stored size) reached:", ""]
        lines += descent_table(loaded, args.descent_pairs, args.descent_steps, args.f_frame)
    lines += ["", f"({time.time() - t0:.0f} s)"]
    text = "\n".join(lines)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
