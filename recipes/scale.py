"""The paper's scaling study: MAE encoders over a (model x pre-training data) grid, frozen, compared.

    python -m recipes.scale model=vitl                                # ViT-L/256 on HoI and Ego
    python -m recipes.scale 'model=[vits,vitb,vitl]' 'data=[hoi,ego]' 'seeds=[0,1,2]' task=pick_fruit
    python -m recipes.scale model=vitl weights.vitl_hoi=runs/mae_vitl_hoi    # a recipes.pretrain run dir
    python -m recipes.scale 'model=[vits]' 'data=[hoi]' pretrain=true data_base=/datasets
    python -m recipes.scale preset=embedded                          # laptop grid: ViT-tiny/S x 3k/12k sim frames

Each cell ``<model>_<data>`` gets its encoder from ``weights.<cell>=PATH``, else the published MVP
checkpoint (ViT-S HoI, ViT-B Ego, ViT-L/256 Ego), else (``pretrain=true``) its own pre-training
with ``recipes/conf/model/<m>.yaml`` and ``recipes/conf/data/<d>.yaml`` (``mvp_tr.scale``). A cell
that cannot be built is reported before any work, with what to place where. All cells are then
one ``recipes.compare`` cell per seed (every encoder at each variation in turn) under
``<run dir>/cells/``, resumable; the run dir gets ``report.md``, ``success.png`` and
``scale_<task>.png`` (success per model, a line per data, with intervals).
"""

from __future__ import annotations

from pathlib import Path

import hydra
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf


CONF = Path(__file__).parent / "conf"
# The grid's axes are called ``model`` and ``data`` on the command line, as in the paper; in
# recipes/conf those names are recipes.pretrain's config groups, which Hydra would select instead.
# So this recipe's config lives in recipes/conf/scale/ (with its ``preset`` group) and compare's
# config reaches it through Hydra's ConfigStore, without the pretrain groups beside it.
ConfigStore.instance().store(name="compare", node=OmegaConf.load(CONF / "compare.yaml"))


def compose_pretrain(model: str, data: str, overrides=(), *, base: str | None = None):
    """recipes.pretrain's config for ``model=<model> data=<data> <overrides>``, as Hydra composes it
    (``recipes/conf/pretrain.yaml``: schema, body, model group, data group; a ``@package _global_``
    data file merges at the root), validated into a :class:`PretrainConfig`. ``base`` sets
    ``data.base`` where the data group has one (sim frames read no folder, so their config, and the
    cache key of their weights, do not depend on it).
    ``tests/recipes/test_scale.py`` checks it against Hydra's own ``compose``."""
    from omegaconf.errors import MissingMandatoryValue

    import recipes.pretrain as rp
    from mvp_tr.mae.engine import PretrainConfig

    body = OmegaConf.load(CONF / "pretrain.yaml")
    body.pop("defaults")
    node = OmegaConf.merge(OmegaConf.structured(PretrainConfig), body)
    node = OmegaConf.merge(node, {"model": OmegaConf.load(CONF / "model" / f"{model}.yaml")})
    path = CONF / "data" / f"{data}.yaml"
    group = OmegaConf.load(path)
    overrides = list(overrides)
    if "base" in group.keys() and base is not None:
        overrides.append(f"data.base={base}")
    if "base" in group.keys() and OmegaConf.is_missing(group, "base") and not any(o.startswith("data.base=") for o in overrides):
        raise MissingMandatoryValue("data.base is not set")
    node = OmegaConf.merge(node, group if "@package _global_" in path.read_text().split("\n", 1)[0] else {"data": group})
    node = OmegaConf.merge(node, OmegaConf.from_dotlist(list(overrides)))
    return rp.to_config(node)


def pretrain_config_maker(c: dict):
    """``(model, data) -> PretrainConfig`` of a cell: its model and data groups, the data entry's
    and the user's ``pretrain_overrides``, and ``data_base``."""
    from omegaconf.errors import MissingMandatoryValue

    from mvp_tr.core.errors import UserError

    def make(m: str, d: str):
        entry, model = c["datasets"][d], c["models"][m]
        group, arch = entry.get("pretrain_data"), model.get("pretrain_model")
        if group is None or arch is None:
            raise UserError(f"{m}_{d}: pretrain=true needs models.{m}.pretrain_model and datasets.{d}.pretrain_data "
                            "(recipes/conf/scale/scale.yaml)")
        overrides = [*entry.get("pretrain_overrides", []), *c["pretrain_overrides"]]
        try:
            return compose_pretrain(arch, group, overrides, base=c["data_base"])
        except MissingMandatoryValue:
            raise UserError(f"{m}_{d}: pretrain=true on data={d} needs data_base=<folder holding its datasets> "
                            f"(recipes/conf/data/{group}.yaml)") from None
        except (OSError, ValueError, TypeError, KeyError) as e:
            raise UserError(f"{m}_{d}: its pre-training config (model={arch}, data={group}, {overrides}) "
                            f"is invalid: {e}") from None

    return make


@hydra.main(version_base=None, config_path="conf/scale", config_name="scale")
def main(cfg: DictConfig) -> None:
    from recipes._cli import setup_process

    setup_process("scale")
    from mvp_tr import scale
    from mvp_tr.pipeline import check_compare
    from recipes._cli import user_errors
    from recipes._study import check_demo_list, check_seed_list, run_study
    from recipes.compare import compare_kwargs

    run_dir = Path(HydraConfig.get().runtime.output_dir)
    with user_errors():
        c = OmegaConf.to_container(cfg, resolve=True)
        cells = scale.plan(c["model"], c["data"], model_defs=c["models"], data_defs=c["datasets"],
                           weights=c["weights"], pretrain=c["pretrain"], pretrain_config=pretrain_config_maker(c))
        demos = check_demo_list(c["demos"])
        seeds = check_seed_list(c["seeds"])
        # every other input (task, split, variations, controller, BC, augment) before any pre-training;
        # the grid's weights were checked by plan(), so an untrained twin stands in for them here
        base = {k: v for k, v in compare_kwargs(c).items() if k not in ("data_root", "progress")}
        check_compare(**{**base, "encoders": [f"{cells[0].encoder}:random"], "demos": demos[-1], "seed": seeds[0]},
                      echo=lambda *_: None)
        for cell in cells:
            print(f"[scale] {cell.alias}: {cell.encoder}, weights from {cell.source}"
                  + (f" ({cell.weights})" if cell.weights else ""))
        defs = scale.build(cells, run_dir, progress=c["progress"])
        c["encoders"] = [cell.alias for cell in cells]
        c["encoder_defs"] = {**c["encoder_defs"], **defs}
        report = run_study("scale", c, run_dir, demos=demos, seeds=seeds, title=f"Scale: {c['task']}",
                           extra={"scale": scale.grid_of(cells)})
    print(report.read_text().split("## Sources")[0])
    print(run_dir)


if __name__ == "__main__":
    from recipes._cli import CONF_DIR, entry

    entry(main, "scale", config_dir=CONF_DIR / "scale")
