# python -m recipes.sample_complexity task=reach_block 'encoders=[mae_sim,scratch_convnet]' 'demos=[20,40,60,80]' 'seeds=[0,1,2]'
# Success vs number of demos: one compare cell per (seed, demos), every encoder evaluated at each
# variation in turn; smaller demo sets are the first episodes of the largest (nested subsets).
# Every other key is recipes.compare's (its config is the base of this one).
defaults:
  - compare
  - override schema: sample_complexity
  - _self_

demos: [20, 40, 60, 80]   # strictly increasing; each seed's largest set is collected first
# 5 seeds: the seed-level test resolves a 30-point difference 45 % of the time, 50 points 89 % (3 seeds: 12 / 45 %; docs/studies.md)
seeds: [0, 1, 2, 3, 4]   # each seed: its own demos (seed s), BC init and batch order; the variations stay fixed

hydra:
  run:
    dir: outputs/sample_complexity/${task}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/sample_complexity/${now:%Y-%m-%d_%H-%M-%S}
