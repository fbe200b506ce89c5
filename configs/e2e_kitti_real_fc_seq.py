"""The paper's head on real KITTI, applied three times and trained on every pass:
``configs/e2e_kitti_real_fc_iter.py`` with ``loss.pass_gamma = 0.8``.

    python train.py --config configs/e2e_kitti_real_fc_seq.py --workdir runs/e2e_kitti_real_fc_seq

The three passes of ``e2e_kitti_real_fc_iter`` (the same fc layers and reconstruction layer, each pass
reading the residuals under the last pass's F), with the F loss on every pass: weight 0.8² on the first,
0.8 on the second and 1 on the last (as RAFT, Teed & Deng 2020, weights its flow updates).
Same data, schedule and frozen ``kitti`` matcher. KITTI is CC BY-NC-SA 3.0: non-commercial use.

Measured (docs/RESULTS.md, ``kitti_test`` footnote 9): ``kitti_val`` median 3.02 px² at step 400 (the best) against
4.78 with the loss on the last pass only; ``kitti_test`` 52.1 against 83.4 (SIFT + RANSAC 0.376).
"""

from configs import e2e_kitti_real_fc_iter


def get_config():
    c = e2e_kitti_real_fc_iter.get_config()
    c.loss.pass_gamma = 0.8
    return c
