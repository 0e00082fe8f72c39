# python -m recipes.collect task=reach_block demos=20
# Demos go to mvp_tr.data.demo_dir(task, cameras, image_size, seed, data_root), not the run dir,
# so recipes.compare reuses them. Re-running with a larger `demos` only records the missing ones.
defaults:
  - schema: collect
  - _self_

task: reach_block        # a name from tasks.list_tasks()
demos: 20                # successful expert episodes wanted (> 0)
seed: 0                  # env seed; attempt a runs after env.set_seed(seed * 1000000 + a): seeds share no episode
cameras: [wrist]         # recorded cameras (wrist, table); quote lists in a shell: 'cameras=[wrist,table]'
image_size: 224          # frame height = width (px)
max_steps: null          # episode step limit; null = the task's own
only_success: true       # drop episodes where the expert failed
max_attempts: null       # rollouts allowed; null = 3 x missing + 10
data_root: null          # project data folder (demos in <data_root>/demos); null = $MVP_TR_HOME or ~/.cache/mvp_tr
num_envs: null           # null = one env in this process; N = N simulator processes (N episodes per round)
progress: true
robot: builtin         # builtin | menagerie (MuJoCo Menagerie's ufactory_xarm7 from a local copy)
menagerie_path: null     # folder of a mujoco_menagerie checkout (or set MVP_TR_MENAGERIE)
