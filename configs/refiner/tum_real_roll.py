"""The TUM refiner trained with image 2 rolled about its centre (``data.augment_roll_deg``).

    python train.py --config configs/refiner/tum_real_roll.py --workdir runs/refiner_tum_roll

As ``configs/refiner/tum_real.py`` (``tum_train.jsonl``'s verified SIFT matches, from scratch, 600
steps), with image 2 of every training example rolled by an angle uniform in ±15° and its matches
moved with it: with the roll search (``roll_search_deg``) the network's matches come from image 2
rotated by the searched angle, up to about 10° away from the true roll, where the patches of the two
images no longer line up as in the mostly unrolled training pairs (median roll 1.4°).
"""

from configs.refiner import tum_real


def get_config():
    c = tum_real.get_config()
    c.data.augment_roll_deg = 15.0
    return c
