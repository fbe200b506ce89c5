"""E2E with the weighted 8-point head and the auxiliary matcher losses (our recipe, not the paper's).

    python train.py --config configs/e2e_w8pt.py

Auxiliary terms (fmat_jax/losses.py): match cross-entropy and L1 on dense synthetic targets,
inlier BCE for PointCN, and a robust geometric term; the F terms switch on after 20% of training.
"""

from configs import quickstart


def get_config():
    c = quickstart.get_config()
    c.data.num_train, c.data.num_val, c.data.num_test = 1600, 200, 200
    c.train.num_steps = 6000
    c.train.eval_every = 500
    c.train.checkpoint_every = 500
    return c
