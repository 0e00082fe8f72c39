# hydra/launcher=slurm: each job of a multirun as a SLURM job (hydra-submitit-launcher).
#   python -m recipes.compare -m hydra/launcher=slurm hydra.launcher.partition=gpu seed=0,1,2 task=pick_cube,pick_fruit
#   python -m recipes.sample_complexity -m hydra/launcher=slurm 'seeds=[0,1,2]' task=pick_cube,pick_fruit
# Set the partition / account of your cluster on the command line or in a copy of this file.
defaults:
  - submitit_slurm
  - _self_

timeout_min: 240
cpus_per_task: 8
gpus_per_node: 1
tasks_per_node: 1
mem_gb: 64
nodes: 1
partition: null
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
