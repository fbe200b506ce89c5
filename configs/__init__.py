"""Experiment configs: ``configs/<name>.py`` files with ``get_config()`` (flax's convention)."""
