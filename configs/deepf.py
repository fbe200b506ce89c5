"""DeepF (Poursaeed et al. 2018): encoder + LAP + FC + rank-2 reconstruction, no correspondences.

    python train.py --config configs/deepf.py

Trained with the paper's F-entry loss only (no epipolar term), as the paper's DeepF baseline.
"""

from configs import base


def get_config():
    c = base.get_config("deepf")
    c.data.preset = "kitti_stereo"
    c.loss.epipolar = 0.0
    c.train.num_steps = 6000
    return c
