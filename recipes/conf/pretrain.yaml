# MAE pre-training (python -m recipes.pretrain). With no arguments: the embedded default, a ViT-tiny
# pre-trained on rendered sim frames in <= 10 minutes on 2 CPU cores (its schedule lives in
# data/sim.yaml). Every key is documented in mvp_tr.mae.engine.PretrainConfig, the schema this file
# is validated against. MAE's paper recipe: blr 1.5e-4, weight decay 0.05, betas (0.9, 0.95),
# effective batch 4096 (batch_size x accum_iter x processes), warm-up 40 of 400-1600 epochs.
# The schedule keys below are a short toy run (data=folder); data=ego and data=hoi bring the paper's
# schedule of that data (400 / 1600 epochs, warm-up 40, lr scaled to the batch), data=sim the embedded one.
defaults:
  - pretrain_schema
  - _self_
  - model: vit_tiny_sim
  - data: sim

epochs: 6
batch_size: 64
accum_iter: 1
blr: 1.5e-4
warmup_epochs: 1.0
weight_decay: 0.05
amp: auto
attention: auto
seed: 0
checkpoint_every: 500
keep_checkpoints: 3
resume: auto
logger: csv
log_every: 10
vis_every: 0
vis_images: 8
time_limit_min: null
