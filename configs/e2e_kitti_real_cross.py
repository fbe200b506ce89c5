"""The `kitti_fine` model trained on, beside the real KITTI pairs, synthetic `cross` pairs too.

    python train.py --config configs/e2e_kitti_real_cross.py --workdir runs/kitti_cross

The real training sequence (``kitti_train.jsonl``, sequence 07) has left images only, so every real
pair the models learn from is ``temporal`` (forward motion of one camera), while ``kitti_test`` is
half ``cross`` pairs (left camera -> right camera a few frames on: the stereo baseline beside the
motion). This run takes half of its training pairs from the synthetic ``kitti_odometry_cross``
preset (half of them cross, ``Preset.cross_prob``) and trains every module of the shipped
``kitti_fine`` model (matcher, fine stage, PointCN) for 200 steps at AdamW 1e-4; the rest as
``configs/e2e_kitti_real_fine.py``. KITTI is CC BY-NC-SA 3.0: weights trained on it are for
non-commercial use.
"""

from configs import base, e2e_kitti_real_fine


def get_config():
    c = e2e_kitti_real_fine.get_config()
    c.data.mix_preset = "kitti_odometry_cross"
    c.data.mix_fraction = 0.5
    return base.train_further(c, init_from="kitti_fine", num_steps=200)
