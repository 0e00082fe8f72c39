"""Convert datasets: the Open-X Real-MVP release or a LeRobot v3 dataset into ours, and ours into LeRobot v3.

    python -m recipes.convert from=rlds src=<copy>/berkeley_mvp_converted_externally_to_rlds/0.1.0 out=/data/mvp
    python -m recipes.convert from=lerobot src=/data/lerobot/my_set out=/data/ours/my_set [image_size=224]
    python -m recipes.convert to=lerobot src=<our dataset> out=/data/lerobot/reach

``from=rlds`` writes one episode dataset per task (``out/<task>``; ``recipes.compare dataset=out/<task>``
trains on one). Imports resume where an interrupted run stopped. A bad input (an unknown ``from``,
a folder of another dataset or schema, an ``out`` in use, a file the source's metadata lists that
is missing or empty, data columns other than the metadata says) is one ``error: ...`` line and exit
code 2 before anything is written. Source episodes broken past that are rejected and counted per
reason in one warning; an import that leaves ``out`` without an episode (all rejected) is the same
one line and exit 2, with those counts, and leaves no folder. Otherwise prints what was converted,
then the output folder (which exists) as the last line.
The libraries: :func:`mvp_tr.data.rlds.import_rlds`, :func:`mvp_tr.data.lerobot.import_lerobot`,
:func:`mvp_tr.data.lerobot.export_lerobot`.
"""

from __future__ import annotations

from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

FROM = ("rlds", "lerobot")
TO = ("lerobot",)


def _plain(value):
    return OmegaConf.to_container(value) if OmegaConf.is_config(value) else value


def check(cfg: DictConfig) -> tuple[str, Path, Path]:
    """The direction (``"rlds"``, ``"lerobot"`` or ``"to_lerobot"``), src and out; a mistake is one UserError."""
    from mvp_tr.core.errors import UserError

    source, target = cfg["from"], cfg["to"]
    if (source is None) == (target is None):
        raise UserError("pass exactly one of from=<rlds|lerobot> (import into ours) or to=lerobot (export ours)")
    if source is not None and source not in FROM:
        raise UserError(f"from={source!r} is unknown; use one of {list(FROM)}")
    if target is not None and target not in TO:
        raise UserError(f"to={target!r} is unknown; use one of {list(TO)}")
    if cfg.src is None or cfg.out is None:
        raise UserError("pass src=<folder to read> and out=<folder to write>")
    src, out = Path(str(cfg.src)).expanduser(), Path(str(cfg.out)).expanduser()
    if not src.is_dir():
        raise UserError(f"src={src} is not a folder")
    if src.resolve() == out.resolve():
        raise UserError("src and out are the same folder; pass another out=")
    return (source if source is not None else "to_lerobot"), src, out


def run(cfg: DictConfig):
    """Check ``cfg``, then convert; returns (what was done as one line, the output folder)."""
    direction, src, out = check(cfg)
    tasks = _plain(cfg.tasks)
    if direction == "rlds":
        from mvp_tr.data.rlds import import_rlds

        summary = import_rlds(src, out, image_size=cfg.image_size or 224, tasks=tasks, episodes=cfg.episodes,
                              gripper_action=cfg.gripper_action, fsync=cfg.fsync, progress=cfg.progress)
        return "\n".join([str(summary)] + [f"  {task}: {path}" for task, path in sorted(summary.datasets.items())]), out
    if direction == "lerobot":
        from mvp_tr.core.errors import UserError
        from mvp_tr.data.lerobot import import_lerobot

        if isinstance(tasks, list) and len(tasks) != 1:
            raise UserError(f"from=lerobot imports one task; pass tasks=<name>, got {tasks}")
        summary = import_lerobot(src, out, cameras=_plain(cfg.cameras), state_key=cfg.state_key,
                                 action_key=cfg.action_key, image_size=cfg.image_size, crop=cfg.crop,
                                 task=tasks[0] if isinstance(tasks, list) else tasks, episodes=cfg.episodes,
                                 fsync=cfg.fsync, progress=cfg.progress)
        return str(summary), out
    from mvp_tr.data.lerobot import export_lerobot

    export_lerobot(src, out, vcodec=cfg.vcodec, crf=cfg.crf, gop=cfg.gop, progress=cfg.progress)
    return f"exported {src} as LeRobot v3", out


@hydra.main(version_base=None, config_path="conf", config_name="convert")
def main(cfg: DictConfig) -> None:
    from recipes.cli import setup_process, user_errors

    setup_process("convert")
    with user_errors():
        report, out = run(cfg)
    print(report)
    print(out)


def cli() -> None:
    """The command line (``python -m recipes.convert``, ``mvp-convert``): every override checked first."""
    from recipes.cli import entry

    entry(main, "convert")


if __name__ == "__main__":
    cli()
