"""Compare encoders on one task under the paper's protocol.

    python -m recipes.compare                                  # embedded default: [mae_sim, mae_sim_random, scratch]
    python -m recipes.compare task=reach_block 'encoders=[mae_sim,scratch]' demos=20 variations=16 seed=0
    python -m recipes.compare 'encoders=[mae,clip,r3m]'        # the paper's published encoders
    python -m recipes.compare split=val -m seed=0,1,2 controller.normalize_features=true,false   # choose a default

``split=val`` evaluates on the validation split (9 positions off the test grid) where defaults are
chosen; ``split=test`` (default) on the 16 reported variations.

``mae`` is MVP's published ViT-B, as in ``encoders.create_encoder("mae")``; ``mae_sim`` is the
project's own ViT-tiny MAE, pre-trained here on sim frames on first use. Every input and every
contender's weights are checked before any work: a mistake, or missing weights (all of them named
in one message, each with its URL and the path to place it at), is one ``error: ...`` line and
exit code 2. Writes results.json, report.md, success.png and policies/<alias>/policy.pt into the
Hydra run dir (``hydra.run.dir=...``) and prints that dir as its last line.
"""

from __future__ import annotations

from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf


def compare_kwargs(c: dict) -> dict:
    """``mvp_tr.pipeline.run_compare`` keyword arguments from a resolved compare config (also the
    base of every study recipe, which then sets ``demos`` / ``seed`` per cell)."""
    return dict(task=c["task"], encoders=c["encoders"], demos=c["demos"], variations=c["variations"], seed=c["seed"],
                camera=c["camera"], image_size=c["image_size"], split=c["split"], collect_envs=c["collect_envs"],
                eval_envs=c["eval_envs"], device=c["device"], encoder_defs=c["encoder_defs"], controller=c["controller"], bc=c["bc"],
                bc_end_to_end=c["bc_end_to_end"], augment=c["augment"], ray=c["ray"], data_root=c["data_root"],
                progress=c["progress"], eval_sets=c.get("eval_sets"),
                env_cfg={"robot": c["robot"], "menagerie_path": c["menagerie_path"], **(c.get("env") or {})})


def run(cfg: DictConfig, recipe: str = "compare") -> tuple[dict, str]:
    """Apply the process settings, run one compare from a Hydra config in the Hydra run dir (user
    mistakes as one ``error:`` line); returns ``(results, run_dir)``. ``recipes.probe`` runs through it too."""
    from recipes._cli import setup_process

    setup_process(recipe)
    from mvp_tr.pipeline import run_compare
    from recipes._cli import user_errors

    run_dir = HydraConfig.get().runtime.output_dir
    with user_errors():
        c = OmegaConf.to_container(cfg, resolve=True)
        return run_compare(**compare_kwargs(c), run_dir=run_dir, resume=c["resume"]), run_dir


@hydra.main(version_base=None, config_path="conf", config_name="compare")
def main(cfg: DictConfig) -> None:
    results, run_dir = run(cfg)
    print(Path(run_dir, "report.md").read_text().split("\n\nPer variation")[0])
    print(f"total {results['timings']['total_s']} s")
    print(run_dir)


if __name__ == "__main__":
    main()
