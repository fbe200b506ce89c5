"""Are the matches or the estimator the bottleneck? A run's correspondences against SIFT's, and
classical estimators on the run's own F-head input, scored against the ground truth.

For each pair: the network's putative correspondences (all, and those with a PointCN weight
above 0), with the test-time refinement the ones that pass its gate (the input of the F head
on the images), and the SIFT ratio-test matches of the classical rows. Each set is scored by its
epipolar error under F_gt, ``sqrt(d²/2)`` with ``d²`` the squared symmetric epipolar distance
(H&Z eq. 11.10; px, the RMS of the two point-to-line distances): how many matches lie within 1
and 3 px, and the median error of those within 1 px. Then the run's F, and MAGSAC++ and PoseLib
run on the run's F-head input (the matches with a non-zero final weight), beside the same
estimators on SIFT's matches, with the eval's metrics (``fmat_jax.evaluation.pair_metrics``).
Where the weight goes (``weight_stats``): the share of the F-head weight on correct matches beside
SIFT's inlier fraction, whether the wrong matches agree on the F that was fitted (coherent, as on a
repeated texture) or scatter, the displacement of each set, and the rank correlation over pairs of the
run's M_ED with SIFT's displacement and with that weight share.

Usage::

    S="consensus_hypotheses=512&consensus_threshold_px=2.0&consensus_top=8&consensus_refine_iters=8"
    S="$S&subpix_radius=7&subpix_search=3&subpix_min_score=0.7&subpix_threshold_px=1.0"
    python tools/match_quality.py --run runs/paper/tum/e2e_w8pt_long_ft2x_cons --overrides "$S" \\
        --manifest $FMAT_REALDATA/pairs.jsonl
    python tools/match_quality.py --run runs/paper/tum/e2e_w8pt_long_ft2x_cons --overrides "$S" \\
        --preset tum_indoor --split val --num_pairs 100
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from fmat_jax import baselines
from fmat_jax import evaluation as E
from fmat_jax.data.npgeom import symmetric_epipolar_sq, transform_points_np
from fmat_jax.inference import parse_overrides
from fmat_jax.predict import load_predictor

MATCH_SETS = ("network, all", "network, weight > 0", "network, F-head input", "SIFT ratio test")
# where the weight goes (weight_stats): the F-head input with its weights and the run's F; SIFT's
# matches, each weight 1, with SIFT + MAGSAC++'s F
WEIGHT_SETS = ("network, F-head input (its weights, the run's F)", "SIFT ratio test (weight 1, SIFT + MAGSAC++)")
ESTIMATES = ("run's F", "MAGSAC++ on the run's F-head input", "PoseLib on the run's F-head input",
             "SIFT + MAGSAC++", "SIFT + PoseLib")
METRIC_COLS = (("M_ED_median", "M_ED med"), ("M_ED", "M_ED mean"), ("M_EA", "M_EA"),
               ("EA_coverage_points", "EA cov. pts"), ("recall@0.01", "R@.01"), ("recall@0.05", "R@.05"),
               ("failures", "fail"))


def epipolar_error(F: np.ndarray, pts1: np.ndarray, pts2: np.ndarray) -> np.ndarray:
    """``(N,)`` RMS of the two point-to-epipolar-line distances, px: ``sqrt(d²/2)`` (H&Z eq. 11.10)."""
    return np.sqrt(symmetric_epipolar_sq(F, pts1, pts2) / 2.0)


def match_stats(F_gt: np.ndarray, pts1: np.ndarray, pts2: np.ndarray) -> dict[str, float]:
    """Count, number within 1 and 3 px of the true epipolar lines, median error of those within 1 px."""
    if len(pts1) == 0:
        return {"matches": 0, "within_1px": 0, "within_3px": 0, "median_error_within_1px": float("nan")}
    e = epipolar_error(F_gt, pts1, pts2)
    good = e < 1.0
    return {"matches": int(len(e)), "within_1px": int(good.sum()), "within_3px": int((e < 3.0).sum()),
            "median_error_within_1px": float(np.median(e[good])) if good.any() else float("nan")}


def score_pair(pred, pair, bc, num_points: int) -> tuple[dict[str, dict], dict[str, dict]]:
    """One pair: the ``match_stats`` of each of ``MATCH_SETS`` and the eval's metrics of each of
    ``ESTIMATES`` (``bc``: the classical rows' settings, as eval.py runs them)."""
    from fmat_jax.data.features import sift_matches

    stats: dict[str, dict] = {}
    rows: dict[str, dict] = {}
    inputs, S1, S2 = pred.prepare([pair.image1], [pair.image2])
    out = pred.forward_passes(inputs, S1, S2, [pair.image1], [pair.image2])  # (the guided pass's, when on)
    p1 = transform_points_np(np.linalg.inv(S1[0]), np.asarray(out["pts1"][0], np.float64))
    p2 = transform_points_np(np.linalg.inv(S2[0]), np.asarray(out["pts2"][0], np.float64))
    w_net = np.asarray(out["weights"][0])
    if pred.options.refines:  # the test-time refinement
        res = pred.estimate(out, 0, S1[0], S2[0], pair.image1, pair.image2)
    else:
        res = {"F": pred.to_original(out["F"][0], S1[0], S2[0]), "pts1": p1, "pts2": p2,
               "weights": np.asarray(out.get("weights_final", out["weights"])[0], np.float64)}
    head = res["weights"] > 0
    q1, q2, _ = sift_matches(pair.image1, pair.image2, ratio=bc.ratio, max_features=bc.max_features,
                             mutual=bc.mutual)
    for name, (a, b) in zip(MATCH_SETS, ((p1, p2), (p1[w_net > 0], p2[w_net > 0]),
                                         (res["pts1"][head], res["pts2"][head]), (q1, q2))):
        stats[name] = match_stats(pair.F, a, b)
    ests = {ESTIMATES[0]: (res["F"], "")}
    for name, method, (a, b) in zip(ESTIMATES[1:], ("sift_magsac", "poselib", "sift_magsac", "poselib"),
                                    ((res["pts1"][head], res["pts2"][head]),) * 2 + ((q1, q2),) * 2):
        if method == "poselib" and "poselib" not in baselines.available_methods():
            continue
        r = baselines.estimate_from_matches(method, a, b, bc)
        ests[name] = (r.F if r.ok else None, r.reason)
    for name, (F, reason) in ests.items():
        rows[name] = E.pair_metrics(E.checked_estimate(F, reason, 0.0), pair, num_points)
    stats[WEIGHT_SETS[0]] = weight_stats(pair.F, np.asarray(res["F"], np.float64), res["pts1"][head],
                                         res["pts2"][head], res["weights"][head])
    stats[WEIGHT_SETS[1]] = weight_stats(pair.F, ests["SIFT + MAGSAC++"][0], q1, q2, np.ones(len(q1)))
    return stats, rows


def weight_stats(F_gt: np.ndarray, F_est: np.ndarray | None, pts1: np.ndarray, pts2: np.ndarray,
                 weights: np.ndarray) -> dict[str, float]:
    """Where a match set's weight goes: the share of ``weights`` (``(N,)``, >= 0) on matches within 1 px
    of the true epipolar lines; of the matches more than 3 px off them, the fraction within 1 px of
    ``F_est``'s lines (near 1: the wrong matches agree on one wrong F, as on a repeated texture; near 0:
    they scatter); the median displacement ``|pts2 - pts1|`` (px). NaN where a quantity has no matches."""
    nan = float("nan")
    if len(pts1) == 0 or not np.sum(weights) > 0:
        return {"weight_within_1px": nan, "wrong_fitting_estimate": nan, "median_displacement_px": nan}
    e = epipolar_error(F_gt, pts1, pts2)
    wrong = e > 3.0
    fit = nan
    if F_est is not None and wrong.any():
        fit = float(np.mean(epipolar_error(F_est, pts1[wrong], pts2[wrong]) < 1.0))
    return {"weight_within_1px": float(np.sum(weights[e < 1.0]) / np.sum(weights)), "wrong_fitting_estimate": fit,
            "median_displacement_px": float(np.median(np.linalg.norm(pts2 - pts1, axis=1)))}


def spearman(a, b) -> float:
    """Spearman's rank correlation of two equal-length sequences (NaNs dropped pairwise; ties broken by order)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 3:
        return float("nan")
    ra, rb = (np.argsort(np.argsort(x[ok])).astype(np.float64) for x in (a, b))
    return float(np.corrcoef(ra, rb)[0, 1])


def _medians(per_pair: list[dict]) -> dict[str, float]:
    """The median over pairs of each field of ``per_pair`` (NaNs ignored)."""
    return {k: float(np.nanmedian([x[k] for x in per_pair])) for k in per_pair[0]}


def print_summary(stats: dict[str, list[dict]], rows: dict[str, list[dict]], summary: dict) -> None:
    """Print the match and estimate tables (medians / the eval's aggregates) and fill ``summary``'s
    ``matches`` and ``estimates`` with them."""
    print("\nMatches (median over pairs; error = RMS distance to the true epipolar lines)\n")
    print("| matches | count | within 1 px | within 3 px | median error within 1 px (px) |\n|---|---:|---:|---:|---:|")
    for name, s in stats.items():
        if not s or name in WEIGHT_SETS:
            continue
        med = summary["matches"][name] = _medians(s)
        print(f"| {name} | {med['matches']:.0f} | {med['within_1px']:.0f} | {med['within_3px']:.0f} | "
              f"{med['median_error_within_1px']:.3g} |")
    print("\nWhere the weight goes (median over pairs; 'wrong' = more than 3 px off the true lines)\n")
    print("| matches | weight within 1 px | wrong ones within 1 px of the set's F | median displacement (px) |\n"
          "|---|---:|---:|---:|")
    for name in WEIGHT_SETS:
        s = stats.get(name)
        if not s:
            continue
        med = summary["matches"][name] = _medians(s)
        print(f"| {name} | {med['weight_within_1px']:.3f} | {med['wrong_fitting_estimate']:.3f} | "
              f"{med['median_displacement_px']:.1f} |")
    run_med = [r.get("M_ED", float("nan")) for r in rows.get(ESTIMATES[0], [])]
    if run_med and stats.get(WEIGHT_SETS[0]):
        rho_d = spearman(run_med, [x["median_displacement_px"] for x in stats[WEIGHT_SETS[1]]])
        rho_w = spearman(run_med, [x["weight_within_1px"] for x in stats[WEIGHT_SETS[0]]])
        summary["spearman_run_M_ED"] = {"sift_displacement": rho_d, "head_weight_within_1px": rho_w}
        print(f"\nAcross pairs, Spearman's rho of the run's M_ED with SIFT's median displacement: {rho_d:.2f}; "
              f"with the F-head input's weight within 1 px: {rho_w:.2f}")
    print("\nEstimates (the eval's metrics)\n")
    print("| estimate | " + " | ".join(c for _, c in METRIC_COLS) + " |\n|---|" + "---:|" * len(METRIC_COLS))
    for name, r in rows.items():
        if not r:
            continue
        a = E.aggregate_rows(r)
        summary["estimates"][name] = {k: a.get(k) for k, _ in METRIC_COLS}
        print(f"| {name} | " + " | ".join(f"{a.get(k, float('nan')):.4g}" for k, _ in METRIC_COLS) + " |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="trained E2E (w8pt head) or SIFT + PointCN run directory")
    ap.add_argument("--overrides", default="", help="inference fields 'field=value&...' (eval entry syntax)")
    ap.add_argument("--manifest", default=None, help="pairs.jsonl of real pairs (else a synthetic split)")
    ap.add_argument("--preset", default="tum_indoor", help="synthetic preset of the split (data.preset)")
    ap.add_argument("--split", default="val", choices=("val", "test", "train"))
    ap.add_argument("--seed", type=int, default=0, help="data.seed of the synthetic set")
    ap.add_argument("--num_pairs", type=int, default=None, help="first N pairs (default: all)")
    ap.add_argument("--out", default=None, help="write the per-pair numbers and the summary as JSON here")
    args = ap.parse_args(argv)

    from configs import quickstart

    cfg = quickstart.get_config()
    cfg.data.preset = args.preset if args.manifest is None else "kitti_stereo"
    cfg.data.seed = args.seed
    cfg.data.num_train, cfg.data.num_val, cfg.data.num_test = 800, 100, 200  # configs/paper/common.py's splits
    cfg.eval.split = args.split
    try:
        pred = load_predictor(args.run, overrides=parse_overrides(args.overrides, "--overrides"))
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(str(e)) from None
    if pred.name not in ("e2e", "sift_pointcn"):
        raise SystemExit(f"{args.run}: a {pred.name} model has no correspondences to score")
    records = E.load_eval_records(cfg, args.manifest, num_pairs=args.num_pairs)
    num_points = int(cfg.data.num_points)
    bc = E.classical_config(cfg)  # the classical rows' settings, as eval.py runs them
    refined = pred.options.refines
    where = args.manifest or f"split {args.split!r} of {args.preset} (seed {args.seed})"
    print(f"{args.run} ({'with' if refined else 'without'} the refinement) on {len(records)} pairs of {where}",
          flush=True)

    stats: dict[str, list[dict]] = {k: [] for k in MATCH_SETS + WEIGHT_SETS}
    rows: dict[str, list[dict]] = {k: [] for k in ESTIMATES}
    t0 = time.perf_counter()
    for i, rec in enumerate(records):
        pair_stats, pair_rows = score_pair(pred, E.native_pair(rec, i, num_points), bc, num_points)
        for name, st in pair_stats.items():
            stats[name].append(st)
        for name, row in pair_rows.items():
            rows[name].append(row)
        if (i + 1) % 10 == 0:
            print(f"  {i + 1} pairs, {time.perf_counter() - t0:.0f} s", flush=True)
    summary = {"run": args.run, "overrides": args.overrides, "pairs": where, "num_pairs": len(records),
               "matches": {}, "estimates": {}}
    print_summary(stats, rows, summary)
    if args.out:
        Path(args.out).write_text(json.dumps({**summary, "per_pair": stats, "per_pair_estimates": rows}, indent=1,
                                             default=float))
    return 0


if __name__ == "__main__":
    sys.path[:0] = [str(Path(__file__).resolve().parents[1])]  # configs/
    sys.exit(main())
