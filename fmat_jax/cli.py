"""The ``fmat`` command: fundamental matrices for image pairs with a trained model, no training.

    fmat models                                          # the shipped models and their cards
    fmat estimate a.png b.png --model kitti --draw lines.png
    fmat estimate a.png b.png --json                     # one JSON object on stdout
    fmat estimate --pairs pairs.txt --out results.jsonl  # many pairs, resumable

``estimate`` prints F (3×3, ``x2ᵀ F x1 = 0`` in the pixels of the images as given, max-abs
normalized), the number of weighted matches behind it and the time. ``--pairs`` reads one pair per
line (``image1 image2``, whitespace separated, paths relative to the list file; ``#`` starts a
comment) and appends one JSON line per pair to ``--out``; a pair that cannot be read is reported
on stderr with the file and the reason, written as an ``"error"`` line and skipped. Run again, the
same command does only the pairs without a result (failed ones are retried).

Exit codes: 0 done; 1 some pairs of ``--pairs`` failed (the others are done); 2 bad usage, an
unreadable image or list, or an unknown model.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["main", "read_pair_list", "weighted_matches", "MIN_WEIGHTED_MATCHES"]

#: fewer matches with a non-zero weight than this and the estimate is flagged as not meaningful
#: (an 8-point fit needs 8; fewer leaves F undetermined)
MIN_WEIGHTED_MATCHES = 8


class UsageError(Exception):
    """A problem with what the user gave (exit code 2)."""


def _read_image(path: str | os.PathLike[str]) -> np.ndarray:
    from fmat_jax.data.features import read_gray

    p = Path(path)
    if not p.is_file():
        raise UsageError(f"{p}: no such image file")
    try:
        return read_gray(p)
    except (ValueError, OSError) as e:
        raise UsageError(f"{p}: cannot read as an image ({e})") from None


def read_pair_list(path: str | os.PathLike[str]) -> list[tuple[int, Path, Path]]:
    """``(line number, image1, image2)`` of a pair list (paths relative to the list's folder).

    Raises:
      UsageError: the file is missing, or a line does not hold exactly two paths (naming the line).
    """
    p = Path(path)
    if not p.is_file():
        raise UsageError(f"{p}: no such pair list")
    out = []
    for n, line in enumerate(p.read_text().splitlines(), 1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        parts = text.split()
        if len(parts) != 2:
            raise UsageError(f"{p}:{n}: expected two image paths 'image1 image2', found {len(parts)} field(s): "
                             f"{line!r}")
        out.append((n, *(Path(x) if Path(x).is_absolute() else p.parent / x for x in parts)))
    if not out:
        raise UsageError(f"{p}: no pairs (expected lines 'image1 image2')")
    return out


def weighted_matches(result: dict[str, np.ndarray]) -> int:
    """How many of the network's matches carry a non-zero weight in its F estimate (0 without matches)."""
    w = result.get("weights")
    return 0 if w is None else int(np.count_nonzero(np.asarray(w) > 0))


def _load(model: str, overrides: str, profile: str | None = None):
    from fmat_jax.inference import parse_overrides
    from fmat_jax.predict import load_predictor

    try:
        return load_predictor(model, overrides=parse_overrides(overrides, "--overrides") or None, profile=profile)
    except (ValueError, FileNotFoundError) as e:
        raise UsageError(str(e)) from None


def _estimate(predictor, img1: np.ndarray, img2: np.ndarray) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    t = time.perf_counter()
    res = predictor.predict_with_matches(img1, img2)
    ms = 1e3 * (time.perf_counter() - t)
    F = np.asarray(res["F"], np.float64)
    n = weighted_matches(res)
    record: dict[str, Any] = {
        "F": F.tolist() if np.all(np.isfinite(F)) else None,
        "weighted_matches": n,
        "time_ms": round(ms, 2),
        "size1": [int(img1.shape[1]), int(img1.shape[0])],
        "size2": [int(img2.shape[1]), int(img2.shape[0])],
    }
    warnings = []
    if not np.all(np.isfinite(F)):
        warnings.append("the estimate is not finite")
    if "effective_matches" in res:
        record["effective_matches"] = round(float(res["effective_matches"]), 1)
    if "roll_deg" in res:  # the roll search's choice (roll_search_deg)
        record["roll_deg"] = float(res["roll_deg"])
    if "weights" in res and (n < MIN_WEIGHTED_MATCHES or res.get("degenerate", False)):
        warnings.append(f"{n} weighted matches ({record.get('effective_matches', 0):.1f} effective, fewer than "
                        f"{MIN_WEIGHTED_MATCHES}): the estimate is not meaningful (identical, textureless or "
                        f"unrelated images?)")
    if warnings:
        record["warning"] = "; ".join(warnings)
    return record, res


def _draw(path: str, img1: np.ndarray, img2: np.ndarray, res: dict[str, np.ndarray], title: str) -> None:
    from fmat_jax import viz

    pts1 = pts2 = None
    if "weights" in res:
        order = np.argsort(-np.asarray(res["weights"]), kind="stable")
        keep = order[np.asarray(res["weights"])[order] > 0][:200]
        pts1, pts2 = np.asarray(res["pts1"])[keep], np.asarray(res["pts2"])[keep]
    F = np.asarray(res["F"], np.float64)
    viz.draw_epipolar_pair(img1, img2, pts1, pts2, F if np.all(np.isfinite(F)) else None, None, path=path,
                           title=title)


def _format_text(record: dict[str, Any], model: str, load_s: float) -> str:
    lines = [f"model: {model} (loaded in {load_s:.1f} s)"]
    if record["F"] is None:
        lines.append("F: not finite")
    else:
        lines.append("F (x2^T F x1 = 0, pixels of the images as given):")
        lines += ["  " + "  ".join(f"{v: .8e}" for v in row) for row in record["F"]]
    lines.append(f"weighted matches: {record['weighted_matches']}"
                 + (f" ({record['effective_matches']:.1f} effective)" if "effective_matches" in record else ""))
    if "roll_deg" in record:
        lines.append(f"roll search: image 2 rotated by {record['roll_deg']:g} degrees gave the most inliers")
    lines.append(f"time: {record['time_ms']:.1f} ms (the first pair includes compiling the network)")
    if "warning" in record:
        lines.append(f"warning: {record['warning']}")
    return "\n".join(lines)


def _cmd_models(args: argparse.Namespace) -> int:
    from fmat_jax import pretrained

    names = pretrained.names()
    if args.json:
        print(json.dumps({n: pretrained.card(n) for n in names}, indent=2))
        return 0
    if not names:
        print("no models are shipped with this installation")
        return 0
    width = max(len(n) for n in names)
    for n in names:
        c = pretrained.card(n)
        size = pretrained.size_bytes(n) / 1e6
        print(f"{n:<{width}}  {size:5.1f} MB  {c.get('summary', '')}  [licence: {c.get('license', 'unknown')}]")
        if c.get("profiles"):
            print(f"{'':<{width}}  profiles (--profile): {', '.join(sorted(c['profiles']))}")
    print("\nfmat models --json prints every card; fmat estimate IMG1 IMG2 --model NAME [--profile P] uses one.")
    return 0


def _done_keys(out: Path) -> tuple[set[tuple[str, str]], list[str]]:
    """Pairs with a result in ``out`` and the lines to keep (error lines are dropped: retried)."""
    done, keep = set(), []
    if not out.is_file():
        return done, keep
    for n, line in enumerate(out.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            print(f"{out}:{n}: not a JSON line (an interrupted write?); dropped, its pair is done again",
                  file=sys.stderr)
            continue
        if "error" in rec:
            continue
        done.add((rec.get("image1"), rec.get("image2")))
        keep.append(line)
    return done, keep


def _cmd_pairs(args: argparse.Namespace, predictor) -> int:
    from fmat_jax.io import atomic_write_bytes

    pairs = read_pair_list(args.pairs)
    if not args.out:
        raise UsageError("--pairs needs --out RESULTS.jsonl")
    out = Path(args.out)
    done, keep = _done_keys(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, "".join(k + "\n" for k in keep).encode())  # without the failed lines
    todo = [(n, a, b) for n, a, b in pairs if (str(a), str(b)) not in done]
    if done:
        print(f"{out}: {len(pairs) - len(todo)} of {len(pairs)} pairs already done; {len(todo)} to go", file=sys.stderr)
    failed = 0
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc="fmat estimate", unit="pair", file=sys.stderr)
    with out.open("a") as f:
        for n, a, b in todo:
            rec: dict[str, Any] = {"image1": str(a), "image2": str(b)}
            try:
                img1, img2 = _read_image(a), _read_image(b)
                r, _ = _estimate(predictor, img1, img2)
                rec.update(r)
            except (UsageError, ValueError) as e:
                failed += 1
                rec["error"] = f"{args.pairs}:{n}: {e}"
                print(f"skipped {args.pairs}:{n}: {e}", file=sys.stderr)
            f.write(json.dumps(rec) + "\n")
            f.flush()
            os.fsync(f.fileno())
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    print(f"{out}: {len(pairs) - failed} of {len(pairs)} pairs done, {failed} failed", file=sys.stderr)
    return 1 if failed else 0


def _cmd_estimate(args: argparse.Namespace) -> int:
    if args.pairs:
        if args.images:
            raise UsageError("give either two images or --pairs LIST, not both")
        if args.draw or args.json:
            raise UsageError("--draw and --json are for one pair; --pairs writes JSON lines to --out")
    elif len(args.images) != 2:
        raise UsageError(f"expected two images IMG1 IMG2 (or --pairs LIST), got {len(args.images)}")
    if not args.pairs:  # read the images before the (slower) model load, so a typo fails at once
        img1, img2 = _read_image(args.images[0]), _read_image(args.images[1])
    t = time.perf_counter()
    predictor = _load(args.model, args.overrides, args.profile)
    load_s = time.perf_counter() - t
    if args.pairs:
        return _cmd_pairs(args, predictor)
    record, res = _estimate(predictor, img1, img2)
    if args.draw:
        _draw(args.draw, img1, img2, res,
              f"fmat estimate --model {args.model}: epipolar lines of the best-weighted matches")
    if args.json:
        print(json.dumps({"image1": args.images[0], "image2": args.images[1], "model": args.model, **record}))
    else:
        print(_format_text(record, args.model, load_s))
        if args.draw:
            print(f"epipolar lines: {args.draw}")
    if "warning" in record:
        print(f"warning: {record['warning']}", file=sys.stderr)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fmat", description="Fundamental matrices from image pairs with a trained "
                                "fmat_jax model (no training needed: models ship with the package).")
    sub = p.add_subparsers(dest="command", required=True)
    m = sub.add_parser("models", help="list the shipped models")
    m.add_argument("--json", action="store_true", help="print every model card as JSON")
    m.set_defaults(func=_cmd_models)
    e = sub.add_parser("estimate", help="estimate F for one pair, or for a list of pairs")
    e.add_argument("images", nargs="*", metavar="IMG", help="two images: IMG1 IMG2 (x2^T F x1 = 0)")
    e.add_argument("--model", default="quickstart",
                   help="a shipped model (fmat models) or a run directory of train.py (default: quickstart)")
    e.add_argument("--overrides", default="", help="inference options 'field=value&...' "
                   "(fmat_jax.inference.INFERENCE_FIELDS), over the model card's defaults and --profile")
    e.add_argument("--profile", default=None, help="a named option set of the shipped model's card (fmat models "
                   "lists them, e.g. 'refined': the learned refiner's settings)")
    e.add_argument("--draw", metavar="PNG", help="write the epipolar-line picture of the pair here")
    e.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    e.add_argument("--pairs", metavar="LIST", help="a file of pairs, one 'image1 image2' per line")
    e.add_argument("--out", metavar="JSONL", help="with --pairs: results, one JSON line per pair (resumable)")
    e.add_argument("--quiet", action="store_true", help="with --pairs: no progress bar")
    e.set_defaults(func=_cmd_estimate)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except UsageError as e:
        print(f"fmat: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
