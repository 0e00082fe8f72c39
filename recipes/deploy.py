"""Deploy trained policies on the real robot: one episode, or the operator's evaluation of several.

    python -m recipes.deploy policy=outputs/compare/reach_block/<run> alias=mae_sim robot=xarm7            # dry run
    python -m recipes.deploy policy=<run>/policies/mae_sim robot=xarm7 dry_run=false +env.ip=192.168.1.208
    python -m recipes.deploy policy=<run> robot=xarm7 mode=evaluate dry_run=false +env.ip=...           # 16 variations
    python -m recipes.deploy 'policy=[<run seed 0>,<run seed 1>]' robot=allegro mode=evaluate variations=4

A run dir gives the models its ``results.json`` lists (checked as it is read); a ``policies/<alias>``
it does not list is a leftover of another run and is refused by name.
``dry_run=true`` (the default) runs against the vendors' SDK fakes and prints each commanded step and
every guard that fired. Before anything moves, every policy is checked against the robot (embodiment,
state / action size, camera, image size) and its encoder weights are found; a mistake is one
``error: ...`` line and exit code 2. During an episode ``q`` / Esc (or Ctrl-C) e-stops the robot through
the robot's ``stop()``; space / Enter ends the episode with the robot holding its pose.
``mode=evaluate`` walks the operator through the fixed variations (mvp_tr.deploy.operator_eval.operator_evaluation):
results.json + report.md as a compare run's; rerun with the same ``hydra.run.dir`` to resume.
Prints the run dir last.
"""

from __future__ import annotations

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf


@hydra.main(version_base=None, config_path="conf", config_name="deploy")
def main(cfg: DictConfig) -> None:
    from recipes.cli import setup_process, user_errors

    setup_process("deploy")
    from mvp_tr.deploy.loop import TerminalKeys
    from mvp_tr.deploy.run import run_deploy

    run_dir = HydraConfig.get().runtime.output_dir
    with user_errors():
        c = OmegaConf.to_container(cfg, resolve=True)
        run_deploy(policy=c["policy"], robot=c["robot"], run_dir=run_dir, mode=c["mode"], alias=c["alias"],
                   models=c["models"], dry_run=c["dry_run"], variations=c["variations"], split=c["split"],
                   max_steps=c["max_steps"], device=c["device"], threads=c["threads"], preview=c["preview"],
                   verbose=c["verbose"], cameras=c["cameras"], image_size=c["image_size"],
                   env_options=c["env"], ask=input, poll_key=TerminalKeys())
    print(run_dir)


def cli() -> None:
    """The command line (``python -m recipes.deploy``, ``mvp-deploy``): every override checked first."""
    from recipes.cli import entry

    entry(main, "deploy", interrupt=False)  # Ctrl-C is the operator's stop here


if __name__ == "__main__":
    cli()
