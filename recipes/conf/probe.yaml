# python -m recipes.probe ['encoders=[mae_sim,mae_sim_random]'] [seed=0] [demos=80]
# The paper's "understanding vision through action" probe with the Allegro hand: train on reaching
# the yellow cube alone, then evaluate the same policies, model by model at each fixed variation, on
# objects of another colour (wooden cube), another shape (yellow ball), both (blue cube: the hand
# should stay still) and the yellow cube with a distractor beside it. Every other key is
# recipes.compare's (its config is the base of this one).
defaults:
  - compare
  - override schema: probe
  - _self_

task: allegro_reach
encoders: [mae_sim, mae_sim_random]
env:
  objects: yellow_cube           # every training demo reaches the yellow cube
eval_sets:                       # the probes, each run on the 16 fixed positions
  wood_cube: {objects: wood_cube}              # the same shape, another colour
  yellow_ball: {objects: yellow_ball}          # the same colour, another shape
  blue_cube: {objects: blue_cube}              # another colour (the paper: the hand stays still)
  yellow_cube_distractor: {objects: yellow_cube, distractor: green_cylinder}   # the target among two objects

hydra:
  run:
    dir: outputs/probe/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/probe/${now:%Y-%m-%d_%H-%M-%S}
