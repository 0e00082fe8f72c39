"""What a run leaves behind: :mod:`~mvp_tr.results.document` (``results.json``: built, checked,
read; the config hash), :mod:`~mvp_tr.results.folder` (a run dir claimed, resumed, swapped in),
:mod:`~mvp_tr.results.groups` (runs pooled over seeds with seed-level statistics) and
:mod:`~mvp_tr.results.log` (torchrl's loggers for scalars and rollout videos)."""
