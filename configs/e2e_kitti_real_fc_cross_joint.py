"""The paper's head on real KITTI, the full recipe: three passes on ``kitti_cross``'s matcher with synthetic
``cross`` pairs, every pass trained, then the head and PointCN together.

    python train.py --config configs/e2e_kitti_real_fc_cross.py --workdir runs/e2e_kitti_real_fc_cross_seq \\
        --config.model.fc_iterations=3 --config.loss.pass_gamma=0.8
    python train.py --config configs/e2e_kitti_real_fc_cross_joint.py --workdir runs/e2e_kitti_real_fc_cross_joint
    python eval.py --config configs/e2e_kitti_real_fc_cross_joint.py --workdir runs/e2e_kitti_real_fc_cross_joint \\
        --config.eval.resolutions="('native',)" --config.eval.classical="('sift_8point','sift_ransac')"

The first run is ``configs/e2e_kitti_real_fc_cross.py`` (the paper's layer at the kitti_train prior, the
prior-residual input, the [-1, 1] loss, only ``fc_head`` trained on the frozen ``kitti_cross`` matcher, half of
the pairs synthetic ``kitti_odometry_cross``) with three passes and the F loss on every pass (weights 0.64, 0.8,
1), 400 steps, 10 minutes on 2 cores. This config starts from it (``train.init_from``, a run folder: train that
first) and trains the head and PointCN together on the still frozen matcher and fine stage: 200 steps (20 of
warmup) at 3e-5, about 7 minutes. KITTI is CC BY-NC-SA 3.0: non-commercial use.

Chosen on ``kitti_val`` (median 1.99 px² at step 200 against 2.98 for the first run and 6.88 for three passes
with the loss on the last only) and on 40 synthetic ``kitti_odometry_cross`` val pairs (22.1 against 28.0 and
31.2): docs/NOTES.md, "F heads"; test: docs/RESULTS.md, "The paper's fc head".
"""

from configs import e2e_kitti_real_fc_cross
from configs.e2e_kitti_real_fc_joint import with_pointcn


def get_config():
    c = e2e_kitti_real_fc_cross.get_config()
    c.model.fc_iterations = 3
    c.loss.pass_gamma = 0.8
    return with_pointcn(c, "runs/e2e_kitti_real_fc_cross_seq")
