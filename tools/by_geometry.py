"""Where does a row beat the reference? A paired comparison split by the pairs' relative pose.

For each evaluation given as ``results.json=pairs.jsonl`` (the eval's per-pair rows and the
manifest of the same pairs, with ``R`` and ``t`` per pair: the synthetic cache's
``data_cache/<preset>_s<seed>_x1/test/pairs.jsonl``, or any manifest with poses), the pairs of all
sets are pooled and split into tertiles of

* ``rotation``: the relative rotation angle of ``R`` (degrees),
* ``baseline``: ``|t|`` (the manifest's units),
* ``forward``: ``|t_z| / |t|`` (0: sideways motion, epipoles far outside the image; 1: forward
  motion, epipoles inside it),

and in each third the row is compared with the reference on the same pairs: M_EA on the pairs
both cover (means and the fraction of pairs where the row's angle is lower) and the fraction of
pairs where the row's M_ED is lower (a failure is never lower). Pairs are matched by index and
their image names are checked against the manifest (named as eval.py names them,
``manifest.pair_label``), so a results file paired with the wrong manifest is refused.

Usage::

    python tools/by_geometry.py --row e2e_w8pt_long_ft2x_cons_kp4 --reference sift_ransac \\
        runs/paper/tum/eval_kp_seed0/results.json=data_cache/tum_indoor_s0_x1/test/pairs.jsonl ...
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from fmat_jax.data.manifest import pair_label

GEOMETRY = ("rotation", "baseline", "forward")


def pose_features(R, t) -> dict[str, float]:
    """``rotation`` (degrees, Hartley & Zisserman A4.3.2's angle of R), ``baseline`` ``|t|`` and
    ``forward`` ``|t_z| / |t|`` (NaN for t = 0) of one relative pose."""
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64).reshape(3)
    if R.shape != (3, 3):
        raise ValueError(f"R: expected a 3x3 matrix, got shape {R.shape}")
    rot = math.degrees(math.acos(float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))
    n = float(np.linalg.norm(t))
    return {"rotation": rot, "baseline": n, "forward": abs(float(t[2])) / n if n > 0 else math.nan}


def _finite(v) -> bool:
    return v is not None and math.isfinite(v)


def load_set(results_path: Path, manifest_path: Path, row: str, reference: str,
             resolution: str = "native") -> list[dict]:
    """One evaluation's pairs: pose features and the two rows' M_EA / M_ED, matched by pair index."""
    try:
        res = json.loads(results_path.read_text())["resolutions"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{results_path}: not a results.json written by eval.py ({e})") from None
    if resolution not in res:
        raise ValueError(f"{results_path}: no resolution {resolution!r} (it has {sorted(res)})")
    methods = res[resolution]["methods"]
    for name in (row, reference):
        if name not in methods:
            raise ValueError(f"{results_path}: no row {name!r} (it has {sorted(methods)})")
    try:
        manifest = [json.loads(line) for line in manifest_path.read_text().splitlines() if line.strip()]
    except (OSError, ValueError) as e:
        raise ValueError(f"{manifest_path}: not a JSON-lines manifest ({e})") from None
    out = []
    ref_pairs = {p["index"]: p for p in methods[reference]["pairs"]}
    for p in methods[row]["pairs"]:
        i = p["index"]
        if i >= len(manifest) or i not in ref_pairs:
            raise ValueError(f"{results_path}: pair {i} is not in {manifest_path} ({len(manifest)} lines) "
                             f"or not in row {reference!r}")
        m = manifest[i]
        missing = [k for k in ("image1", "image2", "R", "t") if k not in m]
        if missing:
            raise ValueError(f"{manifest_path}: line {i + 1} has no {', '.join(missing)} (poses are needed)")
        label, expected = p.get("label", ""), pair_label(m["image1"], m["image2"])
        if label and label != expected:
            raise ValueError(f"{results_path}: pair {i} is {label!r}, but line {i + 1} of {manifest_path} is "
                             f"{expected!r}: not the manifest of these pairs")
        q = ref_pairs[i]
        out.append({**pose_features(m["R"], m["t"]),
                    "ea": p["M_EA"] if not p.get("failed") and _finite(p.get("M_EA")) else None,
                    "ea_ref": q["M_EA"] if not q.get("failed") and _finite(q.get("M_EA")) else None,
                    "ed": p["M_ED"] if not p.get("failed") and _finite(p.get("M_ED")) else math.inf,
                    "ed_ref": q["M_ED"] if not q.get("failed") and _finite(q.get("M_ED")) else math.inf})
    return out


def split_lines(pairs: list[dict], row: str, reference: str) -> list[str]:
    """Markdown lines: per pose feature and tertile, the paired comparison of the two rows."""
    if len(pairs) < 3:
        raise ValueError(f"need at least 3 pairs to split into thirds, got {len(pairs)}")
    out = [f"`{row}` against `{reference}` on {len(pairs)} pairs, split into thirds of each pose feature", "",
           "| feature | range | pairs | both cover | M_EA (row vs ref, common pairs) | row's angle lower | "
           "row's M_ED lower |", "|---|---|---:|---:|---|---:|---:|"]
    for feat in GEOMETRY:
        v = np.asarray([p[feat] for p in pairs])
        ok = np.isfinite(v)
        order = np.argsort(np.where(ok, v, np.inf), kind="stable")[: int(ok.sum())]
        for part in np.array_split(order, 3):
            if part.size == 0:
                continue
            sel = [pairs[i] for i in part]
            com = [p for p in sel if p["ea"] is not None and p["ea_ref"] is not None]
            ea = (f"{np.mean([p['ea'] for p in com]):.1f} vs {np.mean([p['ea_ref'] for p in com]):.1f}"
                  if com else "–")
            lower = f"{np.mean([p['ea'] < p['ea_ref'] for p in com]):.0%}" if com else "–"
            ed = f"{np.mean([p['ed'] < p['ed_ref'] for p in sel]):.0%}"
            out.append(f"| {feat} | {v[part].min():.3g} – {v[part].max():.3g} | {len(sel)} | {len(com)} | {ea} | "
                       f"{lower} | {ed} |")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sets", nargs="+", help="results.json=pairs.jsonl, one per evaluation (pooled)")
    ap.add_argument("--row", required=True, help="the row to examine")
    ap.add_argument("--reference", default="sift_ransac", help="the row it is compared with")
    ap.add_argument("--resolution", default="native", help="resolution key of results.json")
    a = ap.parse_args(argv)
    pairs = []
    for item in a.sets:
        if "=" not in item:
            ap.error(f"{item!r}: expected results.json=pairs.jsonl")
        res, man = item.split("=", 1)
        try:
            pairs += load_set(Path(res), Path(man), a.row, a.reference, a.resolution)
        except ValueError as e:
            ap.error(str(e))
    try:
        print("\n".join(split_lines(pairs, a.row, a.reference)))
    except ValueError as e:
        ap.error(str(e))
    return 0


if __name__ == "__main__":
    sys.exit(main())
