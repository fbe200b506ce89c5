"""SIFT + PointCN + weighted 8-point: the two-stage learned baseline (in the spirit of CNe/OANet).

    python train.py --config configs/sift_pointcn.py

Trained with inlier labels from F_gt (symmetric epipolar distance below loss.inlier_px) and the
robust geometric term, plus the paper's F terms.
"""

from configs import base


def get_config():
    c = base.get_config("sift_pointcn")
    c.data.preset = "kitti_stereo"
    c.data.sift_matches = True
    c.loss.inlier_bce = 1.0
    c.loss.geometric = 0.1
    c.loss.f_loss_start = 0.2
    c.train.num_steps = 3000
    return c
