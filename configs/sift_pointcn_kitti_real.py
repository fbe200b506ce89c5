"""SIFT + PointCN + weighted 8-point trained on real KITTI odometry pairs, from scratch.

    python train.py --config configs/sift_pointcn_kitti_real.py
    python eval.py --config configs/sift_pointcn_kitti_real.py

The two-stage learned baseline (CNe / OANet style) on ``kitti_train.jsonl``: SIFT ratio-test
matches at native resolution, PointCN weights supervised by F_gt (symmetric epipolar distance
under ``loss.inlier_px``), the robust geometric term and the paper's F terms.
KITTI is CC BY-NC-SA 3.0: weights trained on it are for non-commercial use.
"""

from configs import base, sift_pointcn


def get_config():
    c = sift_pointcn.get_config()
    base.use_real_manifests(c, "kitti")
    c.data.image_size = (376, 1240)
    c.train.num_steps = 1000
    c.train.eval_every = 250
    c.train.checkpoint_every = 250
    c.train.num_val_pairs = 66
    return c
