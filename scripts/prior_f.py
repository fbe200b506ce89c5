"""The training set's prior F at a config's model-input size: the start of an fc head (``model.fc_init_F``).

    python scripts/prior_f.py --config configs/quickstart.py
    python scripts/prior_f.py --config configs/e2e_kitti_real.py --parametrization pivot1

Computes ``evaluation.build_prior`` (one constant F of the mean training geometry, chosen on the
val split; the test split is never read) on the config's ``data`` and maps it to model-input
pixels (``data.image_size``, as the network sees a pair resized to it). Prints the 9 numbers
(row-major, max-abs normalized) as a line to paste into a config (``c.model.fc_init_F = (...)``),
and, with ``--parametrization``, the head outputs that reach it
(``models.fc_head.fc_init_params``: refused when that layer cannot express it).
"""

from __future__ import annotations

import sys
from pathlib import Path

from absl import app, flags
from ml_collections import config_flags

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fmat_jax import evaluation  # noqa: E402
from fmat_jax.models import fc_head  # noqa: E402

FLAGS = flags.FLAGS
config_flags.DEFINE_config_file("config", None, "Path of a configs/<name>.py file.", lock_config=True)
flags.DEFINE_string("parametrization", None, "Also print the fc head outputs of this reconstruction layer.")
flags.mark_flag_as_required("config")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    c = FLAGS.config
    prior = evaluation.build_prior(c)
    h, w = (int(v) for v in c.data.image_size)
    F = prior.at((w, h), (w, h))
    print(f"# prior F ({prior.choice}: {prior.reason}; {prior.num_train} train pairs) at model input {w}x{h}")
    print("c.model.fc_init_F = (" + ", ".join(f"{v:.9g}" for v in F.reshape(-1)) + ")")
    if FLAGS.parametrization:
        p = fc_head.fc_init_params(F.reshape(-1), FLAGS.parametrization, w, h)
        print(f"# {FLAGS.parametrization} head outputs: " + ", ".join(f"{v:.6g}" for v in p))


if __name__ == "__main__":
    app.run(main)
