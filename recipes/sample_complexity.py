"""Success vs number of demonstrations (the paper's sample-complexity study), with seeds and intervals.

    python -m recipes.sample_complexity task=reach_block 'encoders=[mae_sim,scratch_convnet]' 'demos=[20,40,60,80]'
    python -m recipes.sample_complexity task=pick_cube 'seeds=[0,1,2]' hydra.run.dir=runs/sc_pick_cube

One ``recipes.compare`` cell per (seed, demo count) under ``<run dir>/cells/``; each seed's largest
demo set is collected first and the smaller ones are its first episodes, so the curve measures
data, not luck. Resumable: rerun the same command (same ``hydra.run.dir``) and finished cells with
the same config are skipped; a crashed cell is listed at the end and the others still run. Writes
``report.md``, ``success.png`` and ``sample_complexity_<task>.png`` (curves with intervals, and the
demos each encoder needs to reach the best other encoder's largest-demo success) into the run dir.
"""

from __future__ import annotations

from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf


@hydra.main(version_base=None, config_path="conf", config_name="sample_complexity")
def main(cfg: DictConfig) -> None:
    from recipes.cli import setup_process

    setup_process("sample_complexity")
    from recipes.cli import user_errors
    from recipes.studies import run_study

    run_dir = Path(HydraConfig.get().runtime.output_dir)
    c = OmegaConf.to_container(cfg, resolve=True)
    with user_errors():
        report = run_study("sample_complexity", c, run_dir, demos=c["demos"], seeds=c["seeds"],
                           title=f"Sample complexity: {c['task']}")
    print(report.read_text().split("## Sources")[0])
    print(run_dir)


if __name__ == "__main__":
    from recipes.cli import entry

    entry(main, "sample_complexity")
