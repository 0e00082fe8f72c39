"""Hydra entry points (``python -m recipes.<name>``): each composes library calls, no loops of its own.

The package sets the process up once, before any recipe imports torch or mujoco:
``MUJOCO_GL=egl`` (headless rendering; ``setdefault``, a value the user exported wins) and glibc's
allocator keeping freed memory (:func:`mvp_tr.runtime.keep_freed_memory`). OpenMP keeps libgomp's
default (idle threads spin briefly, then sleep): on this 2-core machine that ran a ViT-S MAE step
1.3-1.6x faster than ``OMP_WAIT_POLICY=PASSIVE``. Export ``OMP_WAIT_POLICY=PASSIVE`` when other busy
processes share the cores (DataLoader workers on a small machine; ``recipes.pretrain`` warns).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from mvp_tr.runtime import keep_freed_memory  # noqa: E402  (imports no torch)

keep_freed_memory()
