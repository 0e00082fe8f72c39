"""Hydra entry points (``python -m recipes.<name>``): each composes library calls, no loops of its own.

The package sets the process environment once, before any recipe imports torch or mujoco:
``MUJOCO_GL=egl`` (headless rendering) and ``OMP_WAIT_POLICY=PASSIVE`` (idle OpenMP threads sleep
instead of spinning: on a shared 2-core machine spinning threads made an MAE step ~12x slower,
5.2 vs 63.6 img/s). Both are ``setdefault``: a value the user exported wins.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
