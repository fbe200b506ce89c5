"""Runs of the learned full-resolution refiner (``fmat_jax.models.refiner``, ``model.name = "refiner"``):
one module per real set, each ``get_config()`` a ``fmat_jax.refiner_lib`` config for ``train.py``."""
