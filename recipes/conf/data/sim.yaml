# @package _global_
# The embedded default: random scenes around the project's xArm7 (tasks.random_scene_renderer),
# cached in the user cache, and the short-run schedule that fits in 10 minutes on 2 CPU cores
# (mvp_tr.mae.engine.embedded_config). data.root=<folder> keeps this schedule but reads the folder;
# data=folder / data=ego use the general schedule of pretrain.yaml instead.
data:
  root: null
  sources: null
  sim_frames: 12000
  sim_size: 112
  sim_seed: 0
  num_workers: 0  # frames are in memory: in-process crops, all cores for the OpenMP threads (mvp_tr.core.runtime)
epochs: 4
batch_size: 128
blr: 1.5e-3
warmup_epochs: 0.5
time_limit_min: 9.0
