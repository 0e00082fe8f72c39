# python -m recipes.scale model=vitl                      # ViT-L/256 Ego beside MVP's ViT-S HoI and ViT-B Ego
# python -m recipes.scale 'cells=[vits_hoi,vitb_ego,vitl_ego]' 'seeds=[0,1,2]' task=pick_fruit
# python -m recipes.scale 'model=[vits,vitb,vitl]' 'data=[hoi,ego]'   # the cross product
# python -m recipes.scale preset=laptop                 # the laptop study: ViT-tiny / ViT-S x 3k / 12k sim frames
# A list of (model, pre-training data) MAE encoders, all frozen and compared in one cell per seed
# (every encoder evaluated at each variation in turn). Each cell's encoder: weights.<model>_<data>=PATH,
# else the published MVP checkpoint, else (pretrain=true) pre-trained here on the cell's data with the
# paper's schedule of that data (recipes/conf/pretrain/data/<data>.yaml). Every other key is recipes.compare's.
defaults:
  - compare_config        # recipes/conf/compare.yaml (recipes/scale.py stores it)
  - _self_
  - optional preset: null
  - override schema: scale

# the study's cells, <model>_<data>, e.g. '[vits_hoi,vitb_ego,vitl_ego]': each must be buildable; null = model x data
cells: null
model: [vits, vitb, vitl]  # the cross product's models (cells=null); a cell with no source is listed and left out
data: [hoi, ego]           # ... and its datasets
# published: with model= / data=, also run the published cells (on data=) of models smaller than the
# largest in model= (model=vitl: ViT-S HoI and ViT-B Ego beside ViT-L/256 Ego, the paper's model-size axis); none
beside: published
weights:                   # weights.vits_hoi=/path/encoder.pth (or a recipes.pretrain run dir); a new cell: +weights.<cell>=
  vits_hoi: null
  vits_ego: null
  vitb_hoi: null
  vitb_ego: null
  vitl_hoi: null
  vitl_ego: null
pretrain: false            # pre-train cells that have neither a path nor published weights (the paper's schedule per data)
data_base: null            # folder holding the datasets of recipes/conf/pretrain/data/<data>.yaml (pretrain=true)
pretrain_overrides: []     # extra recipes.pretrain overrides for every pre-trained cell, e.g. 'pretrain_overrides=["epochs=100"]'
# the cells of the paper's scaling figure (Fig. "Scaling model and data": ViT-S vs ViT-B on HoI, ViT-B on
# Ego, ViT-B -> ViT-L on Ego); the report lists each that did not run and why. MVP published vits_hoi,
# vitb_ego and vitl_ego; vitb_hoi needs weights.vitb_hoi= or pretrain=true
figure: [vits_hoi, vitb_hoi, vitb_ego, vitl_ego]
axis_names: {vits: ViT-S, vitb: ViT-B, vitl: ViT-L/256}   # the report's model-size axis labels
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
