"""The paper's experimental section on the embedded synthetic benchmark: one command per table.

    python scripts/paper.py stereo          # train every row of Table 1 on kitti_stereo, then evaluate
    python scripts/paper.py odometry        # the same on kitti_odometry (F varies pair to pair)
    python scripts/paper.py tum             # the same on tum_indoor (640x480, indoor, hand-held)
    python scripts/paper.py walkaround      # E2E-w8pt and SIFT+PointCN on walkaround (object photo pairs)
    python scripts/paper.py photos          # SIFT+PointCN on walkaround + tum_indoor mixed
    python scripts/paper.py generalization  # the stereo models on the odometry test set, and the reverse
    python scripts/paper.py realdata        # every trained model on the 30 real photograph pairs (synthetic
                                            # training only)
    python scripts/paper.py tum_rich        # the tum recipe on tum_indoor_rich (photograph-like textures)
    python scripts/paper.py all             # stereo, odometry, generalization, tum, walkaround, photos,
                                            # tum_rich, realdata
    python scripts/paper.py report --out DIR   # DIR/README.md (default runs/paper/report): target checks,
                                               # tables, figures
    python scripts/paper.py odometry tum report   # several, in the order given
    python scripts/paper.py stereo --dry_run   # print the commands, run nothing
    python scripts/paper.py all --train_only   # train (or resume) every table's runs, evaluate nothing
    python scripts/paper.py tum --rows e2e_w8pt_long_ft2x_cons,e2e_w8pt_long_ft2x+cons
                                            # only those rows (and the runs they start from), evaluated
                                            # beside the classical rows into runs/paper/tum/eval_rows
    python scripts/paper.py tum --rows e2e_w8pt_long_ft2x_cons --test_seed 1
                                            # the same rows on a second synthetic test set (data.seed=1)

Every step is the documented ``train.py`` / ``eval.py`` command (printed before it runs), so
any row can be re-run by hand. Runs live in ``runs/paper/<table>/<row>``; an interrupted table
continues where it stopped when the same command is run again (train.py resumes from the last
checkpoint; a finished run is not trained again, and an evaluation is redone when it lacks a row
of the table, or with ``--reeval``).
The experiments are configs: ``configs/paper/<table>.py`` holds a table's world, rows and
training steps (hours of 2-core CPU in all; see docs/RESULTS.md for the times) and its
``get_config(row)``; ``configs/paper/__init__.py`` explains the row names.
"""

# about 540 lines: the runner (train, evaluate, resume) and the report (targets, tables, figures)
# of every table; the experiments themselves are configs/paper/
from __future__ import annotations

import argparse
import json
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # configs/ is a top-level folder, not part of the package
    sys.path.insert(0, str(ROOT))
REALDATA = ROOT.parent / "shared" / "realdata" / "pairs.jsonl"

from configs import paper as paper_configs  # noqa: E402
from configs.paper.common import run_dir  # noqa: E402

# the tables' worlds, rows and steps: configs/paper/<table>.py
TABLES = paper_configs.tables()


def _fmt(value) -> str:
    if isinstance(value, tuple):
        return "(" + ",".join(repr(v) for v in value) + ",)" if value else "()"
    return str(value)


def _flags(overrides: dict) -> list[str]:
    return [f"--config.{k}={_fmt(v)}" for k, v in overrides.items()]


def trained_steps(workdir: Path) -> int | None:
    """Steps a run reached, from its train_summary.json (None: no summary, or unreadable)."""
    try:
        return int(json.loads((workdir / "train_summary.json").read_text())["step"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _done(workdir: Path, steps: int) -> bool:
    done = trained_steps(workdir)
    return done is not None and done >= steps


def evaluated_rows(results_json: Path) -> set[str]:
    """Method names present in every resolution of an eval.py results.json (empty if unreadable)."""
    try:
        res = json.loads(results_json.read_text())["resolutions"]
        return set.intersection(*(set(r["methods"]) for r in res.values())) if res else set()
    except (OSError, ValueError, KeyError, TypeError):
        return set()


def py_literal(value) -> str:
    """``value`` (dicts, tuples, lists, strings, numbers, bools) as a Python literal with double-quoted
    strings, so that a shell-quoted command line stays readable (``ast.literal_eval`` reads it back)."""
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, dict):
        return "{" + ", ".join(f"{py_literal(k)}: {py_literal(v)}" for k, v in value.items()) + "}"
    if isinstance(value, (tuple, list)):
        inner = ", ".join(py_literal(v) for v in value)
        return f"({inner},)" if isinstance(value, tuple) and len(value) == 1 else (
            f"({inner})" if isinstance(value, tuple) else f"[{inner}]")
    return repr(value)


class Runner:
    """Runs (or, ``dry_run``, prints) the ``train.py`` / ``eval.py`` commands of the tables; ``log``
    keeps each command's time."""

    def __init__(self, dry_run: bool, reeval: bool, python: str, train_only: bool = False):
        self.dry_run, self.reeval, self.python, self.train_only = dry_run, reeval, python, train_only
        self.log = []

    def sh(self, args: list[str]) -> None:
        print("\n$ " + " ".join(shlex.quote(a) for a in args), flush=True)
        if self.dry_run:
            return
        t0 = time.time()
        subprocess.run(args, cwd=ROOT, check=True)
        self.log.append((" ".join(args[:4]), time.time() - t0))
        print(f"[paper] {time.time() - t0:.0f} s", flush=True)

    def train(self, table: str, row: str) -> Path:
        wd = run_dir(table, row)
        steps = TABLES[table].steps[row]
        if _done(ROOT / wd, steps):
            print(f"[paper] {wd}: trained to {steps} steps already", flush=True)
            return wd
        self.sh([self.python, "train.py", f"--config={TABLES[table].config_of(row)}", f"--workdir={wd}",
                 *_flags(TABLES[table].train_overrides(row))])
        return wd

    def evaluate(self, config: str, out: Path, checkpoints: list[tuple[str, Path | dict]], overrides: dict,
                 manifest: Path | None = None, classical: bool = True) -> None:
        rj = ROOT / out / "results.json"
        if rj.is_file() and not self.reeval:
            have = evaluated_rows(rj)
            missing = [n for n, _ in checkpoints if n not in have]
            if not missing:
                print(f"[paper] {out}: evaluated already (--reeval to redo)", flush=True)
                return
            print(f"[paper] {out}: rows {missing} are not in its results.json: evaluating again", flush=True)
        # eval.checkpoints entries as dicts (ml_collections reads the tuple with ast.literal_eval)
        ck = py_literal(tuple({"name": n, **(e if isinstance(e, dict) else {"path": str(e)})} for n, e in checkpoints))
        if not checkpoints:
            print(f"[paper] {out}: no trained run to evaluate, skipped", flush=True)
            return
        args = [self.python, "eval.py", f"--config={config}", "--only_checkpoints", f"--out={out}",
                *_flags(overrides), f"--config.eval.checkpoints={ck}"]
        if not classical:
            args.append("--config.eval.classical=()")
        if manifest is not None:
            args.append(f"--manifest={manifest}")
        self.sh(args)

    def table(self, table: str, names: list[str] | None = None, test_seed: int | None = None) -> None:
        """Train and evaluate a table: every row into ``eval_test``, or (``names``) only those rows
        and the runs they start from, evaluated beside the classical rows into ``eval_rows``.
        ``test_seed``: evaluate on the synthetic set of that ``data.seed`` instead (a second test
        set; training stays on the table's seed 0), into ``eval_test_seed<N>`` / ``eval_rows_seed<N>``."""
        rows = list(TABLES[table].steps) if names is None else TABLES[table].rows_needed(names)
        for row in rows:
            self.train(table, row)
        if self.train_only:
            print(f"[paper] {table}: --train_only, not evaluated", flush=True)
            return
        checkpoints = TABLES[table].eval_rows()
        if names is not None:
            checkpoints = [(n, dict(checkpoints)[n]) for n in names]
        out = ("eval_test" if names is None else "eval_rows") + ("" if test_seed is None else f"_seed{test_seed}")
        data = TABLES[table].data_overrides() | ({} if test_seed is None else {"data.seed": test_seed})
        self.evaluate("configs/quickstart.py", Path("runs/paper") / table / out, checkpoints, data)

    def generalization(self) -> None:
        for src, dst in (("stereo", "odometry"), ("odometry", "stereo")):
            rows = [r for r in TABLES[src].steps if trained_steps(ROOT / run_dir(src, r)) is not None]
            # the target table's classical rows are the same pairs: not recomputed here
            self.evaluate("configs/quickstart.py", Path("runs/paper/generalization") / f"{src}_to_{dst}",
                          [(r, run_dir(src, r)) for r in rows], TABLES[dst].data_overrides(), classical=False)

    def realdata(self) -> None:
        # every trained run, and the test-time rows of a table (another input size or head)
        ck = [(f"{t}/{name}", entry) for t, table in TABLES.items() for name, entry in table.eval_rows()
              if trained_steps(ROOT / run_dir(t, table.source_row(name))) is not None]
        # the PriorF row comes from the stereo training set; native resolution only (the 416x128
        # "input" table would squash these 4:3 and 3:2 photographs), 2 pairs of pictures
        self.evaluate("configs/quickstart.py", Path("runs/paper/realdata"), ck,
                      {**TABLES["stereo"].data_overrides(), "eval.resolutions": ("native",), "eval.num_pictures": 2},
                      manifest=REALDATA)


# ----------------------------------------------------------------------------- report

TARGET_COLS = (("M_ED_median", "M_ED med (px²)", "lower"), ("M_ED", "M_ED mean (px²)", "lower"),
               ("M_EA", "M_EA (°)", "lower"), ("EA_coverage_points", "EA cov. points", "higher_eq"),
               ("recall@0.01", "Recall@.01", "higher"), ("recall@0.05", "Recall@.05", "higher"))


def format_number(v) -> str:
    """A table cell: 3 significant digits (whole numbers from 1000), "–" for None, "nan"."""
    if v is None:
        return "–"
    v = float(v)
    if v != v:
        return "nan"
    return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"


def wins(a, b, how: str) -> bool:
    """Whether ``a`` meets a target column's rule ``how`` against ``b`` (NaN or None never does)."""
    if a is None or b is None or a != a or b != b:
        return False
    return a < b if how == "lower" else (a >= b if how == "higher_eq" else a > b)


def compare_rows(methods: dict, mine: str, ref: str) -> list[str]:
    """Cells ``value vs ref ✓/✗`` for each target column (✓: ``mine`` meets the target against ``ref``)."""
    a, b = methods[mine]["aggregate"], methods[ref]["aggregate"]
    return [f"{format_number(a.get(k))} vs {format_number(b.get(k))} "
            + ("✓" if wins(a.get(k), b.get(k), how) else "✗") for k, _, how in TARGET_COLS]


def e2e_rows(methods: dict, subpix: bool = False) -> list[str]:
    """The end-to-end rows (``e2e*`` or ``<table>/e2e*``, not the l_e ablation) of a results table;
    ``subpix``: instead the ``+sub`` rows (the network followed by the classical sub-pixel refinement
    on the images, ``configs.paper.common.SUBPIX``), which are kept apart from the network's own rows."""
    return [n for n, e in methods.items() if e.get("kind") == "learned"
            and n.split("/")[-1].startswith("e2e") and n.split("/")[-1] != "e2e_no_le"
            and ("+sub" in n) == subpix]


def best_e2e(methods: dict, subpix: bool = False) -> str | None:
    """The end-to-end row (``subpix``: ``+sub`` row) of lowest median M_ED (None: there is none)."""
    e2e = e2e_rows(methods, subpix)
    return min(e2e, key=lambda n: methods[n]["aggregate"].get("M_ED_median", float("inf"))) if e2e else None


def target_lines(results: dict) -> list[str]:
    """The targets (TARGET_COLS), checked pair by pair of rows on each resolution of one results.json."""
    out = []
    for resolution, res in results["resolutions"].items():
        methods = res["methods"]
        best = best_e2e(methods)
        if best is None or "sift_ransac" not in methods:
            continue
        pairs = [(best, "sift_ransac", "best E2E vs SIFT+RANSAC")]
        # any other end-to-end row that meets every target against SIFT+RANSAC on its own
        pairs += [(n, "sift_ransac", "E2E row winning every column vs SIFT+RANSAC") for n in e2e_rows(methods)
                  if n != best and all(c.endswith("✓") for c in compare_rows(methods, n, "sift_ransac"))]
        pairs += [(best, "sift_magsac", "best E2E vs SIFT+MAGSAC++")] if "sift_magsac" in methods else []
        best_sub = best_e2e(methods, subpix=True)
        pairs += [(best_sub, "sift_ransac", "best E2E + sub-pixel refinement vs SIFT+RANSAC")] if best_sub else []
        deepfs = [n for n in ("deepf", "deepf_le") if n in methods]
        if deepfs:
            best_df = min(deepfs, key=lambda n: methods[n]["aggregate"].get("M_ED_median", float("inf")))
            pairs.append((best, best_df, "best E2E vs best DeepF"))
            if "e2e" in methods and "deepf" in methods:
                pairs.append(("e2e", "deepf", "paper E2E vs paper DeepF"))
        pairs += [("e2e", "e2e_no_le", "l_e: E2E vs E2E without l_e")] if {"e2e", "e2e_no_le"} <= set(methods) else []
        pairs += [("deepf_le", "deepf", "l_e: DeepF + l_e vs DeepF")] if {"deepf", "deepf_le"} <= set(methods) else []
        magsac = f"{best}+MAGSAC"
        if magsac in methods:
            pairs.append((magsac, "sift_ransac", "best E2E's matches + MAGSAC++ vs SIFT+RANSAC"))
        out += [f"**{resolution}** ({res.get('num_pairs')} pairs; best E2E by M_ED median: `{best}`)", "",
                "| comparison | rows | " + " | ".join(c for _, c, _ in TARGET_COLS) + " |",
                "|---|---|" + "---|" * len(TARGET_COLS)]
        for mine, ref, title in pairs:
            out.append(f"| {title} | `{mine}` vs `{ref}` | " + " | ".join(compare_rows(methods, mine, ref)) + " |")
        out.append("")
        by_ref: dict[str, list[str]] = {}
        for mine, ref, _ in pairs:
            by_ref.setdefault(ref, []).append(mine)
        for ref, mine in by_ref.items():  # how sure each comparison above is, one table per reference
            out += paired_lines(res, mine, ref)
    return out


def paired_lines(res: dict, rows: list[str], ref: str) -> list[str]:
    """How sure each of ``rows``' wins and losses against ``ref`` is: a paired bootstrap over the
    pairs of the table (fmat_jax.compare), from the per-pair rows of results.json; [] without them."""
    methods = res["methods"]
    rows = list(dict.fromkeys(r for r in rows if r in methods))
    if not rows or ref not in methods or any("pairs" not in methods[n] for n in [*rows, ref]):
        return []
    from fmat_jax import compare

    return compare.format_paired(compare.compare_results(res, ref, rows=rows), ref) + [""]


COMPACT_COLS = (("M_EC", "M_EC"), ("M_ED", "M_ED"), ("M_ED_median", "M_ED med"), ("M_EA", "M_EA"),
                ("EA_coverage_points", "EA cov. pts"), ("EA_coverage_pairs", "EA cov. pairs"),
                ("NSGD_median", "NSGD med"), ("recall@0.01", "R@.01"), ("recall@0.05", "R@.05"),
                ("auc@5", "AUC@5"), ("failures", "fail"), ("ms_per_pair", "ms/pair"))


def compact_table(results: dict, resolution: str, rows: list[str] | None = None) -> list[str]:
    """Table 1 with the columns that separate methods, as markdown lines (rows: all by default)."""
    methods = results["resolutions"][resolution]["methods"]
    rows = [r for r in (rows or list(methods)) if r in methods]
    out = ["| method | " + " | ".join(c for _, c in COMPACT_COLS) + " |",
           "|---|" + "---:|" * len(COMPACT_COLS)]
    for name in rows:
        a = methods[name]["aggregate"]
        cells = []
        for k, _ in COMPACT_COLS:
            v = a.get(k)
            if k.startswith("EA_coverage") and v is not None:
                cells.append(f"{100 * v:.0f}%")
            elif k == "failures" and v is not None:
                cells.append(str(int(v)))
            elif k == "ms_per_pair" and methods[name].get("kind") in ("prior", "groundtruth"):
                cells.append("–")
            else:
                cells.append(format_number(v))
        out.append(f"| {name} | " + " | ".join(cells) + " |")
    return out


def per_set_table(results: dict, resolution: str = "native") -> list[str]:
    """M_ED median, M_EA and recall@.05 of every method on each image set of a results.json, as
    markdown lines. The set of a pair is the first path component of its label (``set/img1 | ...``),
    which is how the real-pair manifest is laid out; [] when there is only one set."""
    import numpy as np

    methods = results["resolutions"][resolution]["methods"]
    sets = sorted({p["label"].split("/")[0] for m in methods.values() for p in m.get("pairs", [])
                   if "/" in p.get("label", "")})
    if len(sets) < 2:
        return []
    out = ["| method | " + " | ".join(f"{s}: M_ED med | M_EA | R@.05 | fail" for s in sets) + " |",
           "|---|" + "---:|---:|---:|---:|" * len(sets)]
    for name, m in methods.items():
        cells = []
        for st in sets:
            prs = [p for p in m.get("pairs", []) if p.get("label", "").split("/")[0] == st]
            ok = [p for p in prs if not p.get("failed")]
            med = float(np.median([p["M_ED"] for p in ok])) if ok else None
            ea = [p["M_EA"] for p in ok if p.get("M_EA") is not None and p["M_EA"] == p["M_EA"]]
            rec = sum(1 for p in prs if not p.get("failed") and p["NSGD"] < 0.05) / len(prs) if prs else None
            mean_ea = float(np.mean(ea)) if ea else None
            cells += [format_number(med), format_number(mean_ea), format_number(rec), str(len(prs) - len(ok))]
        out.append(f"| {name} | " + " | ".join(cells) + " |")
    return out


def _val_curves(table: str, path: Path, root: Path = ROOT) -> bool:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    drawn = False
    for row in TABLES[table].steps:
        mpath = root / run_dir(table, row) / "metrics.jsonl"
        if not mpath.is_file():
            continue
        recs = [json.loads(line) for line in mpath.read_text().splitlines() if line.strip()]
        val = [r for r in recs if "val/M_ED_median" in r]
        if val:
            x = [TABLES[table].start_step(row) + r["step"] for r in val]
            axes[0].semilogy(x, [r["val/M_ED_median"] for r in val], "o-", label=row)
            axes[1].plot(x, [r["val/recall@0.05"] for r in val], "o-", label=row)
            drawn = True
    if not drawn:
        plt.close(fig)
        return False
    # a fine-tune row's curve starts where its source's training ended
    xlabel = "training step (a fine-tune continues at its source's last step)"
    axes[0].set(xlabel=xlabel, ylabel="val M_ED median (px², run's input size)", title=f"{table}: validation M_ED")
    axes[1].set(xlabel=xlabel, ylabel="val recall@0.05", title=f"{table}: validation recall", ylim=(0, 1.02))
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def _small_copy(src: Path, dst: Path, width: int = 1400) -> None:
    import cv2

    img = cv2.imread(str(src), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"cannot read picture {src}")
    if img.shape[1] > width:
        img = cv2.resize(img, (width, round(img.shape[0] * width / img.shape[1])), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(dst), img, [cv2.IMWRITE_JPEG_QUALITY, 70])


# epipolar-line pictures copied into the report (first test pair, native): the first three present
# of SIFT+RANSAC, the table's best E2E row (best_e2e), then these
PICTURE_ROWS = ("sift_ransac", "e2e_w8pt_ft3x_long", "e2e_w8pt_ft3x", "e2e_w8pt_long_ft2x", "e2e_w8pt_ft2x",
                "walkaround/e2e_w8pt", "walkaround/sift_pointcn", "odometry/e2e_w8pt_ft2x", "sift_pointcn",
                "odometry/sift_pointcn")


def _steps_cell(root: Path, table: str, row: str) -> str:
    """```row` N`` (steps trained, from its train_summary.json; a fine-tune row names its source),
    or the planned budget marked "not trained yet"."""
    planned, fine_tunes = TABLES[table].steps[row], TABLES[table].fine_tunes
    done = trained_steps(root / run_dir(table, row))
    if done is None:
        return f"`{row}` {planned} (not trained yet)"
    extra = f" after `{fine_tunes[row].source}`, at {fine_tunes[row].factor}x" if row in fine_tunes else ""
    return f"`{row}` {done}{extra}" + ("" if done >= planned else f" (of {planned} planned)")


def evaluated_line(results: dict, path: Path) -> str:
    """When and on what machine an evaluation ran (``results.json``'s ``written_utc`` / ``machine``;
    older files lack them: then the file's modification time, said as such)."""
    m = results.get("machine")
    where = (f" on {m.get('backend')} ({m.get('devices')} device(s), {m.get('cpu_count')} CPU cores"
             + (f" of {m['cpu']}" if m.get("cpu") else "") + f", jax {m.get('jax')})" if isinstance(m, dict) else "")
    if results.get("written_utc"):
        return f"Evaluated {results['written_utc']}{where}."
    mtime = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(path.stat().st_mtime))
    return f"Evaluated before dates were recorded (results.json modified {mtime})."


def report(root: Path = ROOT, out: Path | None = None) -> Path:
    """Write ``<out>/README.md`` (target checks + every results.md) and its figures.

    Reads ``<root>/runs/paper/...``; writes to ``out`` (default ``<root>/runs/paper/report``).
    """
    import shutil

    out = Path(out) if out is not None else root / "runs" / "paper" / "report"
    title = "# The paper's experiments on the synthetic benchmark (generated)"
    readme = out / "README.md"
    if readme.is_file() and readme.read_text().startswith(title):  # a folder this function wrote
        for stale in [*out.glob("*.jpg"), *out.glob("*.png")]:
            stale.unlink()  # figures of an earlier report must not linger
    out.mkdir(parents=True, exist_ok=True)
    lines = [title, "",
             "Written by `python scripts/paper.py report` from the runs of `python scripts/paper.py all`; "
             "see `docs/RESULTS.md` for the discussion. ✓ = the target holds (lower M_ED / M_EA, EA coverage "
             "at least as high, higher recall).", ""]
    evals = [(t, root / "runs" / "paper" / t / "eval_test") for t in TABLES]
    evals += [(f"generalization: {p.name}", p) for p in sorted((root / "runs/paper/generalization").glob("*"))]
    evals += [("realdata", root / "runs" / "paper" / "realdata")]
    for title, d in evals:
        rj = d / "results.json"
        if not rj.is_file():
            lines += [f"## {title}", "", f"Not evaluated yet ({d.relative_to(root)} has no results.json).", ""]
            continue
        results = json.loads(rj.read_text())
        key = title.replace("generalization: ", "gen_")
        lines += [f"## {title}", "", evaluated_line(results, rj), ""]
        if title in TABLES:
            steps = ", ".join(_steps_cell(root, title, r) for r in TABLES[title].steps)
            lines += [f"Training steps (batch 8): {steps}", ""]
            lines += ["Targets:", ""] + target_lines(results)
        for resolution in results["resolutions"]:
            lines += [f"Table 1, {resolution} resolution "
                      f"({results['resolutions'][resolution].get('num_pairs')} pairs):", ""]
            lines += compact_table(results, resolution) + [""]
            by_set = per_set_table(results, resolution)
            if by_set:
                lines += [f"Per image set ({resolution}; M_EA over the pairs with EA-inliers, failures left out "
                          "of M_ED and M_EA, counted in R@.05):", ""] + by_set + [""]
        if title in TABLES:
            if _val_curves(title, out / f"{key}_val_curves.png", root):
                lines += [f"![validation curves]({key}_val_curves.png)", ""]
        for resolution in results["resolutions"]:
            rc = d / f"recall_{resolution}.png"
            if rc.is_file():
                shutil.copyfile(rc, out / f"{key}_recall_{resolution}.png")
                lines += [f"![recall {resolution}]({key}_recall_{resolution}.png)", ""]
        shown = 0
        native = results["resolutions"].get("native", {}).get("methods", {})
        best = best_e2e(native)
        for row in dict.fromkeys(["sift_ransac", *([best] if best else []), *PICTURE_ROWS]):
            pic = d / "pictures" / "native" / f"pair000_{re.sub(r'[^A-Za-z0-9_.+-]', '_', row)}.png"
            if pic.is_file() and shown < 3:
                name = f"{key}_{pic.stem}.jpg"
                _small_copy(pic, out / name, width=800)
                lines += [f"![epipolar lines of {row}, first test pair]({name})", ""]
                shown += 1
        md = (d / "results.md").read_text().replace("\n# ", "\n### ").replace("\n## ", "\n#### ")
        lines += ["<details><summary>full tables (results.md)</summary>", "",
                  md.replace("# Evaluation", "### Evaluation", 1), "", "</details>", ""]
    path = out / "README.md"
    path.write_text("\n".join(lines))
    print(f"wrote {path}")
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("what", nargs="+", choices=[*TABLES, "generalization", "realdata", "all", "report"],
                   help="tables / steps to run, in this order ('all': every one but report)")
    p.add_argument("--dry_run", action="store_true", help="print the commands, run nothing")
    p.add_argument("--reeval", action="store_true", help="evaluate again even where results.json exists")
    p.add_argument("--python", default=sys.executable, help="interpreter for train.py / eval.py")
    p.add_argument("--rows", type=lambda v: [r for r in v.split(",") if r],
                   help="comma-separated rows of the named table(s): train only those (and the runs they "
                        "start from), evaluate them beside the classical rows into runs/paper/<table>/eval_rows")
    p.add_argument("--test_seed", type=int, default=None,
                   help="evaluate the named table(s) on the synthetic set of this data.seed (a second test "
                        "set; training is unchanged) into runs/paper/<table>/eval_test_seed<N> (eval_rows_seed<N>)")
    p.add_argument("--out", type=Path, default=None,
                   help="report: the folder to write README.md and its figures to (default runs/paper/report)")
    p.add_argument("--train_only", action="store_true",
                   help="train (or resume) the rows of the named table(s) and evaluate nothing: a long "
                        "table's runs can be trained over several invocations and evaluated afterwards")
    a = p.parse_args(argv)
    r = Runner(a.dry_run, a.reeval, a.python, a.train_only)
    todo = []
    for what in a.what:
        todo += (["stereo", "odometry", "generalization", "tum", "walkaround", "photos", "tum_rich", "realdata"]
                 if what == "all" else [what])
    if a.train_only:
        if any(w == "report" for w in todo):
            p.error("--train_only trains tables; 'report' reads evaluations: run it without --train_only")
        todo = [w for w in todo if w in TABLES]  # generalization / realdata only evaluate
    if a.test_seed is not None and (a.test_seed <= 0 or any(w not in TABLES for w in todo)):
        p.error(f"--test_seed needs a seed > 0 (0 is the tables' own set) and only tables ({', '.join(TABLES)}), "
                f"got {a.test_seed} for {a.what}")
    if a.rows is not None:
        if not a.rows or any(w not in TABLES for w in todo):
            p.error(f"--rows needs row names and only tables ({', '.join(TABLES)}), got {a.what}")
        for what in todo:
            try:
                TABLES[what].rows_needed(a.rows)
            except ValueError as e:
                p.error(str(e))
    for what in todo:
        if what == "report":
            report(out=a.out)
        elif what in TABLES:
            r.table(what, a.rows, a.test_seed)
        else:
            getattr(r, what)()
    for cmd, secs in r.log:
        print(f"[paper] {secs:7.0f} s  {cmd}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
