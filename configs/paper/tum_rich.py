"""Not a table of the paper: the tum chain's recipe, step for step, on tum_indoor_rich (tum_indoor's
cameras, poses and scenes with the photograph-like texture pool), for the real pairs: does a
photograph-like texture pool move them?

    python scripts/paper.py tum_rich
"""

from configs.paper import common

TABLE = common.Table(
    name="tum_rich",
    preset={"data.preset": "tum_indoor_rich", "data.image_size": (192, 256)},
    steps={"e2e_w8pt": 800, "e2e_w8pt_long": 1600, "e2e_w8pt_long_ft2x": 300, "e2e_w8pt_long_ft2x_cons": 300},
)


def get_config(row: str):
    """The training config of ``row`` (one of ``TABLE.steps``)."""
    return TABLE.get_config(row)
