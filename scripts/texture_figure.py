"""The texture picture of docs/RESULTS.md: the same synthetic pairs with the base and the rich
texture pool (same cameras, poses and scene layout), and one texture of each rich kind.

    python scripts/texture_figure.py --out docs/figures/textures_base_vs_rich.jpg
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fmat_jax.data import synthetic, textures  # noqa: E402


def _label(img: np.ndarray, text: str) -> np.ndarray:
    out = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img.copy()
    cv2.rectangle(out, (0, 0), (8 + 9 * len(text), 22), (0, 0, 0), -1)
    cv2.putText(out, text, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/figures/textures_base_vs_rich.jpg")
    ap.add_argument("--indices", default="0,1,2", help="val pairs of data.seed 0 to show")
    ap.add_argument("--width", type=int, default=320, help="width of each tile (px)")
    a = ap.parse_args(argv)
    w = a.width
    rows = []
    for i in (int(v) for v in a.indices.split(",")):
        tiles = []
        for preset in ("tum_indoor", "tum_indoor_rich"):
            img = synthetic.render_pair(preset, 0, i, "val", max_points=8, num_queries=8)["image1"]
            img = cv2.resize(img, (w, round(img.shape[0] * w / img.shape[1])), interpolation=cv2.INTER_AREA)
            tiles.append(_label(img, f"{preset}, val pair {i}"))
        rows.append(np.concatenate(tiles, axis=1))
    pool = {t.name.split(":")[0]: t for t in textures.texture_pool("val", "rich")}  # one of each kind
    kinds = []
    for kind in textures.RICH_KINDS:
        tex = (np.clip(pool[kind].levels[0], 0, 1) * 255).astype(np.uint8)
        kinds.append(_label(cv2.resize(tex, (w // 2, w // 2), interpolation=cv2.INTER_AREA), f"{kind} (val)"))
    strip = np.concatenate(kinds, axis=1)
    sheet = np.concatenate([*rows, strip[:, : rows[0].shape[1]]], axis=0)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(a.out, sheet, [cv2.IMWRITE_JPEG_QUALITY, 85])
    print(f"wrote {a.out} ({sheet.shape[1]}x{sheet.shape[0]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
