# MAE pre-training (python -m recipes.pretrain). With no arguments: the embedded default, a ViT-tiny
# pre-trained on rendered sim frames in <= 10 minutes on 2 CPU cores. Every key is documented in
# mvp_tr.mae.engine.PretrainConfig (the schema this file is validated against).
defaults:
  - pretrain_schema
  - model: vit_tiny_sim
  - data: sim
  - _self_

epochs: 6
batch_size: 64
accum_iter: 1
blr: 1.5e-4
warmup_epochs: 1.0
weight_decay: 0.05
amp: auto
seed: 0
checkpoint_every: 500
keep_checkpoints: 3
resume: auto
logger: csv
log_every: 10
vis_every: 0
vis_images: 8
