"""The `tum` model (E2E, weighted 8-point head) with the learned fine-matching stage, on real TUM.

    python train.py --config configs/e2e_tum_real_fine.py
    python eval.py --config configs/e2e_tum_real_fine.py

Starts from the shipped ``tum`` model (``configs/e2e_tum_real.py``); the fine stage
(``model.fine_window``, :mod:`fmat_jax.models.fine`) starts from its initialization and trains
with PointCN on the frozen matcher (``train.trainable``), as ``e2e_kitti_real_fine`` does on
KITTI. Matches supervised by the verified SIFT matches (``match_l1``) and by every query's
distance from its GT epipolar line (``match_epipolar``). Data and augmentation as
``e2e_tum_real``; validation on the 11 pairs of ``tum_val.jsonl`` (a noisy choice).
TUM RGB-D is CC BY 4.0.
"""

from configs import base, e2e_tum_real


def get_config():
    return base.add_fine_stage(e2e_tum_real.get_config(), init_from="tum", num_steps=600)
