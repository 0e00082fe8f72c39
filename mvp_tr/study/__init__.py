"""The comparisons: :mod:`~mvp_tr.study.compare` (demos, features, one BC policy per contender, the
fixed-variation protocol: what ``recipes.compare`` runs), its parts (:mod:`~mvp_tr.study.contenders`,
:mod:`~mvp_tr.study.inputs`, :mod:`~mvp_tr.study.parallel`), :mod:`~mvp_tr.study.offline` (a
recorded dataset instead of the simulator), :mod:`~mvp_tr.study.cells` (many runs, resumable) and
:mod:`~mvp_tr.study.scale` (the paper's model-size and data study)."""
