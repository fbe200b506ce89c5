"""The paper's network on synthetic KITTI-like stereo: FC head + rank-2 reconstruction, paper loss only.

    python train.py --config configs/e2e_kitti.py

Paper-faithful: loss = 0.1 L1 + 0.01 L2 + 0.001 l_e; no auxiliary terms. Swap in real data with
--config.data.source=kitti_raw --config.data.root=... (see configs/base.py).
"""

from configs import base


def get_config():
    c = base.get_config("e2e")
    c.data.preset = "kitti_stereo"
    c.model.head = "fc"
    c.train.num_steps = 6000
    return c
