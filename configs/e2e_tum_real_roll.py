"""The `tum_fine` model trained further with camera 2 rolled at random about its optical axis.

    python train.py --config configs/e2e_tum_real_roll.py --workdir runs/tum_roll

TUM RGB-D fr1_rpy moves in phases: the first 70 % of the sequence (``tum_train.jsonl``) rotates
mostly about the vertical and horizontal axes (median roll, the rotation about the optical axis,
1.4°; 90th percentile 18°), the later frames of ``tum_val.jsonl`` more about the optical axis
(median 11°, up to 25°). The matcher's descriptors are not invariant to in-plane rotation, so this
run trains every module of the shipped ``tum_fine`` model (matcher, fine stage, PointCN) with
``data.augment_roll_deg`` = 30 (uniform in ±30°, inside the sequence's 35° rotation bound:
:func:`fmat_jax.data.examples.roll_camera2`, an exact new pair: F, GT points and pose follow) for
300 steps at AdamW 1e-4; data and the rest as ``configs/e2e_tum_real_fine.py``. Validation on the
11 pairs of ``tum_val.jsonl`` (a noisy choice). TUM RGB-D is CC BY 4.0.

Measured: it does not help (docs/NOTES.md, "Augmentation"): not shipped. The search over rotations at
test time (``roll_search_deg``, docs/INFERENCE.md) is what helps on ``tum_val``.
"""

from configs import base, e2e_tum_real_fine


def get_config():
    c = e2e_tum_real_fine.get_config()
    c.data.augment_roll_deg = 30.0
    return base.train_further(c, init_from="tum_fine", num_steps=300)
