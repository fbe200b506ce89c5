"""Evaluate a trained run against the classical baselines, a constant prior F and the ground truth.

    python eval.py --config configs/quickstart.py
    python eval.py --config configs/quickstart.py --workdir runs/quickstart --manifest $FMAT_REALDATA/pairs.jsonl
    python eval.py --config configs/e2e_kitti.py --num_pairs 50 --config.eval.resolutions='("native",)'

Writes ``results.md``, ``results.json`` (every pair's metrics) and ``pictures/`` to ``--out``
(default ``<workdir>/eval_<split or manifest name>``) and prints the tables. ``--workdir``
defaults to ``runs/<config file name>``, as for train.py; a workdir without a checkpoint is
evaluated with the non-learned rows only. See ``fmat_jax/evaluation/`` for the rows and metrics.
"""

from __future__ import annotations

import logging
from pathlib import Path

from absl import app, flags
from absl import logging as absl_logging
from ml_collections import config_flags

from fmat_jax import evaluation

FLAGS = flags.FLAGS
config_flags.DEFINE_config_file(
    "config", "configs/quickstart.py", "Path of a configs/<name>.py file.", lock_config=True
)
flags.DEFINE_string("workdir", None, "Run directory to evaluate; default runs/<config name>.")
flags.DEFINE_string("manifest", None, "Evaluate the pairs of this pairs.jsonl instead of the config's split.")
flags.DEFINE_string("out", None, "Output folder; default <workdir>/eval_<split or manifest name>.")
flags.DEFINE_bool("only_checkpoints", False, "Evaluate only the runs of config.eval.checkpoints (no --workdir row).")
flags.DEFINE_integer("num_pairs", None, "Evaluate only the first N pairs (overrides config.eval.num_pairs; 0 = all).")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    absl_logging.set_verbosity(absl_logging.WARNING)  # orbax logs every file it reads at INFO
    name = Path(flags.FLAGS["config"].config_filename).stem
    workdir = None if FLAGS.only_checkpoints else FLAGS.workdir or str(Path("runs") / name)
    if workdir is None and FLAGS.out is None:
        raise app.UsageError("--only_checkpoints needs --out (there is no workdir to write into)")
    evaluation.evaluate(FLAGS.config, workdir, run_name=name, manifest=FLAGS.manifest, out_dir=FLAGS.out,
                        num_pairs=FLAGS.num_pairs)


if __name__ == "__main__":
    app.run(main)
