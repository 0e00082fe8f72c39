"""Behaviour cloning: :mod:`~mvp_tr.bc.train` (torchrl's ``BCLoss`` on cached features or end to end on
pixels, MVP's schedule) and :mod:`~mvp_tr.bc.saved` (a trained policy as ``model.safetensors`` +
``config.json``, and loading it back)."""
