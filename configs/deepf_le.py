"""Ablation (paper's Table 3): DeepF trained with the epipolar term l_e added.

    python train.py --config configs/deepf_le.py
"""

from configs import deepf


def get_config():
    c = deepf.get_config()
    c.loss.epipolar = 0.001
    return c
