# python -m recipes.compare [task=...] ['encoders=[mae_sim,scratch_convnet]'] [demos=20] [seed=0] [split=val]
# Collects (or reuses) expert demos, caches frozen-encoder features, trains one BC policy per
# encoder and evaluates all of them under the fixed-variation protocol. Every contender's weights
# are checked before any of that (a missing file fails at once, naming every missing file).
# Validated against recipes.schema.Compare: a value of the wrong type (demos=abc) fails before any work.
defaults:
  - schema: compare
  - _self_

task: reach_block
# aliases from encoder_defs below, or any registry name or alias, which means here what it means to
# encoders.create_encoder (published weights; weights after a colon: mae_vit_small:random):
# mae (MVP's ViT-B), clip, imagenet, r3m, vip, vc1, dinov2 ... (python -m encoders list);
# oracle_state: the same controller and BC on the task's privileged state (what its expert reads:
# object and goal poses, the door angle) plus proprio, no pixels: the pipeline's upper bound
encoders: [oracle_state, mae_sim, mae_sim_random, scratch_convnet]
demos: 80               # the paper collects 80 per task (20-80 in its sample-complexity study)
# test: the 16 reported variations; val: the validation split (9 fixed positions off the test grid),
# where defaults and hyper-parameters are chosen; its report says so in a banner
split: test
variations: null        # how many of the split's variations; null = all (16 test, 9 val)
seed: 0
camera: wrist
image_size: 224
# demos and the feature cache live here (default: $MVP_TR_HOME or ~/.cache/mvp_tr)
data_root: null
# a recorded episode dataset instead of the simulator (imported by recipes.convert from Open-X RLDS or
# LeRobot, or recorded by recipes.record): BC on its train episodes, then an OFFLINE evaluation, the
# action error on held-out episodes (no success rate; mvp_tr.study.offline). task, demos, camera and
# image_size not given are the dataset's (its task, every train episode, wrist or its only camera,
# its frame size); split, variations, eval_sets, env, robot, collect_envs, eval_envs, ray are refused.
data: null
dataset: null           # the same as data= (its older name)
offline:
  heldout: 0.2       # share of episodes held out: a numpy default_rng(split_seed) permutation's first
  split_seed: 0      #   max(1, round(heldout * n)), at most n - 1; the same split for every seed=
  draws: 10000       # bootstrap draws of the intervals over held-out episodes
progress: true
# simulator worker processes (tasks.make_env(num_envs=N), torchrl's ParallelEnv); null = one env in
# this process. Evaluation gives the same trials either way (N variations at a time, every model on
# each block in turn); N-worker demos are another, equally valid dataset (folder suffix -envsN).
collect_envs: null
eval_envs: null
# demos and evaluation rollouts on Ray workers, for when one machine is not enough (the [ray] extra;
# mvp_tr.study.parallel): workers=N, address=null (a local cluster) | auto | <head>:<port>. The trials are
# the same; Ray-collected demos are another dataset (folder suffix -rayN)
ray:
  workers: null
  address: null
# where encoders, feature caching, BC and the policies run: auto (CUDA if visible) | cpu | cuda | cuda:1;
# the simulator stays on the CPU; precision=auto follows the device (bf16 where it is native)
device: auto
# a run dir whose results.json was made from this same config is not recomputed (a multirun rerun
# with the same hydra.sweep.dir resumes: finished jobs return at once)
resume: true
# a run dir holds one config: one holding results.json or policies/ of another config is refused
# before any work; true: replace them whole (built aside, swapped in when this run is done: no
# policy of the other config survives). A study applies it to each of its cells
overwrite: false
robot: builtin          # builtin | menagerie (MuJoCo Menagerie's ufactory_xarm7 from a local copy)
menagerie_path: null     # folder of a mujoco_menagerie checkout (or set MVP_TR_MENAGERIE)
# further options of the task's env (tasks.config_class(task)), for demos and evaluation alike:
# +env.objects=yellow_cube (allegro_reach), +env.max_delta=0.05 ...
env: {}
# held-out evaluation conditions, every model run on each after the task's own variations and
# reported apart: null = the task's own (allegro_reach: its 45 unseen objects in 3 blocks of the
# variations), {} = none, or name -> env options: '+eval_sets={wood: {objects: wood_cube}}'
eval_sets: null

encoder_defs:
  # the project's own MAE: ViT-tiny/16 at 112 px pre-trained here on rendered sim frames, built on
  # first use (its full schedule, minutes on a CPU) and cached (mvp_tr.mae.mae_sim_path)
  mae_sim: {name: mae_vit_tiny_112, weights: sim}
  # the same architecture and input size with random weights: what pre-training adds
  mae_sim_random: {name: mae_vit_tiny_112, weights: random}
  # the same two with the "grid" feature instead of the paper's CLS token: the patch tokens average-pooled to
  # 3 x 3 cells of the image and flattened (9 x 192), so the controller sees where things are (docs/compare.md)
  mae_sim_grid: {name: mae_vit_tiny_112, weights: sim, feature: grid}
  mae_sim_random_grid: {name: mae_vit_tiny_112, weights: random, feature: grid}

# The next three sections are the library's configuration (mvp_tr.config: ControllerConfig, BCConfig,
# AugmentConfig): their defaults apply unless set here or on the command line (--cfg job shows them all).
#
# controller: hidden (null = the task's width: [256,128,64]; [512,256,128] for pick_sink), proj_dim (each
#   linear projection before the concat), normalize (state and action) and normalize_features (each frozen
#   feature dimension; both false = MVP's raw units), use_image / use_state (the modality ablation,
#   recipes.ablate study=modality: drop one input), mvp_exact (MVP's code exactly, docs/decisions.md and
#   mvp_tr.policy: raw units, the frozen ViT's final LayerNorm trained with the controller, default-init
#   projections, the gripper action x 0.2 in the loss, static frames dropped; the xArm7 tasks only)
controller: {}

# bc: frozen encoders on cached features, MVP's schedule (epochs, warmup_epochs, batch_size, lr,
#   weight_decay, min_lr_ratio, grad_clip, precision); the seed is the run's
bc:
  seed: ${seed}

# bc_end_to_end: scratch / finetune on pixels. MVP trains them on its schedule too; here 40 epochs with 4 of
# warm-up at batch 64 by default because on 2 CPU cores one scratch_convnet epoch at 80 demos takes 23-70 s
# (17 ms per frame; MVP's 400 epochs: 2.5-8 h per contender and seed, 10x the rest of a compare cell;
# docs/decisions.md). MVP's schedule: +preset=paper, or bc_end_to_end.epochs=400 bc_end_to_end.warmup_epochs=40
# bc_end_to_end.batch_size=128 (on a GPU, or where the time is there)
bc_end_to_end:
  epochs: 40
  batch_size: 64
  warmup_epochs: 4
  seed: ${seed}

logger:                      # torchrl's loggers (get_logger), under <run dir>/logs/compare: BC loss and lr per
  backend: csv               #   epoch, success per contender and variation; csv | tensorboard | wandb | mlflow | none
  video: false               # true: every evaluation rollout as a video (torchrl's VideoRecorder)

# augment: BC augmentation, all off by default (recipes.ablate study=augmentation). Frozen encoders: the
#   feature cache holds `copies` augmented copies per frame and each BC sample draws one; end to end: each
#   batch is augmented on the fly. color_jitter (strength), shift (pixels, pad + crop back), blur and
#   grayscale (probabilities), joint_noise (std in rad on the proprio input); seed seeds the cached copies
augment:
  seed: ${seed}

hydra:
  run:
    dir: outputs/compare/${task}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/compare/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
