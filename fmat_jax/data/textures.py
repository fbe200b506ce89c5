"""Texture pools for the synthetic stereo world (:mod:`fmat_jax.data.synthetic`).

A pool holds grayscale textures, each a mip pyramid of float32 images in [0, 1] (level 0 is
``TEXTURE_SIZE x TEXTURE_SIZE``, level ``l`` is ``TEXTURE_SIZE / 2**l`` on a side, built with a
2x2 box filter so that level-``l`` pixel ``x_l`` covers level-0 pixels with
``x_l = (x_0 + 0.5) / 2**l - 0.5``, the resize convention of ``docs/ARCHITECTURE.md``).

Two kinds of textures:

* real photos shipped with scikit-image (``skimage.data``; no download needed), converted to gray;
* procedural ones (multi-scale noise, stripes, noisy checker, blobs, bricks), drawn from a
  generator seeded per split; they tile seamlessly (periodic), whereas photos are mirrored at
  their edges when a surface is larger than one tile.

The photo lists of the three splits are disjoint, and the procedural textures of each split come
from split-specific seeds, so test scenes use textures never seen in training
(``texture_split`` in ``{"train", "val", "test"}``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

__all__ = [
    "TEXTURE_SIZE",
    "NUM_LEVELS",
    "PHOTO_SPLITS",
    "Texture",
    "texture_pool",
    "procedural_texture",
]

#: side of the level-0 texture (a power of two so that every mip level has integer size)
TEXTURE_SIZE = 512
#: number of mip levels (512 .. 16 px)
NUM_LEVELS = 6

#: scikit-image photos per split (disjoint). ``chelsea`` and ``cat`` are the same picture, and the
#: two ``stereo_motorcycle`` views show one scene, so each appears in one split only.
PHOTO_SPLITS: dict[str, tuple[str, ...]] = {
    "train": (
        "brick",
        "grass",
        "camera",
        "astronaut",
        "chelsea",
        "rocket",
        "text",
        "moon",
        "hubble_deep_field",
        "immunohistochemistry",
        "retina",
        "stereo_motorcycle",
    ),
    "val": ("cell", "clock"),
    "test": ("gravel", "coffee", "coins", "page"),
}

#: procedural textures per split and their seed offsets (disjoint seeds per split)
_PROCEDURAL_KINDS = ("noise", "stripes", "checker", "blobs", "bricks")
_PROCEDURAL_PER_KIND = {"train": 3, "val": 1, "test": 2}
_SPLIT_SEED = {"train": 1_000, "val": 2_000, "test": 3_000}


@dataclass(frozen=True)
class Texture:
    """One texture: ``name``, its mip pyramid ``levels[l]`` of shape ``(S/2**l, S/2**l)``, and
    whether it tiles seamlessly (``periodic``: repeat it; otherwise mirror it at its edges)."""

    name: str
    levels: tuple[np.ndarray, ...]
    periodic: bool = False


def _standardize(img: np.ndarray) -> np.ndarray:
    """Maps a gray image to mean 0.5, std 0.18, clipped to [0, 1] (float32)."""
    img = img.astype(np.float64)
    std = img.std()
    if std < 1e-9:
        raise ValueError("texture has no contrast (std 0); expected a textured image")
    out = 0.5 + 0.18 * (img - img.mean()) / std
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def _square_crop(img: np.ndarray, size: int = TEXTURE_SIZE) -> np.ndarray:
    """Centre-crops to a square and resizes to ``size x size`` (area filter when shrinking)."""
    h, w = img.shape[:2]
    s = min(h, w)
    y0, x0 = (h - s) // 2, (w - s) // 2
    img = img[y0 : y0 + s, x0 : x0 + s]
    interp = cv2.INTER_AREA if s > size else cv2.INTER_CUBIC
    return cv2.resize(img, (size, size), interpolation=interp)


def _load_photo(name: str) -> np.ndarray:
    """Loads ``skimage.data.<name>`` as a float32 gray ``(TEXTURE_SIZE, TEXTURE_SIZE)`` in [0, 1]."""
    import skimage.data

    loader = getattr(skimage.data, name, None)
    if loader is None:
        raise ValueError(f"texture photo {name!r}: skimage.data has no such image")
    img = loader()
    if isinstance(img, tuple):  # stereo_motorcycle -> (left, right, disparity)
        img = img[0]
    img = np.asarray(img)
    if img.ndim == 3:
        rgb = img[..., :3].astype(np.float32)
        img = rgb @ np.array([0.299, 0.587, 0.114], np.float32)
    img = img.astype(np.float32)
    if img.max() > 1.5:
        img = img / 255.0
    return _standardize(_square_crop(img))


def _fbm(rng: np.random.Generator, size: int, beta: float) -> np.ndarray:
    """Periodic multi-scale (fractal) noise by spectral synthesis: white noise filtered with an
    amplitude spectrum ``(f + 1)^-(beta + 1)`` (f in cycles per tile; smaller ``beta``: rougher).
    Tiles seamlessly. Returns float64 ``(size, size)`` with std 1."""
    f = np.fft.fftfreq(size) * size
    fr = np.hypot(f[:, None], f[None, :])
    amp = (fr + 1.0) ** (-(beta + 1.0))
    amp[0, 0] = 0.0
    spec = np.fft.fft2(rng.standard_normal((size, size))) * amp
    out = np.real(np.fft.ifft2(spec))
    return out / (out.std() + 1e-12)


def _wrap_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur with periodic borders (keeps a texture tileable)."""
    pad = int(np.ceil(3 * sigma)) + 1
    big = np.pad(img, pad, mode="wrap").astype(np.float32)
    return cv2.GaussianBlur(big, (0, 0), sigma)[pad:-pad, pad:-pad].astype(np.float64)


def _tex_noise(rng: np.random.Generator, s: int) -> np.ndarray:
    return _fbm(rng, s, beta=rng.uniform(0.3, 1.0))


def _tex_stripes(rng: np.random.Generator, s: int) -> np.ndarray:
    yy, xx = np.mgrid[0:s, 0:s].astype(np.float64)
    while True:  # integer wave vector: a whole number of periods across the tile (periodic)
        k = rng.integers(-40, 41, size=2)
        if 10 <= np.hypot(*k) <= 40:
            break
    warp = 0.8 * _fbm(rng, s, beta=1.5)
    phase = 2 * np.pi * (k[0] * xx + k[1] * yy) / s + warp
    stripes = np.sign(np.sin(phase)) * 0.5 + 0.5 * np.sin(phase)
    return stripes + 0.4 * _fbm(rng, s, beta=0.5)


def _tex_checker(rng: np.random.Generator, s: int) -> np.ndarray:
    yy, xx = np.mgrid[0:s, 0:s]
    cell = int(rng.choice([16, 32, 64]))  # divides the tile (periodic)
    checker = ((xx // cell + yy // cell) % 2).astype(np.float64) * 2 - 1
    return checker + 0.6 * _fbm(rng, s, beta=0.45)


def _tex_blobs(rng: np.random.Generator, s: int) -> np.ndarray:
    img = np.zeros((s, s), np.float32)
    for _ in range(int(rng.integers(80, 200))):
        c = np.array([rng.integers(0, s), rng.integers(0, s)])
        r = int(rng.integers(3, 30))
        v = float(rng.uniform(-1, 1))
        for dx in (-s, 0, s):  # wrapped copies: the tile stays periodic
            for dy in (-s, 0, s):
                cv2.circle(img, (int(c[0] + dx), int(c[1] + dy)), r, v, thickness=-1, lineType=cv2.LINE_AA)
    return _wrap_blur(img, 1.2) + 0.3 * _fbm(rng, s, beta=0.5)


def _tex_bricks(rng: np.random.Generator, s: int) -> np.ndarray:
    bh = int(rng.choice([16, 32]))  # brick height and width divide the tile (periodic)
    bw = int(rng.choice([32, 64])) if bh == 16 else 64
    mortar = max(2, bh // 8)
    img = np.full((s, s), 0.15)
    for row, y0 in enumerate(range(0, s, bh)):
        shift = (bw // 2) * (row % 2)
        for x0 in range(-shift, s, bw):
            img[y0 : y0 + bh - mortar, max(0, x0) : max(0, x0 + bw - mortar)] = rng.uniform(0.4, 1.0)
    return _wrap_blur(img, 0.7) + 0.12 * _fbm(rng, s, beta=0.4)


_GENERATORS: dict[str, Callable[[np.random.Generator, int], np.ndarray]] = {
    "noise": _tex_noise,
    "stripes": _tex_stripes,
    "checker": _tex_checker,
    "blobs": _tex_blobs,
    "bricks": _tex_bricks,
}


def procedural_texture(kind: str, seed: int, size: int = TEXTURE_SIZE) -> np.ndarray:
    """One procedural texture.

    Args:
      kind: one of ``"noise"``, ``"stripes"``, ``"checker"``, ``"blobs"``, ``"bricks"``.
      seed: generator seed (the same seed gives the same texture).
      size: side in pixels.

    Returns:
      ``(size, size)`` float32 in [0, 1], mean ≈ 0.5, periodic (tiles seamlessly) when ``size`` is a
      multiple of 64.
    """
    if kind not in _GENERATORS:
        raise ValueError(f"procedural texture kind: expected one of {sorted(_GENERATORS)}, got {kind!r}")
    rng = np.random.default_rng(seed)
    return _standardize(_GENERATORS[kind](rng, size))


def _pyramid(img: np.ndarray) -> tuple[np.ndarray, ...]:
    levels = [np.ascontiguousarray(img, dtype=np.float32)]
    for _ in range(1, NUM_LEVELS):
        prev = levels[-1]
        h, w = prev.shape
        levels.append(cv2.resize(prev, (w // 2, h // 2), interpolation=cv2.INTER_AREA))
    return tuple(levels)


@functools.lru_cache(maxsize=4)
def texture_pool(split: str = "train") -> tuple[Texture, ...]:
    """The textures of one split (cached per process).

    Args:
      split: ``"train"``, ``"val"`` or ``"test"``; the photos and procedural seeds of the three
        splits are disjoint.

    Returns:
      tuple of :class:`Texture` (photos first, then procedural), a fixed order per split.
    """
    if split not in PHOTO_SPLITS:
        raise ValueError(f"texture_split: expected one of {sorted(PHOTO_SPLITS)}, got {split!r}")
    pool = [Texture(f"photo:{n}", _pyramid(_load_photo(n))) for n in PHOTO_SPLITS[split]]
    base = _SPLIT_SEED[split]
    for k, kind in enumerate(_PROCEDURAL_KINDS):
        for j in range(_PROCEDURAL_PER_KIND[split]):
            seed = base + 10 * k + j
            pool.append(Texture(f"{kind}:{seed}", _pyramid(procedural_texture(kind, seed)), periodic=True))
    return tuple(pool)
