"""Quickstart: E2E with the weighted 8-point head on synthetic KITTI-like stereo, ~10 min on 2 CPU cores.

    python train.py --config configs/quickstart.py
    python eval.py --config configs/quickstart.py

Uses the auxiliary matcher losses (not in the paper; see fmat_jax/losses.py): without them
the matcher does not learn to match in a short CPU budget.
"""

from configs import base


def get_config():
    c = base.get_config("e2e")
    c.data.preset = "kitti_stereo"
    # a smaller set than the paper's 1600/200/200 so that rendering + training fit in minutes
    c.data.num_train, c.data.num_val, c.data.num_test = 800, 100, 200
    c.data.num_query = 512
    c.model.head = "w8pt"
    c.loss.match_ce = 1.0
    c.loss.match_l1 = 0.05
    c.loss.inlier_bce = 1.0
    c.loss.geometric = 0.1
    c.loss.f_loss_start = 0.2
    c.train.batch_size = 8
    c.train.num_steps = 800
    c.train.eval_every = 200
    c.train.checkpoint_every = 200
    c.optim.learning_rate = 1e-3
    c.optim.warmup_steps = 50
    return c
