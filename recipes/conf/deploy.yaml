# python -m recipes.deploy policy=<run dir | policy folder | [list]> robot=xarm7 [dry_run=false] [mode=evaluate]
# Loads the policies (frozen encoder rebuilt from each checkpoint's meta), checks them against the robot
# (embodiment, state / action size, camera, image size), builds the robot's env and only then moves it.
# A mistake is one `error: ...` line and exit code 2, before the robot moves.
defaults:
  - schema: deploy
  - _self_

policy: null             # a compare run dir (policies/<alias>/ + results.json), a policy folder, or a list
                         # (a run dir: the models its results.json lists; another policies/<alias>: refused)
robot: xarm7             # xarm7 | allegro
# true: the vendors' SDK fakes (FakeXArmAPI / FakeAllegroHand + a fake RealSense): no hardware is touched.
# Set dry_run=false to drive the real robot.
dry_run: true
# episode: one episode of one policy (alias= picks it from a run dir of several); prints each commanded
#   step and every guard that fired; writes episode.json and preview.png
# evaluate: the paper's protocol with an operator: at each fixed variation every model in turn, success
#   from a key press (y / n, r = void and rerun); results.json + report.md as a compare run's;
#   rerun the same command with the same hydra.run.dir to resume after an interruption
mode: episode
alias: null              # episode: which model of a run dir (null: its only one)
models: null             # evaluate: which models, in this order (null: every model of the runs, in their order)
variations: null         # evaluate: how many of the split's fixed variations; null = all (16 test, 9 val)
split: test              # test | val
max_steps: null          # per episode; null = the task's step limit
device: cpu              # where the encoder and controller run: cpu | cuda | auto
threads: null            # torch threads while the policy runs (null: torch's default)
preview: true            # preview.png (camera frame + action per joint) rewritten every step; a window where a display is
verbose: null            # print every step; null = on for an episode and for a dry run
cameras: null            # the env's cameras; null = the policies' camera
image_size: null         # the env's image side; null = the policies' (a policy of another size is refused)
# further options of the robot's env config, e.g. +env.ip=192.168.1.208 (xarm7), +env.channel=can0 (allegro),
# +env.control_dt=0.2, +env.max_delta=0.05
env: {}

hydra:
  run:
    dir: outputs/deploy/${robot}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
