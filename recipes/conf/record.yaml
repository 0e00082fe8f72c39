# python -m recipes.record robot=xarm7 device=vive task=reach_block episodes=20
# Teleoperated demos on the real robot (mvp_tr.deploy.record): the device starts / stops each episode, each kept
# one is written crash-safe (fsync) with its measured rate and a contact sheet in <out>/review/.
# A mistake (unknown robot or device, a device that cannot drive the robot) is one `error: ...` line, exit 2.
defaults:
  - schema: record
  - _self_

robot: xarm7             # xarm7 | allegro
device: vive             # xarm7: vive | keyboard | spacemouse | kinesthetic; allegro: hand
task: reach_block        # the task the demos are for: its step limit, recorded in meta.json
episodes: 10             # episodes to add to the dataset (> 0)
# record: record `episodes` more; replay: send episode `episode`'s actions back through the robot (to judge it);
# delete: move episode `episode` to <out>/deleted/ and rewrite meta.json
mode: record
episode: null            # replay / delete: the episode's index (its contact sheet is review/episode_<index>.png)
out: null                # dataset folder; null = <data_root>/teleop/<task>-<robot>-<YYYYMMDD>
data_root: null          # null = $MVP_TR_HOME or ~/.cache/mvp_tr
# true: the vendors' SDK fakes (FakeXArmAPI / FakeAllegroHand + a fake RealSense) and a scripted operator on the
# chosen device's own protocol (fake SteamVR, key list, evdev records, loopback UDP): runs without hardware
dry_run: false
dry_run_steps: 5         # dry run: steps of each scripted episode
max_steps: null          # per episode; null = the task's step limit
force_fps: false         # keep an episode whose achieved rate is > 10 % off the control rate
cameras: [wrist]         # the robot env's cameras ([] for the Allegro on joint angles alone)
image_size: 224
progress: true
# further options, e.g. +env.ip=192.168.1.208 (xarm7), +env.channel=can0 (allegro), +env.control_dt=0.2;
# +device_options.port=9870 (hand), +device_options.path=/dev/input/event5 (spacemouse), +device_options.role=left (vive);
# +teleop.scale=0.5 (vive motion -> robot), +teleop.scaling=1.6 (hand size ratio)
env: {}
device_options: {}
teleop: {}
