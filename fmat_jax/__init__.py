"""fmat_jax: end-to-end fundamental matrix estimation in JAX/Flax.

Convention everywhere: ``x2ᵀ F x1 = 0`` in pixel coordinates of the images as given;
``F`` maps a point of image 1 to its epipolar line in image 2.
"""

__version__ = "0.1.0"
