# hydra/launcher=local: a multirun's jobs in parallel local processes (hydra-joblib-launcher, loky).
#   python -m recipes.compare -m hydra/launcher=local hydra.launcher.n_jobs=2 seed=0,1,2
# Each job is a fresh process that applies its own process settings. The jobs share the cores: joblib's
# loky backend already gives each job cores // n_jobs OpenMP/BLAS threads unless OMP_NUM_THREADS is set.
# Runs started side by side by hand (a shell loop) need OMP_NUM_THREADS=1 themselves: two 2-thread
# compare runs on 2 cores trained BC 2-3x slower (2026-12-18, measured).
defaults:
  - joblib
  - _self_

n_jobs: 2          # parallel jobs; -1 = one per core
backend: loky      # separate processes (MuJoCo's renderer and torch's threads are per process)
