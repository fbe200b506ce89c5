"""E2E (weighted 8-point head) fine-tuned on real TUM RGB-D fr1 pairs, from the quickstart model.

    python train.py --config configs/quickstart.py          # the starting point, runs/quickstart
    python train.py --config configs/e2e_tum_real.py
    python eval.py --config configs/e2e_tum_real.py         # tum_test

Data: ``tum_train.jsonl`` (162 hand-held indoor pairs, 1.5-7.5 cm baselines, blur) with a quarter
of the training pairs from the synthetic ``tum_indoor`` preset; validation on ``tum_val.jsonl``
(11 pairs: a noisy choice, say so when reading it). Sparse matcher targets as in
``e2e_kitti_real`` (a looser verification threshold: the TUM ground truth is less precise).
TUM RGB-D is CC BY 4.0.
"""

from configs import base, quickstart


def get_config():
    c = quickstart.get_config()
    base.use_real_manifests(c, "tum")
    c.data.image_size = (240, 320)
    c.data.num_query = 512
    c.data.query_threshold = 2.0
    c.data.mix_preset = "tum_indoor"
    c.data.mix_fraction = 0.25
    c.data.augment_photometric = 0.5
    c.loss.f_loss_start = 0.0
    c.train.init_from = "runs/quickstart"
    c.train.batch_size = 8
    c.train.num_steps = 300
    c.train.eval_every = 100
    c.train.checkpoint_every = 100
    c.train.num_val_pairs = 11
    c.optim.learning_rate = 3e-4
    c.optim.warmup_steps = 20
    return c
