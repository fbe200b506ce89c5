"""Train a fundamental-matrix network.

    python train.py --config configs/quickstart.py --workdir runs/quickstart
    python train.py --config configs/e2e_kitti.py --config.train.num_steps=20000

A run killed at any point continues from its last checkpoint when the same command is run
again. ``--workdir`` defaults to ``runs/<config file name>``.

``--config`` also takes the ``config.json`` a run saved in its workdir (overrides apply as for a
``.py`` config); ``--workdir`` then defaults to that folder, so

    python train.py --config runs/quickstart/config.json --config.train.num_steps=4000

continues that run with more steps. A config with ``model.name = "refiner"`` (e.g.
``configs/refiner/kitti_real.py``) trains the learned full-resolution refiner of
``fmat_jax.refiner_lib`` instead. See ``docs/RELIABILITY.md`` for what a killed, damaged or
concurrent run does.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import ml_collections
from absl import app, flags
from absl import logging as absl_logging
from ml_collections import config_flags

from fmat_jax import train_lib

FLAGS = flags.FLAGS


def _tuples(value):
    """JSON lists back to the tuples the configs use (``config.to_json`` writes tuples as lists)."""
    if isinstance(value, dict):
        return {k: _tuples(v) for k, v in value.items()}
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    return value


class _ConfigFileOrJsonParser(flags.ArgumentParser):
    """A ``configs/<name>.py`` file (ml_collections' own parser), or a run's saved ``config.json``."""

    def __init__(self, py_parser: flags.ArgumentParser) -> None:
        self._py_parser = py_parser

    def parse(self, path):
        if not str(path).endswith(".json"):
            return self._py_parser.parse(path)
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, ValueError) as err:
            raise ValueError(f"--config {path}: cannot read a saved config.json ({err})") from None
        if not isinstance(data, dict):
            raise ValueError(f"--config {path}: expected a JSON object, found {type(data).__name__}")
        config = ml_collections.ConfigDict(_tuples(data))
        config.lock()
        return config

    def flag_type(self):
        return self._py_parser.flag_type()


config_flags.DEFINE_config_file(
    "config", "configs/quickstart.py", "Path of a configs/<name>.py file, or the config.json of a run.",
    lock_config=True,
)
FLAGS["config"].parser = _ConfigFileOrJsonParser(FLAGS["config"].parser)
flags.DEFINE_string("workdir", None, "Run directory (checkpoints, logs, plots); default runs/<config name> "
                    "(the folder of the config for a config.json).")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    absl_logging.set_verbosity(absl_logging.WARNING)  # orbax logs every file it renames at INFO
    config_file = Path(flags.FLAGS["config"].config_filename)
    default = config_file.parent if config_file.suffix == ".json" else Path("runs") / config_file.stem
    workdir = FLAGS.workdir or str(default)
    if FLAGS.config.model.get("name") == "refiner":  # the learned full-resolution refiner: its own loop
        from fmat_jax import refiner_lib

        summary = refiner_lib.train_and_evaluate(FLAGS.config, workdir)
    else:
        summary = train_lib.train_and_evaluate(FLAGS.config, workdir)
    print(f"trained to step {summary['step']} in {workdir}: " + ", ".join(
        f"{k}={v:.4g}" for k, v in summary.items() if k.startswith("val/") and isinstance(v, float)))


if __name__ == "__main__":
    app.run(main)
