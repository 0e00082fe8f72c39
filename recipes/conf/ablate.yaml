# python -m recipes.ablate study=modality task=reach_block 'seeds=[0,1,2]'
# The paper's ablations, each one study: a grid of conditions (dotted overrides of the compare
# config) x seeds, one compare cell each, every encoder of a cell evaluated at each variation in
# turn; then one report (bars per condition and encoder). Every other key is recipes.compare's.
defaults:
  - compare
  - override schema: ablate
  - _self_

study: null              # a name from `studies` below (required)
# 5 seeds: the seed-level test resolves a 30-point difference 45 % of the time, 50 points 89 % (3 seeds: 12 / 45 %; docs/studies.md)
seeds: [0, 1, 2, 3, 4]
demos: 80               # one count (a sample-complexity study is recipes.sample_complexity)

studies:
  camera:               # wrist vs table camera, the same encoders
    wrist: {camera: wrist}
    table: {camera: table}
  modality:             # the controller's inputs
    image_and_proprio: {}
    image_only: {controller.use_state: false}
    proprio_only: {controller.use_image: false}
  features:             # standardised frozen features (default) vs MVP's raw features
    standardised: {}
    raw: {controller.normalize_features: false, controller.normalize: false}
  augmentation:         # BC augmentation (none exists in MVP): each kind alone, then all together
    none: {}
    color_jitter: {augment.color_jitter: 0.4}
    shift: {augment.shift: 8}
    blur: {augment.blur: 0.5}
    grayscale: {augment.grayscale: 0.2}
    joint_noise: {augment.joint_noise: 0.01}
    all: {augment.color_jitter: 0.4, augment.shift: 8, augment.blur: 0.5, augment.grayscale: 0.2, augment.joint_noise: 0.01}
  scratch_arch:         # from-scratch architectures, end to end on pixels, in one cell
    all: {encoders: [scratch_convnet, scratch_resnet18, scratch_resnet50, scratch_vit_base]}
  clip_arch:            # CLIP RN50 vs ViT-B/16 (published weights: place them first, python -m encoders list)
    all: {encoders: [clip_rn50, clip_vit_b16]}
  finetune:             # the paper fine-tunes ViT-S HoI and CLIP RN50: frozen vs fine-tuned, in one cell
    all: {encoders: [vits_frozen, vits_finetuned, rn50_frozen, rn50_finetuned]}

encoder_defs:
  vits_frozen: {name: mae_vit_small, weights: published}
  vits_finetuned: {name: mae_vit_small, weights: published, finetune: true}
  rn50_frozen: {name: clip_rn50, weights: published}
  rn50_finetuned: {name: clip_rn50, weights: published, finetune: true}

hydra:
  run:
    dir: outputs/ablate/${task}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/ablate/${now:%Y-%m-%d_%H-%M-%S}
