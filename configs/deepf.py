"""DeepF (Poursaeed et al. 2018): encoder + LAP + FC + rank-2 reconstruction, no correspondences.

    python train.py --config configs/deepf.py

Trained with the paper's F-entry loss only (no epipolar term), as the paper's DeepF baseline, on
synthetic ``kitti_stereo`` (the quickstart's render). Its reconstruction layer and start are the
fc head's of ``configs/e2e_kitti.py``: the dependent column moved to the first (``pivot1``), started
at the training set's prior F; ``--config.model.fc_parametrization=paper --config.model.fc_init_F="()"``
gives the literal layer from its default start.
"""

from configs import base
from configs.e2e_kitti import KITTI_STEREO_PRIOR_F


def get_config():
    c = base.get_config("deepf")
    c.data.preset = "kitti_stereo"
    c.data.num_train, c.data.num_val, c.data.num_test = 800, 100, 200
    c.loss.epipolar = 0.0
    c.model.fc_parametrization = "pivot1"
    c.model.fc_init_F = KITTI_STEREO_PRIOR_F
    c.train.num_steps = 1500
    c.train.eval_every = 250
    c.train.checkpoint_every = 250
    c.train.num_val_pairs = 100
    return c
