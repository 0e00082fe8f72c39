"""The data layer: demonstrations on disk and the frozen-encoder feature cache.

* :class:`EpisodeWriter` / :class:`EpisodeDataset` — one memmap TensorDict per episode,
  published atomically, verified against a sha256 manifest (``episodes.py``).
* :func:`collect_demos` — fill a dataset with expert rollouts; :func:`collect_task_demos` and
  :func:`demo_dir` do it for a registered task at its canonical folder (``demos.py``).
* :func:`cached_features` — features of a frozen encoder, computed once per
  (dataset, encoder, camera) and memmapped (``features.py``).

Test doubles of an env and an encoder live in :mod:`mvp_tr.testing` (not imported here).
"""

from .demos import collect_task_demos, demo_dir, env_options
from .episodes import EpisodeDataset, check_demos, collect_demos
from mvp_tr.data.storage import EpisodeRejected
from mvp_tr.data.writer import EpisodeWriter
from .features import cached_features, feature_cache_key

__all__ = ["env_options", "EpisodeWriter", "EpisodeDataset", "EpisodeRejected", "collect_demos", "check_demos",
           "collect_task_demos", "demo_dir", "cached_features", "feature_cache_key"]
