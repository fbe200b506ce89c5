"""The paper's head on real KITTI, then trained jointly with PointCN: the last stage of the staged recipe.

    python train.py --config configs/e2e_kitti_real_fc_seq.py --workdir runs/e2e_kitti_real_fc_seq
    python train.py --config configs/e2e_kitti_real_fc_joint.py --workdir runs/e2e_kitti_real_fc_joint

Starts from the three-pass head of ``e2e_kitti_real_fc_seq`` (``train.init_from``, a run folder: train
that first) and trains the fc head and PointCN together on the still frozen ``kitti`` matcher, so that
PointCN's weights, which the head reads, are learned for this head rather than for the weighted 8-point
one they were trained with. Same data and loss; 200 steps (20 of warmup) at 3e-5, a third of the head's learning rate.
KITTI is CC BY-NC-SA 3.0: non-commercial use.

Measured (docs/RESULTS.md, ``kitti_test`` footnote 9): ``kitti_val`` median 1.87 px² at step 150 (the best) against
3.02 for ``e2e_kitti_real_fc_seq`` and 4.32 for the matcher's own weighted 8-point head; ``kitti_test`` 66.8 / 197
(median / mean) against 52.1 / 206: the val choice, not better on test's median.
"""

from configs import e2e_kitti_real_fc_seq


def with_pointcn(c, init_from: str):
    """The last stage of the fc recipe on ``c``: the fc head and PointCN trained together from the run at
    ``init_from``, 200 steps (20 of warmup) at 3e-5, evaluated and saved every 50."""
    c.train.init_from = init_from
    c.train.trainable = ("fc_head", "pointcn")
    c.optim.learning_rate = 3e-5
    c.optim.warmup_steps = 20
    c.train.num_steps = 200
    c.train.eval_every = 50
    c.train.checkpoint_every = 50
    return c


def get_config():
    return with_pointcn(e2e_kitti_real_fc_seq.get_config(), "runs/e2e_kitti_real_fc_seq")
