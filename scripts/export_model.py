"""Ship a trained run inside the package: ``fmat_jax/pretrained/<name>/`` (checkpoint + model card).

    python scripts/export_model.py runs/e2e_kitti_real kitti --card configs/cards/kitti.json
    python scripts/export_model.py runs/e2e_kitti_real kitti --card configs/cards/kitti.json \\
        --results kitti_test=runs/tables/kitti_test/results.json:kitti

Writes ``checkpoint/`` (parameters and the run's config only, no optimizer state:
``fmat_jax.checkpoint.export_inference_checkpoint``), ``card.json`` (the card file's fields, plus
``size_bytes``, the checkpoint's ``step`` and validation ``metrics``, and with ``--results`` the
measured rows: ``<test set>=<results.json>:<row name>[,<row name>...]``, every table column at
each resolution, the evaluation's date and machine) and ``README.md`` (the card for people).
Re-running it replaces the model; ``--results`` alone (without a run) updates the card's rows.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from fmat_jax import pretrained  # noqa: E402

_REQUIRED = ("summary", "training_data", "license", "recipe", "commands")
_COLUMNS = ("M_EC", "M_ED", "M_ED_median", "M_EA", "EA_coverage_points", "EA_coverage_pairs", "recall@0.01",
            "recall@0.02", "recall@0.05", "auc@5", "auc@10", "auc@20", "failed", "ms_per_pair")


def read_card(path: Path) -> dict:
    try:
        card = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: cannot read the card as JSON ({e})") from None
    missing = [k for k in _REQUIRED if k not in card]
    if missing:
        raise ValueError(f"{path}: the card needs {', '.join(missing)} (fields: {', '.join(_REQUIRED)})")
    check_profiles(card, str(path))
    return card


def check_profiles(card: dict, where: str) -> None:
    """``ValueError`` naming ``where`` unless the card's ``profiles`` map bare names to valid inference options
    (``fmat_jax.inference.InferenceOptions``, over the card's ``inference``)."""
    from fmat_jax.inference import InferenceOptions

    profiles = card.get("profiles", {})
    if not isinstance(profiles, dict):
        raise ValueError(f"{where}: profiles: expected an object of name -> options, got {type(profiles).__name__}")
    for name, opts in profiles.items():
        if not name.replace("_", "").isalnum() or not isinstance(opts, dict):
            raise ValueError(f"{where}: profiles: expected a bare name and an object of options, got {name!r}")
        InferenceOptions.from_overrides({**card.get("inference", {}), **opts}, f"{where}: profile {name!r}")


def result_rows(spec: str) -> tuple[str, dict]:
    """``set=results.json:row[,row]`` → ``(set, {"command"?, "written_utc", "machine", "rows": ...})``."""
    name, sep, rest = spec.partition("=")
    path, sep2, rows = rest.rpartition(":")
    if not sep or not sep2 or not name or not path or not rows:
        raise ValueError(f"--results: expected 'set=results.json:row[,row]', got {spec!r}")
    try:
        res = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"--results {spec!r}: cannot read {path} ({e})") from None
    out: dict = {"pairs": res.get("data", {}).get("num_pairs"), "written_utc": res.get("written_utc"),
                 "machine": res.get("machine", {}).get("cpu"), "rows": {}}
    for row in rows.split(","):
        for resolution, entry in res["resolutions"].items():
            if row not in entry["methods"]:
                raise ValueError(f"--results {spec!r}: no row {row!r} at {resolution} resolution in {path} "
                                 f"(rows: {sorted(entry['methods'])})")
            agg = entry["methods"][row]["aggregate"]
            out["rows"].setdefault(row, {})[resolution] = {k: agg[k] for k in _COLUMNS if k in agg}
    return name, out


def _fmt(v, pct=False) -> str:
    if v is None:
        return "–"
    return f"{100 * v:.1f}%" if pct else f"{v:.3g}"


def card_markdown(name: str, card: dict) -> str:
    lines = [f"# `{name}`", "", card["summary"], "",
             f"- **Training data**: {card['training_data']}",
             f"- **Licence of the weights**: {card['license']}",
             f"- **Model**: {card.get('model', '')}, input "
             f"{card.get('input_size') or 'the images as given'} (H, W); "
             f"{card.get('size_bytes', 0) / 1e6:.2f} MB",
             f"- **Recipe**: {card['recipe']}",
             f"- **Inference defaults**: `{json.dumps(card.get('inference', {}))}`"
             + (f" ({card['inference_note']})" if card.get("inference_note") else ""),
             *(["- **Profiles** (`fmat estimate --profile NAME`, `load_predictor(name, profile=NAME)`; over the "
                "defaults): " + "; ".join(f"`{k}`: `{json.dumps(v)}`" for k, v in card["profiles"].items())]
               if card.get("profiles") else []),
             f"- **Checkpoint**: step {card.get('step')}; validation during training ("
             + ("model-input pixels, the trained head" if card.get("input_size") else "the images' pixels")
             + f"): {json.dumps(card.get('val_metrics', {}))}",
             "", "Trained and exported with:", "", "```bash", *card["commands"], "```", ""]
    for test_set, r in card.get("results", {}).items():
        lines += [f"## Measured on `{test_set}` ({r.get('pairs')} pairs; {r.get('written_utc')}, {r.get('machine')})",
                  ""]
        if r.get("command"):
            lines += ["```bash", r["command"], "```", ""]
        lines += ["| row | resolution | M_ED median | M_ED mean | M_EA ° | EA cov. | R@.01 | R@.02 | R@.05 | AUC@10 "
                  "| ms/pair |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for row, by_res in r["rows"].items():
            for res, a in by_res.items():
                lines.append(f"| {row} | {res} | {_fmt(a.get('M_ED_median'))} | {_fmt(a.get('M_ED'))} | "
                             f"{_fmt(a.get('M_EA'))} | {_fmt(a.get('EA_coverage_points'), True)} | "
                             f"{_fmt(a.get('recall@0.01'))} | {_fmt(a.get('recall@0.02'))} | "
                             f"{_fmt(a.get('recall@0.05'))} | {_fmt(a.get('auc@10'))} | {_fmt(a.get('ms_per_pair'))} |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", nargs="?", help="the run directory to ship (omit with --update to only refresh rows)")
    ap.add_argument("name", help="the shipped model's name (a bare word)")
    ap.add_argument("--card", type=Path, help="JSON with the card's fields (summary, training_data, license, ...)")
    ap.add_argument("--results", action="append", default=[], help="set=results.json:row[,row] (repeatable)")
    ap.add_argument("--results_command", action="append", default=[],
                    help="set=command: the command that regenerates that set's table (repeatable)")
    args = ap.parse_args(argv)
    from fmat_jax.checkpoint import export_inference_checkpoint, restore_for_inference

    name = args.name
    if not name.replace("_", "").isalnum():
        print(f"export_model: error: name {name!r}: expected letters, digits and '_'", file=sys.stderr)
        return 2
    target = pretrained.ROOT / name
    try:
        if args.run:
            card = read_card(args.card) if args.card else None
            if card is None:
                raise ValueError("a new export needs --card")
            tmp = pretrained.ROOT / f".{name}.tmp"
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir(parents=True)
            export_inference_checkpoint(args.run, tmp / "checkpoint")
            _, meta = restore_for_inference(tmp / "checkpoint")
            cfg = meta["config"]
            head = f" ({cfg['model'].get('head')} head)" if "head" in cfg["model"] else ""
            size = cfg["data"].get("image_size")  # a refiner has none: it runs on the images as given
            card.update(model=cfg["model"]["name"] + head,
                        input_size=list(size) if size else None, step=meta.get("step"),
                        val_metrics={k: round(float(v), 6) for k, v in (meta.get("metrics") or {}).items()})
        else:
            if not (target / "card.json").is_file():
                raise ValueError(f"{target} is not a shipped model; give the run directory to export it")
            tmp = None
            card = json.loads((target / "card.json").read_text())
            check_profiles(card, str(target / "card.json"))
        commands = dict(c.partition("=")[::2] for c in args.results_command)
        for spec in args.results:
            test_set, rows = result_rows(spec)
            if test_set in commands:
                rows["command"] = commands[test_set]
            card.setdefault("results", {})[test_set] = rows
        root = tmp if tmp is not None else target
        card["size_bytes"] = sum(p.stat().st_size for p in (root / "checkpoint").rglob("*") if p.is_file())
        (root / "card.json").write_text(json.dumps(card, indent=2) + "\n")
        (root / "README.md").write_text(card_markdown(name, card))
        if tmp is not None:
            shutil.rmtree(target, ignore_errors=True)
            tmp.rename(target)
    except (ValueError, FileNotFoundError) as e:
        if args.run:  # nothing half-written stays inside the package
            shutil.rmtree(pretrained.ROOT / f".{name}.tmp", ignore_errors=True)
        print(f"export_model: error: {e}", file=sys.stderr)
        return 2
    print(f"{target}: {card['size_bytes'] / 1e6:.2f} MB, step {card.get('step')}; "
          f"cards: {', '.join(pretrained.names())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
