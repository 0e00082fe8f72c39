"""Compare encoders on one task under the paper's protocol.

    python -m recipes.compare                                  # sim default: [oracle_state, mae_sim, mae_sim_random, scratch]
    python -m recipes.compare task=reach_block 'encoders=[mae_sim,scratch]' demos=20 variations=16 seed=0
    python -m recipes.compare 'encoders=[mae,clip,r3m]'        # the paper's published encoders
    python -m recipes.compare split=val -m seed=0,1,2 controller.normalize_features=true,false   # choose a default

``split=val`` evaluates on the validation split (9 positions off the test grid) where defaults are
chosen; ``split=test`` (default) on the 16 reported variations.

    python -m recipes.compare data=/path/to/episodes 'encoders=[mae_sim,scratch_convnet]' seed=0

``data=`` (or its older name ``dataset=``) trains on a recorded episode dataset (``recipes.convert``, ``recipes.record``) and
evaluates offline: action error on held-out episodes (``offline.*``; ``mvp_tr.study.offline``), no
success rate. ``task``, ``demos``, ``camera`` and ``image_size`` default to the dataset's there; the
simulator's options (split, variations, eval_sets, env, ...) are refused.

``mae`` is MVP's published ViT-B, as in ``encoders.create_encoder("mae")``; ``mae_sim`` is the
project's own ViT-tiny MAE, pre-trained here on sim frames on first use. Every input and every
contender's weights are checked before any work: a mistake, or missing weights (all of them named
in one message, each with its URL and the path to place it at), is one ``error: ...`` line and
exit code 2. Writes results.json, report.md, success.png and policies/<alias>/ (model.safetensors + config.json) into the
Hydra run dir (``hydra.run.dir=...``) and prints that dir as its last line. A run dir holds one
config: one whose outputs are another config's is refused (exit 2) before any work, unless
``overwrite=true`` replaces them whole; one of this config resumes (``resume=true``).
"""

from __future__ import annotations

from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from mvp_tr.core.errors import UserError

# simulated evaluation only: given with data= they are refused (they would silently mean nothing)
SIMULATION_ONLY = ("split", "variations", "eval_sets", "collect_envs", "eval_envs", "ray", "env", "robot",
                   "menagerie_path")


def recorded_dataset(c: dict) -> str | None:
    """The recorded dataset a compare config names: ``data=<folder>`` or its older name ``dataset=``
    (both naming different folders is refused), or None (the simulator)."""
    given = {k: c.get(k) for k in ("data", "dataset") if c.get(k) is not None}
    if len(set(map(str, given.values()))) > 1:
        raise UserError(f"data={given['data']} and dataset={given['dataset']} name two datasets: give one (data=)")
    return next(iter(given.values()), None)


def compare_kwargs(c: dict) -> dict:
    """:func:`mvp_tr.study.compare.compare` (``mvp_tr.compare``) keyword arguments from a resolved compare config
    (also the base of every study recipe, which then sets ``demos`` / ``seed`` per cell)."""
    if recorded_dataset(c) is not None:
        raise UserError("data= (a recorded dataset) trains and evaluates offline on recorded episodes: only "
                        "recipes.compare takes it")
    return dict(task=c["task"], encoders=c["encoders"], demos=c["demos"], variations=c["variations"], seed=c["seed"],
                camera=c["camera"], image_size=c["image_size"], split=c["split"], collect_envs=c["collect_envs"],
                eval_envs=c["eval_envs"], device=c["device"], encoder_defs=c["encoder_defs"], controller=c["controller"], bc=c["bc"],
                bc_end_to_end=c["bc_end_to_end"], augment=c["augment"], ray=c["ray"], data_root=c["data_root"],
                progress=c["progress"], eval_sets=c.get("eval_sets"), logger=c.get("logger"),
                env_cfg={"robot": c["robot"], "menagerie_path": c["menagerie_path"], **(c.get("env") or {})})


def given_keys(overrides) -> set[str]:
    """The top-level config keys that Hydra overrides set (``+env.max_delta=0.05`` -> ``env``)."""
    return {o.split("=", 1)[0].lstrip("+~").split(".")[0] for o in overrides}


def offline_kwargs(c: dict, given: set[str]) -> dict:
    """``mvp_tr.study.offline.run_offline`` keyword arguments from a resolved compare config with ``data``
    (or ``dataset``) set; ``given``: the top-level keys on the command line (the others of task, demos, camera and
    image_size are left to the dataset)."""
    refused = sorted(given & set(SIMULATION_ONLY))
    if refused:
        raise UserError(f"{', '.join(refused)} choose(s) the simulated evaluation; with data= the evaluation is "
                        "offline on held-out episodes (offline.heldout, offline.split_seed): leave them out")
    unknown = sorted(set(c["offline"]) - {"heldout", "split_seed", "draws"})
    if unknown:
        raise UserError(f"offline has unknown option(s) {unknown}; valid: draws, heldout, split_seed")
    own = {k: c[k] if k in given else None for k in ("task", "demos", "camera", "image_size")}
    return dict(data=recorded_dataset(c), encoders=c["encoders"], seed=c["seed"], **own, **c["offline"],
                encoder_defs=c["encoder_defs"], controller=c["controller"], bc=c["bc"], bc_end_to_end=c["bc_end_to_end"],
                augment=c["augment"], data_root=c["data_root"], device=c["device"], progress=c["progress"])


def run(cfg: DictConfig, recipe: str = "compare") -> tuple[dict, str]:
    """Apply the process settings, run one compare from a Hydra config in the Hydra run dir (user
    mistakes as one ``error:`` line); returns ``(results, run_dir)``. ``recipes.probe`` runs through it too."""
    from recipes.cli import setup_process

    setup_process(recipe)
    from mvp_tr.study.compare import compare
    from recipes.cli import user_errors

    hc = HydraConfig.get()
    run_dir = hc.runtime.output_dir
    with user_errors():
        c = OmegaConf.to_container(cfg, resolve=True)
        if recipe == "compare" and recorded_dataset(c) is not None:  # offline: action error on held-out episodes
            from mvp_tr.study.offline import run_offline

            kwargs = offline_kwargs(c, given_keys(hc.overrides.task))
            return run_offline(**kwargs, run_dir=run_dir, resume=c["resume"], overwrite=c["overwrite"]), run_dir
        return compare(**compare_kwargs(c), run_dir=run_dir, resume=c["resume"], overwrite=c["overwrite"]), run_dir


@hydra.main(version_base=None, config_path="conf", config_name="compare")
def main(cfg: DictConfig) -> None:
    results, run_dir = run(cfg)
    print(Path(run_dir, "report.md").read_text().split("\n\nPer ")[0])  # the table ("Per variation" / "Per episode")
    print(f"total {results['timings']['total_s']} s")
    print(run_dir)


def cli() -> None:
    """The command line (``python -m recipes.compare``, ``mvp-compare``): every override checked first."""
    from recipes.cli import entry

    entry(main, "compare")


if __name__ == "__main__":
    cli()
