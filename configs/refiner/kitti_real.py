"""The learned full-resolution refiner (``fmat_jax.models.refiner``) on real KITTI pairs.

    python train.py --config configs/refiner/kitti_real.py
    python eval.py --config configs/table_kitti_real.py ...  # entries with subpix_refiner=<run>

Trained from scratch on the GT-verified SIFT matches of ``kitti_train.jsonl`` at 1241×376 (each
``pts2`` displaced at random and regressed back; ``fmat_jax.refiner_lib``), validated on
``kitti_val.jsonl``. At test time it refines the matches of an E2E model (e.g. ``kitti_fine``)
on the images as given before the F head runs again: a network with no SIFT and no classical
step at test time. KITTI is CC BY-NC-SA 3.0: weights trained on it are for non-commercial use.
"""

from configs.base import REALDATA
from fmat_jax import refiner_lib


def get_config():
    c = refiner_lib.default_config()
    c.data.manifest_train = f"{REALDATA}/kitti_train.jsonl"
    c.data.manifest_val = f"{REALDATA}/kitti_val.jsonl"
    c.train.num_steps = 800
    return c
