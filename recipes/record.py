"""Record teleoperated demos on the real robot: ``python -m recipes.record robot=xarm7 device=vive task=reach_block``.

    python -m recipes.record robot=xarm7 device=keyboard task=reach_block episodes=2 dry_run=true   # no hardware
    python -m recipes.record robot=xarm7 device=vive task=pick_cube episodes=20 +env.ip=192.168.1.208
    python -m recipes.record robot=allegro device=hand task=allegro_reach cameras=[] +device_options.port=9870
    python -m recipes.record robot=xarm7 device=vive task=pick_cube mode=replay episode=3 +env.ip=...
    python -m recipes.record robot=xarm7 device=vive task=pick_cube mode=delete episode=3

Devices: ``vive`` (grip = clutch, trigger = gripper, menu = start / stop, trackpad = discard), ``keyboard``
(w/s a/d r/f u/o i/k j/l, g, Enter, x, q), ``spacemouse``, ``kinesthetic`` (the arm in manual mode; keys
for events), ``hand`` (21 keypoints over UDP, Allegro). Overrides in ``recipes/conf/record.yaml``.
Prints the dataset folder last.
"""

from __future__ import annotations

from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

MODES = ("record", "replay", "delete")


def run(cfg: DictConfig) -> Path:
    """Check ``cfg`` (a mistake is a :class:`~mvp_tr.core.errors.UserError` before the robot is built),
    then record, replay or delete as ``mode`` says; returns the dataset folder."""
    from mvp_tr.core.errors import UserError
    from mvp_tr.data import EpisodeDataset
    from tasks.real.base import make_robot_env
    from mvp_tr.deploy.record import delete_episode, record_demos, replay, teleop_dir
    from tasks.real.teleop import check_device, make_device, make_teleop

    c = OmegaConf.to_container(cfg, resolve=True)
    check_device(c["robot"], c["device"])
    mode, k = c["mode"], c["episode"]
    if mode not in MODES:
        raise UserError(f"mode={mode!r} is unknown; choose one of {list(MODES)}")
    if mode != "record" and (isinstance(k, bool) or not isinstance(k, int)):
        raise UserError(f"mode={mode} needs episode=<index> (an int), got {k!r}; the indices are the review/ sheets'")
    root = Path(c["out"]).expanduser() if c["out"] else teleop_dir(c["task"], c["robot"], c["data_root"])
    if mode == "delete":
        print(f"episode {k} moved to {delete_episode(root, k)}")
        return root
    dataset = EpisodeDataset(root) if mode == "replay" else None
    env = make_robot_env(c["robot"], c["task"], dry_run=c["dry_run"], cameras=tuple(c["cameras"]),
                         image_size=c["image_size"], **c["env"])
    try:
        if mode == "replay":
            r = replay(dataset, k, env)
            print(f"replayed episode {k}: {r.rollout.shape[0]} steps, start {r.start_error:.4f} rad off, "
                  f"largest joint error {r.max_error:.4f} rad; keep it, or delete it with mode=delete episode={k}")
            return root
        if c["dry_run"]:
            from tasks.real.fakes import dry_run_device

            device = dry_run_device(c["device"], episodes=c["episodes"], steps=c["dry_run_steps"], env=env)
        else:
            device = make_device(c["device"], **c["device_options"])
        teleop = make_teleop(env.core, device, **c["teleop"])
        # q / Esc in this terminal e-stops the robot the moment it is typed (a KeyListener thread), unless the
        # keyboard is the teleop device, which reads the same keys; without a terminal it reads nothing
        from mvp_tr.deploy.loop import TerminalKeys

        keys = None if c["device"] == "keyboard" else TerminalKeys()
        ds = record_demos(env, teleop, root, c["episodes"], max_steps=c["max_steps"], force_fps=c["force_fps"],
                          meta={"task": c["task"], "robot": c["robot"]}, progress=c["progress"],
                          idle_timeout_s=5.0 if c["dry_run"] else None, estop_keys=keys)
        print(f"{len(ds)} episodes, {ds.num_frames} frames, {ds.meta.get('fps_measured')} Hz measured "
              f"({ds.meta['fps']} Hz nominal); contact sheets in {root / 'review'}")
    finally:
        env.close()
    return root


@hydra.main(version_base=None, config_path="conf", config_name="record")
def main(cfg: DictConfig) -> None:
    from recipes.cli import setup_process, user_errors

    setup_process("record")
    with user_errors():
        root = run(cfg)
    print(root)


def cli() -> None:
    """The command line (``python -m recipes.record``, ``mvp-record``): every override checked first."""
    from recipes.cli import entry

    entry(main, "record", interrupt=False)  # Ctrl-C is the operator's stop here


if __name__ == "__main__":
    cli()
