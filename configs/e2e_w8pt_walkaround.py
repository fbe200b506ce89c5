"""E2E-w8pt on the synthetic `walkaround` preset: object / facade photo pairs, a different camera
per drive (the synthetic twin of the real photograph pairs). The recipe of `scripts/paper.py walkaround`.

    python train.py --config configs/e2e_w8pt_walkaround.py
    python eval.py --config configs/e2e_w8pt_walkaround.py --manifest $FMAT_REALDATA/pairs.jsonl

What it does on the real pairs: docs/RESULTS.md, the `walkaround` and real-photograph tables.
"""

from configs import quickstart


def get_config():
    c = quickstart.get_config()
    c.data.preset = "walkaround"
    c.data.image_size = (192, 256)  # 640x480 is 4:3; about the pixel count of 416x128
    c.train.num_steps = 1600
    c.train.eval_every = 400
    c.train.checkpoint_every = 400
    return c
