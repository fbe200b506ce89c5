"""The paper's network on synthetic KITTI-like stereo: the fc head + rank-2 reconstruction, the paper's loss.

    python train.py --config configs/e2e_kitti.py
    python eval.py --config configs/table_kitti_stereo_fc.py --only_checkpoints --out runs/tables/kitti_stereo_fc

Trained in stages (docs/RESULTS.md, "The paper's fc head": it beats the training prior F and SIFT +
8-point on the M_ED median and mean and ties SIFT + RANSAC's median, 0.577 against 0.554 px², where
end to end from scratch it stays far worse than the prior): the matcher and PointCN are the shipped
``quickstart`` model's (E2E trained with the weighted 8-point head and the matcher losses on the same
preset), frozen (``train.trainable``); the fc head (``[m, m', w]`` of the grid cells flattened → 512 →
256 → 8) is trained on them with the paper's loss terms only, l_e weighted ten times the paper's (0.1
L1 + 0.01 L2 + 0.01 l_e, chosen on val among 0.001, 0.01 and 0.1; ``--config.loss.epipolar=0.001``
gives the paper's weights). Its reconstruction layer is the paper's ``[f1, f2, α f1 + β f2]`` with the
dependent column moved to the first (``pivot1``: a near-rectified stereo F, whose epipole is far along
x, needs ``|α|`` in the hundreds in the paper's own layer), started at the training set's prior F
(``python scripts/prior_f.py --config configs/e2e_kitti.py``). Beside the paper's flatten, each cell's
weighted signed distance from its epipolar line under that prior (``model.fc_input =
"prior_residual"``: a correction to the prior is linear in those), at a tenth of the base learning
rate for 750 steps. The L1 and L2 terms compare F in the [-1, 1] coordinates of the input
(``loss.f_frame = "normalized"``): in pixels they barely see the entries that set the epipolar lines'
slopes, and the head stayed near the prior. Chosen on a 400-pair val split (docs/RESULTS.md, "The
paper's fc head"); ``--config.loss.f_frame=pixels`` gives the loss in pixels, as in the other fc rows
of that table.

The same head on the paper's flatten alone: ``--config.model.fc_input=paper
--config.optim.learning_rate=1e-3 --config.train.num_steps=1500``. The paper's literal layer, from its
default start: add ``--config.model.fc_parametrization=paper --config.model.fc_init_F="()"`` to that;
fully end to end from a random initialization, as the paper trains it: add also
``--config.train.init_from="" --config.train.trainable="()" --config.loss.epipolar=0.001``.
"""

from configs import base

# the prior F of the kitti_stereo training split (mean pose, chosen on val) at the 416x128 model input
KITTI_STEREO_PRIOR_F = (-4.44617855e-10, 1.88508484e-06, -0.00038156213, -1.24175559e-06, -1.10899556e-06,
                        1.0, 0.000487356731, -0.999836627, -0.0973135349)


def get_config():
    c = base.get_config("e2e")
    c.data.preset = "kitti_stereo"
    # the quickstart's render of the preset (its matcher was trained on these pairs)
    c.data.num_train, c.data.num_val, c.data.num_test = 800, 100, 200
    c.model.head = "fc"
    c.model.fc_parametrization = "pivot1"
    c.model.fc_init_F = KITTI_STEREO_PRIOR_F
    c.train.init_from = "quickstart"
    c.train.trainable = ("fc_head",)
    c.model.fc_input = "prior_residual"
    c.loss.f_frame = "normalized"
    # l_e at 10x the paper's 0.001: on 400 val pairs M_ED median / mean 0.0551 / 0.0904 px² against
    # 0.0614 / 0.115 (docs/RESULTS.md, "The paper's fc head")
    c.loss.epipolar = 0.01
    c.optim.learning_rate = 1e-4
    c.train.num_steps = 750
    c.train.eval_every = 250
    c.train.checkpoint_every = 250
    c.train.num_val_pairs = 100
    return c
