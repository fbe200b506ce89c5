"""Texture pools for the synthetic stereo world (:mod:`fmat_jax.data.synthetic`).

A pool holds grayscale textures, each a mip pyramid of float32 images in [0, 1] (level 0 is
``TEXTURE_SIZE x TEXTURE_SIZE``, level ``l`` is ``TEXTURE_SIZE / 2**l`` on a side, built with a
2x2 box filter so that level-``l`` pixel ``x_l`` covers level-0 pixels with
``x_l = (x_0 + 0.5) / 2**l - 0.5``, the resize convention of ``docs/ARCHITECTURE.md``).

Two kinds of textures in the ``"base"`` set:

* real photos shipped with scikit-image (``skimage.data``; no download needed), converted to gray;
* procedural ones (multi-scale noise, stripes, noisy checker, blobs, bricks), drawn from a
  generator seeded per split; they tile seamlessly (periodic), whereas photos are mirrored at
  their edges when a surface is larger than one tile.

The ``"rich"`` set (``Preset.texture_set``) adds photograph-like textures to every split: a random
zoomed crop of each of the split's photos; *dead leaves* (occluding shapes with power-law sizes,
the classical model of natural-image statistics: Lee, Mumford & Huang, IJCV 2001); *collages*
(dead leaves filled with rotated, rescaled crops of the split's own photos); irregular *masonry*
(ashlar courses of varying height, bevelled blocks, mortar); and *cobbles* (Voronoi stones). All
of them carry fine stone-like grain and low-frequency shading, the parts of real surfaces that the
base set lacks. They are built from split-specific seeds and the split's own photos only, so the
splits stay disjoint.

The photo lists of the three splits are disjoint, and the procedural textures of each split come
from split-specific seeds, so test scenes use textures never seen in training
(``texture_split`` in ``{"train", "val", "test"}``).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = [
    "TEXTURE_SIZE",
    "NUM_LEVELS",
    "PHOTO_SPLITS",
    "TEXTURE_SETS",
    "RICH_KINDS",
    "Texture",
    "texture_pool",
    "rich_texture",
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

#: texture sets a preset can use (``Preset.texture_set``)
TEXTURE_SETS = ("base", "rich")
#: the photograph-like kinds of the ``"rich"`` set (besides a zoomed crop of each photo)
RICH_KINDS = ("dead_leaves", "collage", "masonry", "cobbles")
_RICH_PER_KIND = {"train": 4, "val": 1, "test": 2}
_RICH_SEED = {"train": 5_000, "val": 6_000, "test": 7_000}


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


# --------------------------------------------------------------------------------------------
# The "rich" set: photograph-like textures
# --------------------------------------------------------------------------------------------


def _leaf_radius(rng: np.random.Generator, rmin: float, rmax: float) -> float:
    """A radius with density ``∝ r^-3`` on ``[rmin, rmax]`` (scale-invariant dead leaves)."""
    u = rng.uniform()
    return float((rmin**-2 - u * (rmin**-2 - rmax**-2)) ** -0.5)


def _leaf_mask(rng: np.random.Generator, s: int, r: float) -> np.ndarray:
    """A uint8 ``(s, s)`` mask of one leaf (disk, ellipse or rotated rectangle) of size ``~r``,
    drawn with wrapped copies so that the texture tiles."""
    mask = np.zeros((s, s), np.uint8)
    cx, cy = rng.uniform(0, s, size=2)
    kind = rng.integers(0, 3)
    ang = float(rng.uniform(0, 180))
    aspect = float(rng.uniform(0.4, 1.0))
    for dx in (-s, 0, s):
        for dy in (-s, 0, s):
            c = (cx + dx, cy + dy)
            if c[0] + 2 * r < 0 or c[0] - 2 * r > s or c[1] + 2 * r < 0 or c[1] - 2 * r > s:
                continue
            if kind == 0:
                cv2.circle(mask, (int(round(c[0])), int(round(c[1]))), max(1, int(round(r))), 1, -1, cv2.LINE_8)
            elif kind == 1:
                axes = (max(1, int(round(r))), max(1, int(round(r * aspect))))
                cv2.ellipse(mask, (int(round(c[0])), int(round(c[1]))), axes, ang, 0, 360, 1, -1, cv2.LINE_8)
            else:
                box = cv2.boxPoints((c, (2 * r, 2 * r * aspect), ang))
                cv2.fillPoly(mask, [np.round(box).astype(np.int32)], 1, cv2.LINE_8)
    return mask.astype(bool)


def _photo_patch(rng: np.random.Generator, photos: list[np.ndarray], s: int) -> np.ndarray:
    """A random photo of ``photos`` rotated, rescaled (0.4-2.5x) and shifted to an ``(s, s)``
    float64 image (mirrored at the borders), with a random gain and offset."""
    img = photos[int(rng.integers(0, len(photos)))].astype(np.float32)
    scale = float(np.exp(rng.uniform(np.log(0.4), np.log(2.5))))
    A = cv2.getRotationMatrix2D((s / 2, s / 2), float(rng.uniform(0, 360)), scale)
    A[:, 2] += rng.uniform(-s / 2, s / 2, size=2)
    out = cv2.warpAffine(img, A, (s, s), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
    return (out.astype(np.float64) - 0.5) * rng.uniform(0.5, 1.5) + rng.uniform(-0.3, 0.3)


def _grain_and_shading(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    """Adds fine stone-like grain and multiplies by a low-frequency shading field (periodic)."""
    s = img.shape[0]
    grain = _fbm(rng, s, beta=rng.uniform(-0.2, 0.4)) * rng.uniform(0.04, 0.12)
    speck = np.clip(_fbm(rng, s, beta=-0.5), 2.0, None) - 2.0  # sparse pits and specks
    shade = 1.0 + rng.uniform(0.05, 0.25) * _fbm(rng, s, beta=2.0)
    return (img + grain - rng.uniform(0.0, 0.3) * speck) * shade


def _tex_dead_leaves(rng: np.random.Generator, s: int, photos: list[np.ndarray]) -> np.ndarray:
    img = np.full((s, s), rng.uniform(0.2, 0.8))
    rmin, rmax = rng.uniform(2.0, 5.0), rng.uniform(60.0, 160.0)
    for _ in range(int(rng.integers(1500, 3000))):
        m = _leaf_mask(rng, s, _leaf_radius(rng, rmin, rmax))
        # each leaf: one flat gray level (the grain and shading come after)
        img[m] = rng.uniform(0.0, 1.0) + 0.05 * rng.standard_normal()
    return _grain_and_shading(rng, _wrap_blur(img.astype(np.float32), 0.6))


def _tex_collage(rng: np.random.Generator, s: int, photos: list[np.ndarray]) -> np.ndarray:
    img = _photo_patch(rng, photos, s)
    rmin, rmax = rng.uniform(6.0, 12.0), rng.uniform(100.0, 220.0)
    for _ in range(int(rng.integers(60, 160))):
        m = _leaf_mask(rng, s, _leaf_radius(rng, rmin, rmax))
        img[m] = _photo_patch(rng, photos, s)[m]
    return _grain_and_shading(rng, img)


def _joint_distance(label: np.ndarray) -> np.ndarray:
    """Distance (px) of every pixel of a periodic ``(s, s)`` label image to the nearest joint (a
    pixel whose label differs from its upper or left neighbour, wrapped), measured on the torus so
    that the result tiles."""
    s = label.shape[0]
    edges = (label != np.roll(label, 1, axis=0)) | (label != np.roll(label, 1, axis=1))
    dist = cv2.distanceTransform(np.pad((~edges).astype(np.uint8), s // 4, mode="wrap"), cv2.DIST_L2, 3)
    return dist[s // 4 : -(s // 4), s // 4 : -(s // 4)]


def _tex_masonry(rng: np.random.Generator, s: int, photos: list[np.ndarray]) -> np.ndarray:
    """Irregular ashlar: courses of random height, blocks of random width, per-block tone and
    grain, bevelled (darker) edges and mortar joints; periodic in both directions."""
    mortar = int(rng.integers(1, 5))
    mortar_tone = rng.uniform(0.1, 0.9)
    heights = []
    while sum(heights) < s:
        heights.append(int(rng.integers(s // 16, s // 5)))
    heights[-1] -= sum(heights) - s
    if heights[-1] < s // 32:  # fold a sliver into the course before it
        heights[-2] += heights.pop()
    label = np.zeros((s, s), np.int32)
    tone = [mortar_tone]
    y = 0
    for h in heights:
        x0 = int(rng.integers(0, s))
        x = 0
        while x < s:
            w = min(int(rng.integers(s // 10, s // 3)), s - x)
            if s - x - w < s // 20:
                w = s - x
            tone.append(float(np.clip(rng.normal(0.55, 0.15), 0.1, 0.95)))
            cols = (x0 + np.arange(x, x + w)) % s
            label[y : y + h, cols] = len(tone) - 1
            x += w
        y += h
    dist = _joint_distance(label)
    img = np.asarray(tone)[label] + 0.12 * _fbm(rng, s, beta=0.8)
    bevel = rng.uniform(2.0, 6.0)
    img = img * (1.0 - 0.35 * np.exp(-dist / bevel))
    img[dist < mortar] = mortar_tone + 0.05 * rng.standard_normal(int(np.sum(dist < mortar)))
    return _grain_and_shading(rng, _wrap_blur(img.astype(np.float32), 0.5))


def _tex_cobbles(rng: np.random.Generator, s: int, photos: list[np.ndarray]) -> np.ndarray:
    """Voronoi stones (nearest of random seeds, on a 3x3 tiling so the cells wrap): per-stone tone,
    darker rims, joints of random width."""
    n = int(rng.integers(40, 400))
    seeds = rng.uniform(0, s, size=(n, 2))
    q = np.floor(seeds).astype(int)
    big = np.ones((3 * s, 3 * s), np.uint8)
    for dx in range(3):
        for dy in range(3):
            big[q[:, 1] + dy * s, q[:, 0] + dx * s] = 0
    _, lab = cv2.distanceTransformWithLabels(big, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    # every copy of a seed has a label of its own: map labels to the seed's pixel in the tile, so
    # that a stone cut by the tile border is one stone (same tone, no joint along the border)
    zy, zx = np.nonzero(big == 0)
    cell = np.zeros(int(lab.max()) + 1, np.int64)
    cell[lab[zy, zx]] = (zy % s) * s + (zx % s)
    lab = cell[lab[s : 2 * s, s : 2 * s]]
    tone = np.clip(rng.normal(0.5, 0.18, size=s * s), 0.05, 0.95)
    stone = tone[lab]
    dist = _joint_distance(lab)
    joint = rng.uniform(1.0, 4.0)
    img = stone * (1.0 - 0.5 * np.exp(-dist / rng.uniform(2.0, 8.0))) + 0.1 * _fbm(rng, s, beta=0.8)
    img[dist < joint] = rng.uniform(0.05, 0.4)
    return _grain_and_shading(rng, _wrap_blur(img.astype(np.float32), 0.6))


_RICH_GENERATORS: dict[str, Callable[[np.random.Generator, int, list], np.ndarray]] = {
    "dead_leaves": _tex_dead_leaves,
    "collage": _tex_collage,
    "masonry": _tex_masonry,
    "cobbles": _tex_cobbles,
}


def rich_texture(kind: str, seed: int, photos: list[np.ndarray], size: int = TEXTURE_SIZE) -> np.ndarray:
    """One photograph-like texture of the ``"rich"`` set.

    Args:
      kind: one of :data:`RICH_KINDS`.
      seed: generator seed (the same seed and photos give the same texture).
      photos: gray float images in [0, 1] of shape ``(size, size)`` (used by ``"collage"`` only;
        pass the split's own photos so that the splits stay disjoint).
      size: side in pixels (a multiple of 64).

    Returns:
      ``(size, size)`` float32 in [0, 1], mean ≈ 0.5. Every kind but ``"collage"`` tiles seamlessly.
    """
    if kind not in _RICH_GENERATORS:
        raise ValueError(f"rich texture kind: expected one of {sorted(_RICH_GENERATORS)}, got {kind!r}")
    if kind == "collage" and not photos:
        raise ValueError("rich texture 'collage': needs at least one photo")
    rng = np.random.default_rng(seed)
    return _standardize(_RICH_GENERATORS[kind](rng, size, photos))


def _photo_zoom(img: np.ndarray, seed: int) -> np.ndarray:
    """A random square crop (30-60% of the side) of a photo, resized back to its size."""
    rng = np.random.default_rng(seed)
    s = img.shape[0]
    c = int(s * rng.uniform(0.3, 0.6))
    y0, x0 = rng.integers(0, s - c + 1, size=2)
    return _standardize(cv2.resize(img[y0 : y0 + c, x0 : x0 + c], (s, s), interpolation=cv2.INTER_CUBIC))


def _pyramid(img: np.ndarray) -> tuple[np.ndarray, ...]:
    levels = [np.ascontiguousarray(img, dtype=np.float32)]
    for _ in range(1, NUM_LEVELS):
        prev = levels[-1]
        h, w = prev.shape
        levels.append(cv2.resize(prev, (w // 2, h // 2), interpolation=cv2.INTER_AREA))
    return tuple(levels)


@functools.lru_cache(maxsize=8)
def texture_pool(split: str = "train", texture_set: str = "base") -> tuple[Texture, ...]:
    """The textures of one split (cached per process).

    Args:
      split: ``"train"``, ``"val"`` or ``"test"``; the photos and procedural seeds of the three
        splits are disjoint.
      texture_set: ``"base"`` (photos and the five procedural kinds) or ``"rich"`` (the base set
        followed by a zoomed crop of each photo and :data:`RICH_KINDS`; module docstring).

    Returns:
      tuple of :class:`Texture` (photos first, then procedural, then the rich ones), a fixed order
      per split; the base set is a prefix of the rich one.
    """
    if split not in PHOTO_SPLITS:
        raise ValueError(f"texture_split: expected one of {sorted(PHOTO_SPLITS)}, got {split!r}")
    if texture_set not in TEXTURE_SETS:
        raise ValueError(f"texture_set: expected one of {TEXTURE_SETS}, got {texture_set!r}")
    photos = [_load_photo(n) for n in PHOTO_SPLITS[split]]
    pool = [Texture(f"photo:{n}", _pyramid(img)) for n, img in zip(PHOTO_SPLITS[split], photos)]
    base = _SPLIT_SEED[split]
    for k, kind in enumerate(_PROCEDURAL_KINDS):
        for j in range(_PROCEDURAL_PER_KIND[split]):
            seed = base + 10 * k + j
            pool.append(Texture(f"{kind}:{seed}", _pyramid(procedural_texture(kind, seed)), periodic=True))
    if texture_set == "rich":
        rich = _RICH_SEED[split]
        for i, (n, img) in enumerate(zip(PHOTO_SPLITS[split], photos)):
            pool.append(Texture(f"photo_zoom:{n}", _pyramid(_photo_zoom(img, rich + 900 + i))))
        for k, kind in enumerate(RICH_KINDS):
            for j in range(_RICH_PER_KIND[split]):
                seed = rich + 10 * k + j
                tex = rich_texture(kind, seed, photos)
                pool.append(Texture(f"{kind}:{seed}", _pyramid(tex), periodic=kind != "collage"))
    return tuple(pool)
