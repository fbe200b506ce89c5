"""Table 1 on tum_indoor (640x480, indoor, hand-held).

    python scripts/paper.py tum
    python train.py --config=configs/paper/tum.py:e2e_w8pt_long_ft2x_cons   # one row by hand
"""

from configs.paper import common

# the native-size fine-tunes train with the eval-time head (CONSENSUS), not the K=1024 of their source
_HEAD = {f"model.{k}": v for k, v in common.CONSENSUS.items()}

TABLE = common.Table(
    name="tum",
    # 640x480 images: a 4:3 input of about the same pixel count as KITTI's 416x128
    preset={"data.preset": "tum_indoor", "data.image_size": (192, 256)},
    # rows and their training steps (batch 8)
    steps={"e2e_w8pt": 800, "e2e_w8pt_long": 1600, "e2e_w8pt_long_ft2x": 300, "e2e_w8pt_long_ft2x_cons": 300,
           "e2e_w8pt_native_cons": 200, "e2e_w8pt_native_cons_long": 300, "e2e_w8pt_native_cons_low": 400,
           "e2e": 800, "deepf": 800, "sift_pointcn": 800},
    finetune={
        # e2e_w8pt_long_ft2x_cons at 2.5x with the head in the loop: tum_indoor's native 480x640, so
        # that no resize stands between the network's matches and the native-pixel metrics
        "e2e_w8pt_native_cons": common.FineTune("e2e_w8pt_long_ft2x_cons", 2.5, 1.5e-4, _HEAD),
        # ... trained further at 2.5x (a second cosine cycle, lower peak; its validation was still falling)
        "e2e_w8pt_native_cons_long": common.FineTune("e2e_w8pt_native_cons", 2.5, 1e-4, _HEAD),
        # the same start as e2e_w8pt_native_cons at a third of its peak, over twice the steps: the
        # 1.5e-4 peak set that row back (its validation rose from 13.9 to 33.5 px² before it fell again)
        "e2e_w8pt_native_cons_low": common.FineTune("e2e_w8pt_long_ft2x_cons", 2.5, 5e-5, _HEAD),
    },
    test_time={"e2e_w8pt_native_cons_low+sub": common.EvalOnly(
        "e2e_w8pt_native_cons_low", 1, {**common.CONSENSUS, **common.SUBPIX})},
)


def get_config(row: str):
    """The training config of ``row`` (one of ``TABLE.steps``)."""
    return TABLE.get_config(row)
