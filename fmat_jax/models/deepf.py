"""DeepF baseline (Poursaeed et al. 2018, "Deep Fundamental Matrix Estimation without Correspondences").

Image pair → F with no correspondences:

* The two images, each standardized on its own, are **stacked as two channels** of one
  input (the variant DeepF describes first; it lets the very first convolutions compare the
  images pixel by pixel, where a siamese encoder would need a matching stage).
* Encoder (:class:`~fmat_jax.models.encoder.Encoder` with 2 input channels) to stride 4.
* **Location Aware Pooling** (:func:`~fmat_jax.models.encoder.location_aware_max_pool`): 2×2 max
  pooling to stride 8 that appends, for every channel, the [-1, 1] ``(x, y)`` position its
  maximum came from (3× the channels; differentiable w.r.t. the features, positions constant).
* ``post_channels``: a 3×3 conv, then 3×3 stride-2 convs (leaky ReLU 0.1) down to stride
  ``8 · 2^(len − 1)``; flatten; fully connected ``fc_hidden`` (ReLU) → 8 →
  reconstruction layer ``[f1, f2, α f1 + β f2]`` in [-1, 1] coordinates → ``F = Tᵀ F_n T`` →
  ``F / max|F|`` (:func:`~fmat_jax.models.fc_head.fc_head_to_pixels`); ``fc_parametrization``
  and ``fc_init_F`` as in E2E's fc head (another reconstruction layer; start at a given F).

The flatten fixes the input image size at initialization. Output of ``DeepF.apply``: only
``{"F": (B, 3, 3)}``, in model-input pixels, max-abs normalized.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections

from fmat_jax.models.coords import check_images, standardize_images
from fmat_jax.models.encoder import Encoder, location_aware_max_pool
from fmat_jax.models.fc_head import FCHead, check_fc_parametrization, fc_head_to_pixels, fc_init_params

__all__ = ["DeepF", "default_config"]

STRIDE = 4  # encoder stride (LAP brings it to 8)


def default_config() -> ml_collections.ConfigDict:
    """All DeepF fields with their defaults (sized for 2 CPU cores at 128×416)."""
    c = ml_collections.ConfigDict()
    c.name = "deepf"
    # encoder channels of its three stages (stride 2, 4, 4); tiny: (8, 16, 16)
    c.encoder_channels = (16, 32, 64)
    # convs after LAP: the first at stride 8, each further one halves the resolution; tiny: (16, 16)
    c.post_channels = (64, 64, 64)
    # hidden widths of the fully connected layers before the 8 outputs; tiny: (32,)
    c.fc_hidden = (256,)
    # reconstruction layer (geometry.reconstruct_fc): paper (f3 = a f1 + b f2), transposed, pivot1, pivot2, svd
    c.fc_parametrization = "paper"
    # start: () = fc_head.FC_INIT_PARAMS_BY_PARAMETRIZATION, or 9 numbers: row-major F in model-input pixels (a prior)
    c.fc_init_F = ()
    return c


class DeepF(nn.Module):
    """DeepF (see the module docstring). Call with ``image1``, ``image2`` ``(B, H, W)``, ``H``, ``W``
    multiples of 8; returns ``{"F": (B, 3, 3)}``."""

    encoder_channels: Sequence[int] = (16, 32, 64)
    post_channels: Sequence[int] = (64, 64, 64)
    fc_hidden: Sequence[int] = (256,)
    fc_parametrization: str = "paper"
    fc_init_F: Sequence[float] = ()

    @nn.compact
    def __call__(self, inputs: dict) -> dict[str, jax.Array]:
        b, h, w = check_images(inputs, multiple=2 * STRIDE)
        if len(self.post_channels) < 1:
            raise ValueError("model.post_channels: expected at least one value, got ()")
        check_fc_parametrization(self.fc_parametrization)
        if len(self.fc_init_F) not in (0, 9):
            raise ValueError("model.fc_init_F: expected () or 9 numbers (row-major F), "
                             f"got {len(self.fc_init_F)} numbers")
        x = jnp.concatenate(
            [standardize_images(inputs["image1"]), standardize_images(inputs["image2"])],
            axis=-1,
        )
        x = Encoder(tuple(self.encoder_channels), name="encoder")(x)
        x = location_aware_max_pool(x, STRIDE, (h, w))
        for i, c in enumerate(self.post_channels):
            stride = (1, 1) if i == 0 else (2, 2)
            x = nn.leaky_relu(nn.Conv(c, (3, 3), strides=stride, padding="SAME", name=f"post{i}")(x), 0.1)
        init = fc_init_params(self.fc_init_F, self.fc_parametrization, w, h) if self.fc_init_F else None
        params = FCHead(tuple(self.fc_hidden), self.fc_parametrization, init, name="fc_head")(x.reshape(b, -1))
        return {"F": fc_head_to_pixels(params, w, h, self.fc_parametrization)}
