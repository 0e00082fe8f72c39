"""The base every layer may import: keys, safe I/O and checkpoints, cache paths, process settings.

``encoders/`` and ``tasks/`` import nothing of ``mvp_tr`` but this sub-package, and this
sub-package imports nothing else of ours (an import-linter contract in ``pyproject.toml``, checked
by ``tests/test_layers.py``).

* :mod:`mvp_tr.core.keys` — every TensorDict key, once;
* :mod:`mvp_tr.core.checkpoint` — ``weights_only`` loading, atomic saves, verified downloads;
* :mod:`mvp_tr.core.paths` — the cache root ``$MVP_TR_HOME``;
* :mod:`mvp_tr.core.runtime` — process settings, applied by the recipes' entry points only;
* :mod:`mvp_tr.core.gym_ids` — the tasks' gymnasium ids, registered by ``import mvp_tr`` without a task;
* :mod:`mvp_tr.core.lazy` — names a package imports on first use (``from mvp_tr import compare``).

Importing it changes no process state, with one documented exception kept here and nowhere else:
``MUJOCO_GL`` defaults to ``egl`` (headless rendering) when the user has not chosen a backend,
because MuJoCo reads it once, when it is first imported (by ``tasks`` or by ``torchrl.envs``).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # the one import-time default of the project (see above)
