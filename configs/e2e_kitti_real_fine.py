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

from configs import e2e_kitti_real


def get_config():
    c = e2e_kitti_real.get_config()
    c.model.fine_window = 5
    c.loss.match_epipolar = 0.1
    c.train.init_from = "kitti"
    # staged: the matcher stays as trained; the fine stage learns, PointCN adapts to its matches
    c.train.trainable = ("fine", "fine_log_inv_temp", "pointcn")
    c.train.num_steps = 1000
    c.optim.learning_rate = 5e-4
    return c
