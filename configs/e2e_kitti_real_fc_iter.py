"""The paper's head on real KITTI, applied three times: ``configs/e2e_kitti_real_fc.py`` with
``model.fc_iterations = 3``.

    python train.py --config configs/e2e_kitti_real_fc_iter.py --workdir runs/e2e_kitti_real_fc_iter

The same fc layers and reconstruction layer (``[f1, f2, α f1 + β f2]``, started at the kitti_train prior F)
run three times on the frozen ``kitti`` matcher's matches: the first pass reads each cell's weighted
residual under the prior, as ``e2e_kitti_real_fc``; each later pass reads the residuals under the last
pass's F and adds its output, less the start, to the last pass's parameters. The residual input is
clipped at ±10 px, so one pass can only correct an F near the prior; more passes let the head go further.
Same data, loss and schedule as ``e2e_kitti_real_fc``. KITTI is CC BY-NC-SA 3.0: non-commercial use.

Measured (docs/RESULTS.md, "The paper's fc head"): ``kitti_val`` median 4.78 px² at step 300 (the best) against
13.2 for one pass; ``kitti_test`` 83.4 against 287, still far behind SIFT + RANSAC (0.376).
"""

from configs import e2e_kitti_real_fc


def get_config():
    c = e2e_kitti_real_fc.get_config()
    c.model.fc_iterations = 3
    return c
