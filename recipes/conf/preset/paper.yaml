# @package _global_
# The paper's comparison at its scale: python -m recipes.compare -m +preset=paper [hydra/launcher=slurm]
defaults:
  - override /hydra/launcher: local
encoders: [oracle_state, mae, clip, imagenet, scratch]
demos: 80
device: cuda
bc_end_to_end: {epochs: 400, warmup_epochs: 40, batch_size: 128}   # MVP's schedule end to end too
hydra:
  sweeper:
    params:
      task: reach_block,push_cube,pick_cube,close_fridge,pick_fruit,pick_sink
      seed: 0,1,2
