"""The `kitti` model (E2E, weighted 8-point head) with the learned fine-matching stage, on real KITTI.

    python train.py --config configs/e2e_kitti_real_fine.py
    python eval.py --config configs/e2e_kitti_real_fine.py

Starts from the shipped ``kitti`` model (``configs/e2e_kitti_real.py``); the fine stage
(``model.fine_window``, :mod:`fmat_jax.models.fine`: stride-2 descriptors and a windowed
soft-argmax around each stride-4 match) starts from its initialization and trains with PointCN
on the frozen matcher (``train.trainable``: no backward pass through the encoder, about 1.5 s a
step at batch 4 on 2 cores).
Its matches are supervised by the verified SIFT matches (``match_l1``) and, for every query,
by their distance from the GT epipolar line (``match_epipolar``). Data and augmentation as
``e2e_kitti_real``. KITTI is CC BY-NC-SA 3.0: weights trained on it are for non-commercial use.
"""

from configs import base, e2e_kitti_real


def get_config():
    return base.add_fine_stage(e2e_kitti_real.get_config(), init_from="kitti", num_steps=1000)
