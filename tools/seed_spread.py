"""How much of a comparison is the consensus head's draw? Rows of one eval, several sampling seeds.

The consensus F head (``geometry.consensus_eight_point``) draws its minimal sets with a fixed key,
so each row is deterministic, but another key gives another estimate on the pairs where the
hypotheses nearly tie. Evaluate a row several times with the inference field ``consensus_seed``
and name the entries ``<row>#<seed>``; this script reads the eval's ``results.json`` and prints,
for every such row, the range of each target column over the seeds and how many seeds beat each
baseline row on it (the targets of ``scripts/paper.py``: lower M_ED median, mean and M_EA, EA
coverage at least as high, higher recall@.01 and @.05).

Usage::

    P=runs/paper/tum/e2e_w8pt_long_ft2x_cons
    C="consensus_hypotheses=512&consensus_threshold_px=2.0&consensus_top=8&consensus_refine_iters=8"
    python eval.py --config=configs/quickstart.py --only_checkpoints --out=runs/seeds ... \\
        "--config.eval.checkpoints=('net#0=$P?$C&consensus_seed=0','net#1=$P?$C&consensus_seed=1',)"
    python tools/seed_spread.py runs/seeds/results.json --baseline sift_ransac --baseline poselib
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import re
import sys
from pathlib import Path


def _paper_script():
    """scripts/paper.py as a module (its target columns and win rule)."""
    spec = importlib.util.spec_from_file_location(
        "fmat_paper_script", Path(__file__).resolve().parents[1] / "scripts" / "paper.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


_P = _paper_script()
TARGET_COLS, _num, _wins = _P.TARGET_COLS, _P.format_number, _P.wins  # the target columns and their win rule

_SEEDED = re.compile(r"^(?P<row>.+)#(?P<seed>\d+)$")


def seeded_rows(methods: dict) -> dict[str, list[tuple[int, str]]]:
    """``{row: [(seed, entry name), ...]}`` of the entries named ``<row>#<seed>``, seeds ascending."""
    out: dict[str, list[tuple[int, str]]] = {}
    for name in methods:
        m = _SEEDED.match(name)
        if m:
            out.setdefault(m["row"], []).append((int(m["seed"]), name))
    return {row: sorted(v) for row, v in out.items()}


def spread_lines(methods: dict, baselines: list[str]) -> list[str]:
    """Markdown lines: per seeded row, ``min – max`` of each target column over the seeds, then per
    baseline the number of seeds that beat it on each column and on all of them at once."""
    groups = seeded_rows(methods)
    if not groups:
        raise ValueError("no entries named '<row>#<seed>' in the results; name the seeded entries that way")
    missing = [b for b in baselines if b not in methods]
    if missing:
        raise ValueError(f"baseline rows {missing} are not in the results; rows: {sorted(methods)}")
    head = "| row | seeds | " + " | ".join(c for _, c, _ in TARGET_COLS) + " | all |"
    out = [head, "|---|---:|" + "---:|" * (len(TARGET_COLS) + 1)]
    for b in baselines:
        a = methods[b]["aggregate"]
        out.append(f"| {b} | – | " + " | ".join(_num(a.get(k)) for k, _, _ in TARGET_COLS) + " | |")
    for row, entries in groups.items():
        aggs = [methods[name]["aggregate"] for _, name in entries]
        cells = []
        for k, _, _ in TARGET_COLS:
            vals = [a.get(k) for a in aggs if a.get(k) is not None]
            cells.append(f"{_num(min(vals))} – {_num(max(vals))}" if vals else "–")
        out.append(f"| {row} | {len(entries)} | " + " | ".join(cells) + " | |")
        for b in baselines:
            ref = methods[b]["aggregate"]
            wins = [[_wins(a.get(k), ref.get(k), how) for k, _, how in TARGET_COLS] for a in aggs]
            cols = [f"{sum(w[j] for w in wins)}/{len(wins)}" for j in range(len(TARGET_COLS))]
            out.append(f"| … beats {b} on | | " + " | ".join(cols) + f" | {sum(all(w) for w in wins)}/{len(wins)} |")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("results", nargs="+", help="results.json of eval.py runs with '<row>#<seed>' entries")
    ap.add_argument("--baseline", action="append", default=None,
                    help="a row to compare with (repeatable; default sift_ransac)")
    ap.add_argument("--resolution", default=None, help="resolution key of results.json (default: each)")
    args = ap.parse_args(argv)
    baselines = args.baseline or ["sift_ransac"]
    for path in args.results:
        try:
            results = json.loads(Path(path).read_text())
            resolutions = results["resolutions"]
        except (OSError, ValueError, KeyError) as e:
            raise SystemExit(f"{path}: not an eval results.json ({e})") from None
        for res_name, res in resolutions.items():
            if args.resolution and res_name != args.resolution:
                continue
            print(f"\n{path} [{res_name}, {res.get('num_pairs')} pairs]\n")
            try:
                print("\n".join(spread_lines(res["methods"], baselines)))
            except ValueError as e:
                raise SystemExit(f"{path}: {e}") from None
    return 0


if __name__ == "__main__":
    sys.exit(main())
