"""The paper's head on synthetic ``kitti_odometry`` (forward motion), staged as ``configs/e2e_kitti.py``.

    python train.py --config configs/e2e_kitti_odometry_fc.py
    python eval.py --config configs/e2e_kitti_odometry_fc.py --out runs/tables/kitti_odometry_fc

The fc head (the grid cells' ``[m, m', w]`` and prior residuals flattened → 512 → 256 → 8) trained
with the paper's loss (L1 and L2 in [-1, 1] coordinates, ``loss.f_frame``) on the frozen matcher
and PointCN of the shipped ``quickstart`` model, which was trained on ``kitti_stereo``, not on this
preset. Forward motion puts the epipole inside the image, so the paper's own reconstruction layer
``[f1, f2, α f1 + β f2]`` can start at the training set's prior F (``|α|, |β| < 0.1``) and is used
unchanged. The prior: ``python scripts/prior_f.py --config configs/e2e_kitti.py
--config.data.preset=kitti_odometry --parametrization paper``.
"""

from configs import e2e_kitti

# the prior F of the kitti_odometry training split (mean pose, chosen on val) at the 416x128 model input
KITTI_ODOMETRY_PRIOR_F = (-1.10405223e-06, 0.00489991875, -0.287242946, -0.00489991843, -1.0638334e-06, 1.0,
                          0.287977162, -0.998601766, -0.182228054)


def get_config():
    c = e2e_kitti.get_config()
    c.data.preset = "kitti_odometry"
    c.model.fc_parametrization = "paper"
    c.model.fc_init_F = KITTI_ODOMETRY_PRIOR_F
    # the paper's l_e weight: its table row was trained with it (e2e_kitti's 0.01 was chosen on
    # kitti_stereo and not re-run here)
    c.loss.epipolar = 0.001
    c.eval.checkpoints = ({"name": "e2e_w8pt_quickstart", "path": "quickstart"},)
    c.eval.classical = ("sift_8point", "sift_ransac", "sift_magsac", "poselib")
    c.eval.resolutions = ("native",)
    c.eval.net_magsac = False
    c.eval.num_pictures = 2
    return c
