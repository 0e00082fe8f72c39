# python -m recipes.scale model=vitl                      # ViT-L/256 on HoI and Ego (the paper's scaling figure)
# python -m recipes.scale 'model=[vits,vitb,vitl]' 'data=[hoi,ego]' 'seeds=[0,1,2]' task=pick_fruit
# python -m recipes.scale preset=embedded                 # the laptop grid: ViT-tiny / ViT-S x 3k / 12k sim frames
# A grid of (model, pre-training data) MAE encoders, all frozen and compared in one cell per seed
# (every encoder evaluated at each variation in turn). Each cell's encoder: weights.<model>_<data>=PATH,
# else the published MVP checkpoint, else (pretrain=true) pre-trained here on the cell's data.
# Every other key is recipes.compare's.
defaults:
  - compare
  - _self_
  - optional preset: null

model: [vits, vitb, vitl]  # rows of the grid, smallest first
data: [hoi, ego]           # columns, smallest first
weights:                   # weights.vits_hoi=/path/encoder.pth (or a recipes.pretrain run dir); a new cell: +weights.<cell>=
  vits_hoi: null
  vits_ego: null
  vitb_hoi: null
  vitb_ego: null
  vitl_hoi: null
  vitl_ego: null
pretrain: false            # pre-train cells that have neither a path nor published weights
data_base: null            # folder holding the datasets of recipes/conf/data/<data>.yaml (pretrain=true)
pretrain_overrides: []     # extra recipes.pretrain overrides for every pre-trained cell, e.g. '[epochs=100]'
# 5 seeds: the seed-level test resolves a 30-point difference 45 % of the time, 50 points 89 % (3 seeds: 12 / 45 %; docs/studies.md)
seeds: [0, 1, 2, 3, 4]

models:                    # name -> the registry architecture it is evaluated as, and its pre-training model config
  vits: {encoder: mae_vit_small, pretrain_model: vit_small}
  vitb: {encoder: mae_vit_base, pretrain_model: vit_base}
  vitl: {encoder: mae_vit_large_256, pretrain_model: vit_large_256}   # the paper's ViT-L at 256 px
datasets:                  # name -> its pre-training data config and the published cells trained on it
  hoi:
    pretrain_data: hoi
    pretrain_overrides: []
    published: {vits: mae_vit_small.mvp_hoi}
  ego:
    pretrain_data: ego
    pretrain_overrides: []
    published: {vitb: mae_vit_base.mvp_ego, vitl: mae_vit_large_256.mvp_ego}

hydra:
  run:
    dir: outputs/scale/${task}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/scale/${now:%Y-%m-%d_%H-%M-%S}
