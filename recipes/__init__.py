"""Hydra entry points (``python -m recipes.<name>``): each composes library calls, no loops of its own."""
