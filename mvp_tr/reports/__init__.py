"""Reports a reader looks at: :mod:`~mvp_tr.reports.run` (one run's ``report.md`` and bar chart),
:mod:`~mvp_tr.reports.study` (tables and figures pooled over runs: what ``recipes.report`` runs) and
:mod:`~mvp_tr.reports.offline` (the action-error report of an offline comparison)."""
