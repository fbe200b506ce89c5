"""Ablation (paper's Table 2): e2e_kitti without the epipolar term l_e.

    python train.py --config configs/e2e_no_le.py
"""

from configs import e2e_kitti


def get_config():
    c = e2e_kitti.get_config()
    c.loss.epipolar = 0.0
    return c
