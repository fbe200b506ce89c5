"""The paper's fc head on synthetic ``kitti_stereo``: its variants beside the classical rows and the prior.

    python eval.py --config configs/table_kitti_stereo_fc.py --only_checkpoints --out runs/tables/kitti_stereo_fc

The rows are these runs (E2E: staged on the frozen matcher and PointCN of the shipped
``quickstart`` model; DeepF: trained whole, it has no matcher), each about 7 minutes on 2 cores::

    python train.py --config configs/e2e_kitti.py --workdir runs/fc/le10          # the recipe (l_e 0.01)
    E2E="configs/e2e_kitti.py --config.loss.epipolar=0.001"      # the paper's l_e weight (its other rows)
    python train.py --config $E2E --workdir runs/fc/prior_res_normalized
    PIX="--config.loss.f_frame=pixels"                           # the F loss in pixels
    python train.py --config $E2E --workdir runs/fc/pivot1_prior_res_lr1e-4 $PIX
    python train.py --config configs/e2e_no_le.py --workdir runs/fc/no_le_res $PIX    # without l_e
    FLAT="$PIX --config.model.fc_input=paper --config.optim.learning_rate=1e-3 --config.train.num_steps=1500"
    python train.py --config $E2E --workdir runs/fc/pivot1_prior $FLAT  # the paper's flatten
    python train.py --config $E2E --workdir runs/fc/svd_prior $FLAT --config.model.fc_parametrization=svd
    python train.py --config $E2E --workdir runs/fc/paper_staged $FLAT \\
        --config.model.fc_parametrization=paper --config.model.fc_init_F="()"          # the literal layer
    python train.py --config configs/e2e_no_le.py --workdir runs/fc/no_le $FLAT
    python train.py --config configs/deepf_le.py --workdir runs/fc/deepf_le_pivot1_prior
    python train.py --config configs/deepf.py --workdir runs/fc/deepf_pivot1_prior

The test split (200 pairs) at native resolution; PriorF and GroundTruth are added by the evaluation.
The recipe was chosen on a 400-pair val split (the same command with ``--config.eval.split=val
--config.data.num_val=400``) before its test run; for the rows with the loss in pixels the test
numbers had been seen before that comparison.
"""

from configs import quickstart

RUNS = (
    ("e2e_fc_pivot1_prior_residual_normalized", "runs/fc/prior_res_normalized"),
    ("e2e_fc_le10", "runs/fc/le10"),
    ("e2e_fc_pivot1_prior", "runs/fc/pivot1_prior"),
    ("e2e_fc_svd_prior", "runs/fc/svd_prior"),
    ("e2e_fc_pivot1_prior_residual", "runs/fc/pivot1_prior_res_lr1e-4"),
    ("e2e_fc_literal_staged", "runs/fc/paper_staged"),
    ("e2e_fc_pivot1_prior_no_le", "runs/fc/no_le"),
    ("e2e_fc_pivot1_prior_residual_no_le", "runs/fc/no_le_res"),
    ("deepf_le_pivot1_prior", "runs/fc/deepf_le_pivot1_prior"),
    ("deepf_pivot1_prior", "runs/fc/deepf_pivot1_prior"),
)


def get_config():
    c = quickstart.get_config()
    # the w8pt network whose matcher and PointCN the E2E rows share
    c.eval.checkpoints = tuple({"name": name, "path": path}
                               for name, path in RUNS + (("e2e_w8pt_quickstart", "quickstart"),))
    c.eval.classical = ("sift_8point", "sift_ransac", "sift_magsac", "poselib")
    c.eval.resolutions = ("native",)
    c.eval.net_magsac = False
    c.eval.throughput_batch = 1
    c.eval.num_pictures = 2
    return c
