"""The paper's network on the synthetic indoor preset (the paper's TUM setting).

    python train.py --config configs/e2e_tum.py

For FM-Bench's real TUM pairs: --config.data.source=fmbench --config.data.root=PATH --config.data.dataset=TUM
"""

from configs import e2e_kitti


def get_config():
    c = e2e_kitti.get_config()
    c.data.preset = "tum_indoor"
    c.data.image_size = (192, 256)  # 640x480 is 4:3; about the pixel count of 416x128
    return c
