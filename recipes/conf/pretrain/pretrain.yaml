# MAE pre-training (python -m recipes.pretrain). With no arguments: the project's own MAE, a ViT-tiny
# pre-trained on rendered sim frames in <= 10 minutes on 2 CPU cores (model=vit_tiny_sim data=sim: the
# values of mvp_tr.mae.config.mae_sim_config). Every key, its type and its default are
# mvp_tr.mae.config.PretrainConfig's, the schema this file is composed onto; set any on the command line
# (--cfg job shows them all). Its top-level defaults are a short toy run (6 epochs, batch 64: data=folder);
# data=ego and data=hoi bring the paper's schedule of that data (400 / 1600 epochs, warm-up 40, MAE's blr
# 1.5e-4 and weight decay 0.05, lr scaled to the batch: effective batch = batch_size x accum_iter x processes,
# the paper's 4096), data=sim the project's own.
defaults:
  - pretrain_schema
  - _self_
  - model: vit_tiny_sim
  - data: sim

