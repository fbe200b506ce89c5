"""Tiny config for tests: a few synthetic pairs at small size, a tiny E2E, a few steps.

    python train.py --config configs/tiny.py --workdir /tmp/tiny

The model is ``fmat_jax.models.tiny_model_config`` (the package's fields shrunk, the same model the
package's own tests build), imported for the reason ``configs/base.py`` gives.
"""

from configs import base
from fmat_jax.models import tiny_model_config


def get_config():
    c = base.get_config("e2e")
    c.data.num_train, c.data.num_val, c.data.num_test = 8, 4, 4
    c.data.image_scale = 0.2
    c.data.image_size = (32, 96)
    c.data.num_points = 16
    c.data.num_query = 64
    c.data.memory_cache_mb = 64
    c.model = tiny_model_config("e2e")
    c.loss.match_ce = 1.0
    c.loss.match_l1 = 0.1
    c.loss.inlier_bce = 1.0
    c.loss.geometric = 0.1
    c.train.batch_size = 4
    c.train.num_steps = 6
    c.train.log_every = 2
    c.train.eval_every = 3
    c.train.checkpoint_every = 2
    c.train.num_val_pairs = 4
    c.train.progress = False
    c.optim.warmup_steps = 2
    c.eval.num_pictures = 1
    return c
