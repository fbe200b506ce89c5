"""The paper's network on the synthetic indoor preset (the paper's TUM setting), its literal recipe.

    python train.py --config configs/e2e_tum.py

FC head with the paper's reconstruction layer from its default start, trained end to end from a
random initialization with the paper's loss only. The staged recipe of ``configs/e2e_kitti.py``
(the head on a frozen w8pt matcher, started at the prior F) has not been run on this preset.
For FM-Bench's real TUM pairs: --config.data.source=fmbench --config.data.root=PATH --config.data.dataset=TUM
"""

from configs import base


def get_config():
    c = base.get_config("e2e")
    c.data.preset = "tum_indoor"
    c.data.image_size = (192, 256)  # 640x480 is 4:3; about the pixel count of 416x128
    c.model.head = "fc"
    c.train.num_steps = 6000
    return c
