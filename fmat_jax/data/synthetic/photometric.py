"""Camera-independent image effects of a synthetic view: vignetting, exposure gain and gamma,
motion blur, Gaussian blur, sensor noise and 8-bit quantization (none of them moves a point)."""

from __future__ import annotations

import cv2
import numpy as np

from fmat_jax.data.synthetic.presets import Preset

__all__ = ["photometric_effects"]


def photometric_effects(img: np.ndarray, p: Preset, rng: np.random.Generator, scale: float) -> np.ndarray:
    """Vignetting, exposure gain and gamma, motion blur, Gaussian blur, sensor noise, 8-bit
    quantization. Returns uint8 (H, W)."""
    Ht, Wd = img.shape
    out = img.astype(np.float32)
    if rng.random() < p.vignetting_prob:
        strength = rng.uniform(*p.vignetting_strength)
        yy = (np.arange(Ht, dtype=np.float32) - (Ht - 1) / 2) / ((Ht - 1) / 2 + 1e-6)
        xx = (np.arange(Wd, dtype=np.float32) - (Wd - 1) / 2) / ((Wd - 1) / 2 + 1e-6)
        r2 = (xx[None, :] ** 2 + yy[:, None] ** 2) / 2.0
        out = out * (1.0 - strength * r2)
    gain = rng.uniform(*p.gain_range)
    gamma = rng.uniform(*p.gamma_range)
    out = np.power(np.clip(out * gain, 0.0, 1.0), gamma)
    if p.motion_blur_prob > 0 and rng.random() < p.motion_blur_prob:
        length = rng.uniform(*p.motion_blur_px) * scale
        angle = rng.uniform(0.0, np.pi)
        if length > 1.0:
            ksz = int(np.ceil(length)) | 1
            ker = np.zeros((ksz, ksz), np.float32)
            c = (ksz - 1) / 2.0
            dx, dy = 0.5 * (length - 1) * np.cos(angle), 0.5 * (length - 1) * np.sin(angle)
            sh = 4  # sub-pixel line end points
            p0 = (int(round((c - dx) * 2**sh)), int(round((c - dy) * 2**sh)))
            p1 = (int(round((c + dx) * 2**sh)), int(round((c + dy) * 2**sh)))
            cv2.line(ker, p0, p1, 1.0, 1, cv2.LINE_AA, sh)
            ker = 0.5 * (ker + ker[::-1, ::-1])  # exactly symmetric: no shift of the image
            ker /= ker.sum()
            out = cv2.filter2D(out, -1, ker, borderType=cv2.BORDER_REFLECT)
    sigma = rng.uniform(*p.blur_sigma) * scale
    if sigma > 0.15:
        out = cv2.GaussianBlur(out, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    noise = rng.uniform(*p.noise_sigma) / 255.0
    out = out + rng.standard_normal(out.shape, dtype=np.float32) * np.float32(noise)
    return np.clip(np.rint(out * 255.0), 0, 255).astype(np.uint8)
