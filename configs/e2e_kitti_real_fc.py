"""The paper's head on real KITTI: the fc layers and the rank-2 reconstruction layer, staged.

    python train.py --config configs/e2e_kitti_real.py       # stage 1: matcher + PointCN (w8pt)
    python train.py --config configs/e2e_kitti_real_fc.py    # stage 2: the fc head on them
    python eval.py --config configs/e2e_kitti_real_fc.py

Stage 2 keeps the matcher and PointCN of ``runs/e2e_kitti_real`` frozen (``train.trainable``)
and trains only the fc head (``[m, m', w]`` of the 3,328 grid cells flattened → 512 → 256 → the
reconstruction layer), with the paper's loss, started at the training set's prior F
(``model.fc_init_F``: ``python scripts/prior_f.py --config configs/e2e_kitti_real.py``). The layer
is the complete rank-2 one (``svd``: ``U diag(1, s, 0) Vᵀ``): the paper's ``[f1, f2, α f1 + β f2]``
can start at this prior (forward motion, ``|α|, |β| < 0.1``) but diverged from it within 200 steps
(val M_ED median 1.6·10⁶ px²; the cross pairs' epipoles are far outside the image). Same data as
``e2e_kitti_real``, without the dense queries (the flatten takes the grid). KITTI is CC BY-NC-SA
3.0: non-commercial use.
"""

from configs import e2e_kitti_real

# the prior F of kitti_train (mean pose, chosen on kitti_val) at the 832x256 model input
KITTI_TRAIN_PRIOR_F = (-6.80729363e-08, 0.000889569067, -0.104775326, -0.00088902864, 1.30223223e-07,
                       0.344809842, 0.104553456, -0.35270553, 1.0)


def get_config():
    c = e2e_kitti_real.get_config()
    c.model.head = "fc"
    c.model.fc_parametrization = "svd"
    c.model.fc_init_F = KITTI_TRAIN_PRIOR_F
    c.data.num_query = 0
    c.loss.match_ce = c.loss.match_l1 = c.loss.inlier_bce = 0.0
    c.loss.geometric = 0.0
    c.train.init_from = "runs/e2e_kitti_real"
    c.train.trainable = ("fc_head",)
    c.train.batch_size = 8
    c.train.num_steps = 400
    c.train.eval_every = 200
    c.train.checkpoint_every = 100
    return c
