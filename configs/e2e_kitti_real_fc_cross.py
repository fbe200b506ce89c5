"""The paper's head on real KITTI, on the frozen matcher of ``kitti_cross``, with synthetic ``cross`` pairs.

    python train.py --config configs/e2e_kitti_real_fc_cross.py --workdir runs/e2e_kitti_real_fc_cross
    python eval.py --config configs/e2e_kitti_real_fc_cross.py --workdir runs/e2e_kitti_real_fc_cross \\
        --config.eval.resolutions="('native',)" --config.eval.classical="('sift_8point','sift_ransac')"

As ``configs/e2e_kitti_real_fc.py`` (the paper's ``[f1, f2, α f1 + β f2]`` layer started at the
kitti_train prior F, each cell's weighted residual under that prior beside the flatten, the paper's loss
with the L1 and L2 terms in [-1, 1] coordinates, only ``fc_head`` trained, 400 steps at 1e-4), on the
matcher, fine stage and PointCN of the shipped ``kitti_cross`` model instead of ``kitti``'s, and with
half of the training pairs from the synthetic ``kitti_odometry_cross`` preset as that model's own
training (``configs/e2e_kitti_real_cross.py``): the real train sequence has no ``cross`` pairs, half of
``kitti_test`` is. KITTI is CC BY-NC-SA 3.0: non-commercial use.

Measured: worse on ``kitti_val`` than ``configs/e2e_kitti_real_fc.py`` (docs/NOTES.md, "F heads"), so
not tested. With the head applied three times (``--config.model.fc_iterations=3``, a workdir of its own) it
is still worse on ``kitti_val`` than ``configs/e2e_kitti_real_fc_iter.py`` (6.88 vs 4.78 px²) but better on
synthetic ``cross`` val pairs, and on ``kitti_test`` (55.5 vs 83.4; docs/RESULTS.md, "The paper's fc head").
With the F loss on every pass and then PointCN trained with the head: ``configs/e2e_kitti_real_fc_cross_joint.py``.
"""

from configs import e2e_kitti_real_cross, e2e_kitti_real_fc


def get_config():
    c = e2e_kitti_real_cross.get_config()
    fc = e2e_kitti_real_fc.get_config()
    for name in ("head", "fc_parametrization", "fc_init_F", "fc_input"):
        c.model[name] = fc.model[name]
    c.data.num_query = 0
    c.loss = fc.loss
    c.loss.match_epipolar = 0.0
    c.optim = fc.optim
    c.train.init_from = "kitti_cross"
    c.train.trainable = ("fc_head",)
    for name in ("batch_size", "num_steps", "eval_every", "checkpoint_every"):
        c.train[name] = fc.train[name]
    return c
