"""The paper's experiments on the embedded synthetic benchmark, one module per table
(``configs/paper/<table>.py``: its world, its rows and their steps, ``get_config(row)``);
``common.py`` holds the recipes several tables share. ``scripts/paper.py`` runs and reports them.

Row names follow the config names, which is how ``eval.py`` builds the ablation tables
(``e2e`` vs ``e2e_no_le``, ``deepf`` vs ``deepf_le``):

===================  =========================================================================
e2e                  the paper's E2E: fc head + rank-2 reconstruction, paper loss (configs/e2e_kitti.py)
e2e_no_le            the same without the epipolar term l_e (configs/e2e_no_le.py)
e2e_w8pt             E2E with the weighted 8-point head and auxiliary matcher losses (configs/quickstart.py)
deepf                DeepF, F-entry loss only (configs/deepf.py)
deepf_le             DeepF + l_e (configs/deepf_le.py)
sift_pointcn         SIFT matches + PointCN + weighted 8-point (configs/sift_pointcn.py)
e2e_w8pt_ft2x        e2e_w8pt fine-tuned at twice its input size (train.init_from; size-free model)
e2e_w8pt_ft2x_long   e2e_w8pt_ft2x trained further at 2x (a second cosine cycle)
e2e_w8pt_ft3x        e2e_w8pt_ft2x fine-tuned at three times the input size
e2e_w8pt_long        e2e_w8pt trained further at its own size (a second cosine cycle)
e2e_w8pt_long_ft2x   e2e_w8pt_long fine-tuned at twice its input size
e2e_w8pt_long_ft2x_cons  e2e_w8pt_long_ft2x trained further at 2x with the consensus head in the loop
e2e_w8pt_native_cons e2e_w8pt_long_ft2x_cons fine-tuned at tum_indoor's native 480x640 (2.5x), head in the loop
e2e_w8pt_native_cons_long  e2e_w8pt_native_cons trained further at 2.5x (a second cycle, lower peak)
e2e_w8pt_native_cons_low   e2e_w8pt_native_cons's start and size at a third of its peak lr, twice the steps
e2e_w8pt@2x          e2e_w8pt evaluated at twice its input size, without retraining (eval-only row)
<row>+cons           a trained w8pt or sift_pointcn row evaluated with the consensus F head
                     (common.CONSENSUS) on its own matches and weights, without retraining (eval-only)
<row>_kp4            a trained E2E-w8pt row run on a stride-4 keypoint grid (common.KEYPOINTS; eval-only)
<row>+sub...         the network followed by the test-time sub-pixel refinement (common.SUBPIX; eval-only)
===================  =========================================================================
"""

from __future__ import annotations

import importlib

# the tables, in the order scripts/paper.py runs, evaluates and reports them
NAMES = ("stereo", "odometry", "tum", "walkaround", "photos", "tum_rich")


def tables() -> dict:
    """``{name: configs.paper.<name>.TABLE}`` of every table of ``NAMES`` (a ``common.Table`` each)."""
    return {name: importlib.import_module(f"configs.paper.{name}").TABLE for name in NAMES}
