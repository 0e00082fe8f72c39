# python -m recipes.convert from=rlds src=/data/berkeley_mvp_converted_externally_to_rlds/0.1.0 out=/data/mvp
# python -m recipes.convert from=lerobot src=/data/lerobot/my_set out=/data/ours/my_set
# python -m recipes.convert to=lerobot src=~/.cache/mvp_tr/demos/reach_block-wrist-224px-seed0 out=/data/lerobot/reach
# Imports resume: rerunning an interrupted one continues. The output folder is printed last.
# A file the source's metadata lists missing or empty, columns unlike its metadata, or an import that
# rejects every episode: one error line, exit 2, no folder. Rejections are counted per reason at the end.
defaults:
  - schema: convert
  - _self_

from: null               # rlds | lerobot: import src into our episode format at out
to: null                 # lerobot: export our episode dataset src as a LeRobot v3 dataset at out (must be new)
src: null                # the folder to read
out: null                # the folder to write (from=rlds: one dataset per task, out/<task>)
image_size: null         # frame side; null = 224 for rlds (after MVP's 448 crop), the stored size for lerobot
episodes: null           # imports stop once out holds this many episodes; null = all
tasks: null              # from=rlds: only these tasks, e.g. '[pick_up_the_yellow_cube]'; from=lerobot: the one task
gripper_action: delta    # from=rlds: delta (the envs' capped gripper-target change) | absolute (0 open .. 1 closed)
cameras: null            # from=lerobot: {video key: our camera}; null: observation.images.<wrist|table> or the one
crop: center             # from=lerobot with image_size: center | mvp | none
state_key: observation.state   # from=lerobot: the features that become the state and the action
action_key: action
vcodec: libx264          # to=lerobot: the video encoder (yuv420p), its quality and keyframe interval
crf: 18
gop: 2
fsync: false             # imports: make every published episode durable against power loss
progress: true
