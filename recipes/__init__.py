"""Hydra entry points (``python -m recipes.<name>``): each composes library calls, no loops of its own.

``compare``, ``scale``, ``report``, ``pretrain``, ``deploy``, ``record`` and ``convert`` are also the
commands ``mvp-<name>`` (``[project.scripts]``: each module's ``cli``, ``report``'s ``main``), the same
command line as ``python -m``.

Importing this package registers the recipes' config schemas (:mod:`recipes.schema`) in Hydra's
ConfigStore, which every recipe's YAML names first in its defaults list, and changes nothing else in
the process. Each recipe's ``main`` first calls
:func:`recipes.cli.setup_process`, which applies the process settings of
:func:`mvp_tr.core.runtime.apply_process_settings` (glibc's allocator keeping freed memory) and
prints them once. OpenMP keeps libgomp's default (idle threads spin briefly, then sleep): on a
2-core machine that ran a ViT-S MAE step 1.3-1.6x faster than ``OMP_WAIT_POLICY=PASSIVE``. Export
``OMP_WAIT_POLICY=PASSIVE`` when other busy processes share the cores (DataLoader workers on a small
machine; ``recipes.pretrain`` warns).
"""

from recipes import schema as schema  # noqa: E402  (the schemas, registered before any compose)
