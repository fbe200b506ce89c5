"""Train a fundamental-matrix network.

    python train.py --config configs/quickstart.py --workdir runs/quickstart
    python train.py --config configs/e2e_kitti.py --config.train.num_steps=20000

A run killed at any point continues from its last checkpoint when the same command is run
again. ``--workdir`` defaults to ``runs/<config file name>``.
"""

from __future__ import annotations

import logging
from pathlib import Path

from absl import app, flags
from absl import logging as absl_logging
from ml_collections import config_flags

from fmat_jax import train_lib

FLAGS = flags.FLAGS
config_flags.DEFINE_config_file("config", "configs/quickstart.py", "Path of a configs/<name>.py file.", lock_config=True)
flags.DEFINE_string("workdir", None, "Run directory (checkpoints, logs, plots); default runs/<config name>.")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    absl_logging.set_verbosity(absl_logging.WARNING)  # orbax logs every file it renames at INFO
    workdir = FLAGS.workdir or str(Path("runs") / Path(flags.FLAGS["config"].config_filename).stem)
    summary = train_lib.train_and_evaluate(FLAGS.config, workdir)
    print(f"trained to step {summary['step']} in {workdir}: " + ", ".join(
        f"{k}={v:.4g}" for k, v in summary.items() if k.startswith("val/") and isinstance(v, float)))


if __name__ == "__main__":
    app.run(main)
