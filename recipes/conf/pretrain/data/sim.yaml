# @package _global_
# The sim default: random scenes around the project's xArm7 (tasks.random_scene_renderer),
# cached in the user cache, and the short-run schedule that fits in 10 minutes on 2 CPU cores
# (mvp_tr.mae.config.mae_sim_config, where its values are stated: read here through
# the mae_sim resolver; the frame count, size and seed are DataConfig's defaults). data.root=<folder> keeps this schedule but reads the folder;
# data=folder / data=ego use the general schedule of pretrain.yaml instead.
data:
  num_workers: ${mae_sim:data.num_workers}   # frames are in memory: in-process crops, all cores for the OpenMP threads
epochs: ${mae_sim:epochs}
batch_size: ${mae_sim:batch_size}
blr: ${mae_sim:blr}
warmup_epochs: ${mae_sim:warmup_epochs}
time_limit_min: ${mae_sim:time_limit_min}
