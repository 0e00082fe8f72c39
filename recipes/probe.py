"""The probe study ("understanding vision through action"): what a frozen encoder's policy reaches for.

    python -m recipes.probe                                    # mae_sim vs mae_sim_random, seed 0
    python -m recipes.probe 'encoders=[mae_sim,scratch_convnet]' -m seed=0,1,2

Trains every encoder's policy on ``allegro_reach`` with the yellow cube alone (``env.objects``),
evaluates it on the yellow cube's 16 fixed positions, then on each probe of ``eval_sets`` (the
wooden cube, the yellow ball, the blue cube, the yellow cube beside a distractor; every model at
each variation in turn), and writes one compare run: results.json (its ``eval_sets``), report.md
(the reach rate per probe with intervals), success.png, policies/. Any recipes.compare key works.
"""

from __future__ import annotations

from pathlib import Path

import hydra
from omegaconf import DictConfig


def reach_table(results: dict) -> str:
    """The reach rate of every model on the training object and on each probe, one line per model."""
    sets = results.get("eval_sets", {})
    head = ["model", results["task"] + " (trained)"] + list(sets)
    rows = [" | ".join(head), " | ".join("---" for _ in head)]
    for alias, e in results["encoders"].items():
        cells = [alias, f"{sum(e['successes'])}/{len(e['successes'])}"]
        cells += [f"{sum(s['encoders'][alias]['successes'])}/{len(s['encoders'][alias]['successes'])}" for s in sets.values()]
        rows.append(" | ".join(cells))
    return "\n".join(rows)


@hydra.main(version_base=None, config_path="conf", config_name="probe")
def main(cfg: DictConfig) -> None:
    from recipes.compare import run

    results, run_dir = run(cfg, "probe")
    print(reach_table(results))
    print(f"total {results['timings']['total_s']} s")
    print(Path(run_dir))


if __name__ == "__main__":
    from recipes.cli import entry

    entry(main, "probe")
