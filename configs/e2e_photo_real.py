"""E2E (weighted 8-point head) for general photographs: real hand-held captures and TUM, from the quickstart model.

    python train.py --config configs/quickstart.py          # the starting point, runs/quickstart
    python train.py --config configs/e2e_photo_real.py
    python eval.py --config configs/e2e_photo_real.py       # the 30 calibrated photo pairs of pairs.jsonl

Data: ``photos_train.jsonl`` (233 hand-held video pairs, COLMAP pseudo ground truth, portrait)
and ``tum_train.jsonl`` (162 indoor pairs) with a quarter of the training pairs from the synthetic
``walkaround`` preset (a photographer walking around an object); validation on ``tum_val.jsonl``;
test on ``pairs.jsonl`` (Strecha fountain, Middlebury temple: scenes seen by no training pair).
Every image is resized to the landscape model input, portrait ones too (F follows the resize
exactly). Sparse matcher targets as in ``e2e_tum_real``.
"""

from configs import base, e2e_tum_real


def get_config():
    c = e2e_tum_real.get_config()
    r = base.REALDATA
    c.data.manifest_train = f"{r}/photos_train.jsonl+{r}/tum_train.jsonl"
    c.data.manifest_val = f"{r}/tum_val.jsonl"
    c.data.manifest_test = f"{r}/pairs.jsonl"
    c.data.mix_preset = "walkaround"
    return c
