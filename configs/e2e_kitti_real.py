"""E2E (weighted 8-point head) fine-tuned on real KITTI odometry pairs, from the quickstart model.

    python train.py --config configs/quickstart.py          # the starting point, runs/quickstart
    python train.py --config configs/e2e_kitti_real.py
    python eval.py --config configs/e2e_kitti_real.py       # kitti_test: temporal, cross, stereo

Data: ``kitti_train.jsonl`` (KITTI odometry 07, 509 pairs, forward motion) with a quarter of the
training pairs from the synthetic ``kitti_odometry`` preset; validation on ``kitti_val.jsonl``.
The matcher is supervised sparsely on the real pairs (SIFT matches verified under F_gt,
``data.num_query``; the other queries are labelled by F_gt alone), densely on the synthetic ones.
Photometric jitter stands in for the exposure, blur and noise of a real camera.
KITTI is CC BY-NC-SA 3.0: weights trained on it are for non-commercial use.
"""

from configs import base, quickstart


def get_config():
    c = quickstart.get_config()
    base.use_real_manifests(c, "kitti")
    c.data.image_size = (256, 832)
    c.data.num_query = 512
    c.data.mix_preset = "kitti_odometry"
    c.data.mix_fraction = 0.25
    c.data.augment_photometric = 0.5
    c.loss.f_loss_start = 0.0
    c.train.init_from = "runs/quickstart"
    c.train.batch_size = 4
    c.train.num_steps = 300
    c.train.eval_every = 100
    c.train.checkpoint_every = 100
    c.train.num_val_pairs = 66
    c.optim.learning_rate = 3e-4
    c.optim.warmup_steps = 20
    return c
