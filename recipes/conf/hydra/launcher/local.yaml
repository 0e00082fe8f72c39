# hydra/launcher=local: a multirun's jobs in parallel local processes (hydra-joblib-launcher, loky).
#   python -m recipes.compare -m hydra/launcher=local hydra.launcher.n_jobs=2 seed=0,1,2
# Each job is a fresh process that applies its own process settings. The jobs share the cores: give
# each fewer torch threads, e.g. OMP_NUM_THREADS=1 before the command for n_jobs = the core count.
defaults:
  - joblib
  - _self_

n_jobs: 2          # parallel jobs; -1 = one per core
backend: loky      # separate processes (MuJoCo's renderer and torch's threads are per process)
