# @package _global_
# The laptop scale grid: ViT-tiny and ViT-S (both 112 px, the sim decoder and schedule:
# 4 epochs, batch 128) x 3,000 and 12,000 rendered sim frames, on reach_block, 3 seeds.
# tiny_sim12k is exactly the sim default, so it is the default's cached MAE; the other three
# are pre-trained once and cached by config. python -m recipes.scale preset=laptop
task: reach_block
model: [tiny, small]
data: [sim3k, sim12k]
pretrain: true
# 5 seeds: the seed-level test resolves a 30-point difference 45 % of the time, 50 points 89 % (3 seeds: 12 / 45 %; docs/studies.md)
seeds: [0, 1, 2, 3, 4]
figure: []              # not the paper's figure: nothing of it is expected here
axis_names: {tiny: ViT-tiny, small: ViT-S}
weights: {tiny_sim3k: null, tiny_sim12k: null, small_sim3k: null, small_sim12k: null}
models:
  tiny: {encoder: mae_vit_tiny_112, pretrain_model: vit_tiny_sim}
  small: {encoder: mae_vit_small_112, pretrain_model: vit_small_sim}
datasets:
  sim3k: {pretrain_data: sim, pretrain_overrides: [data.sim_frames=3000], published: {}}
  sim12k: {pretrain_data: sim, pretrain_overrides: [data.sim_frames=12000], published: {}}
