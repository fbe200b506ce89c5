"""The paper's head on real KITTI: the fc layers and the rank-2 reconstruction layer, staged.

    python train.py --config configs/e2e_kitti_real_fc.py --workdir runs/e2e_kitti_real_fc
    python train.py --config configs/e2e_kitti_real_fc.py --workdir runs/e2e_kitti_real_fc \\
        --config.train.num_steps=800                      # resumed from step 400, a second cosine cycle
    python eval.py --config configs/e2e_kitti_real_fc.py --workdir runs/e2e_kitti_real_fc

The matcher and PointCN are the shipped ``kitti`` model's (``configs/e2e_kitti_real.py``, weighted
8-point head), frozen (``train.trainable``); only the fc head is trained (``[m, m', w]`` of the
3,328 grid cells and each cell's weighted residual under the prior F, flattened → 512 → 256 → the
reconstruction layer), with the paper's loss, the L1 and L2 terms in the input's [-1, 1]
coordinates (``loss.f_frame``), as ``configs/e2e_kitti.py``. The layer is the paper's own
``[f1, f2, α f1 + β f2]``, started at the training set's prior F (``model.fc_init_F``: ``python
scripts/prior_f.py --config configs/e2e_kitti_real.py``; forward motion, ``|α|, |β| < 0.1``).
With the loss in pixels (``--config.loss.f_frame=pixels``) every layer tried left the prior for
good (docs/NOTES.md, "F heads"). Same data as ``e2e_kitti_real``, without the dense queries (the
flatten takes the grid). KITTI is CC BY-NC-SA 3.0: non-commercial use.
"""

from configs import e2e_kitti_real

# the prior F of kitti_train (mean pose, chosen on kitti_val) at the 832x256 model input
KITTI_TRAIN_PRIOR_F = (-6.80729363e-08, 0.000889569067, -0.104775326, -0.00088902864, 1.30223223e-07,
                       0.344809842, 0.104553456, -0.35270553, 1.0)


def get_config():
    c = e2e_kitti_real.get_config()
    c.model.head = "fc"
    c.model.fc_parametrization = "paper"
    c.model.fc_init_F = KITTI_TRAIN_PRIOR_F
    c.model.fc_input = "prior_residual"
    c.data.num_query = 0
    c.loss.match_ce = c.loss.match_l1 = c.loss.inlier_bce = 0.0
    c.loss.geometric = 0.0
    c.loss.f_frame = "normalized"
    c.optim.learning_rate = 1e-4
    c.train.init_from = "kitti"
    c.train.trainable = ("fc_head",)
    c.train.batch_size = 8
    c.train.num_steps = 400
    c.train.eval_every = 100
    c.train.checkpoint_every = 100
    return c
