"""The learned full-resolution refiner (``fmat_jax.models.refiner``) on real TUM RGB-D pairs.

    python train.py --config configs/refiner/tum_real.py

As ``configs/refiner/kitti_real.py``, on the GT-verified SIFT matches of ``tum_train.jsonl`` at
640×480, validated on ``tum_val.jsonl``; at test time it refines the matches of the ``tum_fine``
model (``subpix_refiner``).
"""

from configs.base import REALDATA
from configs.refiner import kitti_real


def get_config():
    c = kitti_real.get_config()
    c.data.manifest_train = f"{REALDATA}/tum_train.jsonl"
    c.data.manifest_val = f"{REALDATA}/tum_val.jsonl"
    c.train.num_steps = 600
    c.train.eval_every = 200
    c.train.checkpoint_every = 200
    return c
