"""The paper's scaling study: MAE encoders at (model, pre-training data) cells, frozen, compared.

    python -m recipes.scale model=vitl                       # ViT-L/256 Ego beside MVP's ViT-S HoI and ViT-B Ego
    python -m recipes.scale 'cells=[vits_hoi,vitb_ego,vitl_ego]' 'seeds=[0,1,2]' task=pick_fruit
    python -m recipes.scale 'model=[vits,vitb,vitl]' 'data=[hoi,ego]'   # the cross product; cells with no source left out
    python -m recipes.scale 'cells=[vitb_hoi]' weights.vitb_hoi=runs/mae_vitb_hoi   # a recipes.pretrain run dir
    python -m recipes.scale 'cells=[vits_hoi,vitb_hoi]' pretrain=true data_base=/datasets   # the paper's 1600 HoI epochs
    python -m recipes.scale preset=laptop                 # laptop study: ViT-tiny/S x 3k/12k sim frames

The study is a list of cells ``<model>_<data>``: named (``cells=``) or the cross product of
``model`` and ``data``, where a cell with no source is listed and left out, with what would build
it, and the published cells of smaller models are run beside (``beside=published``). Each cell
gets its encoder from ``weights.<cell>=PATH``, else the published MVP checkpoint (ViT-S HoI, ViT-B
Ego, ViT-L/256 Ego), else (``pretrain=true``) its own pre-training with
``recipes/conf/pretrain/model/<m>.yaml`` and ``recipes/conf/pretrain/data/<d>.yaml`` (the paper's schedule of that
data; ``mvp_tr.study.scale``). What cannot be built is reported before any work (offline, the missing
published files before anything heavy is imported: :func:`fast_check`). All cells are then one
``recipes.compare`` cell per seed (every encoder at each variation in turn) under
``<run dir>/cells/``, resumable; the run dir gets ``report.md`` (with the model-size axis and the
cells of the paper's figure that did not run, and why), ``success.png`` and ``scale_<task>.png``.
"""

from __future__ import annotations

from pathlib import Path

import hydra
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf


CONF = Path(__file__).parent / "conf"
# The grid's axes are called ``model`` and ``data`` on the command line, as in the paper, and its
# ``preset`` group (preset=laptop) is not compare's (preset=paper). So this recipe's config lives in
# recipes/conf/scale/ and compare's config reaches it through Hydra's ConfigStore (as
# ``compare_config``: a stored ``compare`` would be taken for the schema of compare.yaml itself).
ConfigStore.instance().store(name="compare_config", node=OmegaConf.load(CONF / "compare.yaml"))


def compose_pretrain(model: str, data: str, overrides=(), *, base: str | None = None):
    """recipes.pretrain's config for ``model=<model> data=<data> <overrides>``, as Hydra composes it
    (``recipes/conf/pretrain/pretrain.yaml``: schema, body, model group, data group; a ``@package _global_``
    data file merges at the root), validated into a :class:`PretrainConfig`. ``base`` sets
    ``data.base`` where the data group has one (sim frames read no folder, so their config, and the
    cache key of their weights, do not depend on it).
    ``tests/recipes/test_scale.py`` checks it against Hydra's own ``compose``."""
    from omegaconf.errors import MissingMandatoryValue

    import recipes.pretrain as rp

    body = OmegaConf.load(CONF / "pretrain" / "pretrain.yaml")
    body.pop("defaults")
    node = OmegaConf.merge(rp.schema_node(), body)
    node = OmegaConf.merge(node, {"model": OmegaConf.load(CONF / "pretrain" / "model" / f"{model}.yaml")})
    path = CONF / "pretrain" / "data" / f"{data}.yaml"
    group = OmegaConf.load(path)
    is_global = "@package _global_" in path.read_text().split("\n", 1)[0]  # ego, hoi, sim: data and its schedule
    data_node = group.get("data", OmegaConf.create({})) if is_global else group
    overrides = list(overrides)
    if "base" in data_node.keys() and base is not None:
        overrides.append(f"data.base={base}")
    if ("base" in data_node.keys() and OmegaConf.is_missing(data_node, "base")
            and not any(o.startswith("data.base=") for o in overrides)):
        raise MissingMandatoryValue("data.base is not set")
    node = OmegaConf.merge(node, group if is_global else {"data": group})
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
                            f"(recipes/conf/pretrain/data/{group}.yaml)") from None
        except (OSError, ValueError, TypeError, KeyError) as e:
            raise UserError(f"{m}_{d}: its pre-training config (model={arch}, data={group}, {overrides}) "
                            f"is invalid: {e}") from None

    return make


def _plan_args(c: dict) -> dict:
    return dict(models=c["model"], data=c["data"], cells=c["cells"], model_defs=c["models"], data_defs=c["datasets"],
                weights=c["weights"], beside=c["beside"])


def _typed_axes(argv) -> set[str]:
    """Which of ``cells`` / ``model`` / ``data`` the command line sets."""
    return {a.split("=", 1)[0].lstrip("+~") for a in argv if "=" in a} & {"cells", "model", "data"}


def fast_check(argv: list[str]) -> str | None:
    """The study's import-light checks (no torch: Hydra's compose and :mod:`mvp_tr.study.scale` only),
    run before anything heavy so that a command that cannot start fails in seconds even on a
    loaded machine: unknown model / data / cell names, named cells without a source, and offline
    every published file missing (URL and destination each). Returns the error line, or None where
    these checks pass or do not apply (flags, ``-m``, ``+keys``, user weights or ``pretrain=true``:
    the full :func:`mvp_tr.study.scale.plan` in :func:`main` then checks everything at once)."""
    if any(a.startswith("-") or a.startswith("+") or a.startswith("~") for a in argv):
        return None
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException

    from mvp_tr.study import scale
    from mvp_tr.core.errors import UserError

    try:
        with initialize_config_dir(version_base=None, config_dir=str(CONF / "scale")):
            cfg = compose("scale", overrides=[a for a in argv if not a.startswith("hydra")])
        c = OmegaConf.to_container(cfg, resolve=True)
    except (HydraException, ValueError, KeyError, TypeError, AttributeError):
        return None  # the command line's own error is entry()'s to report
    if c.get("pretrain") or any(v is not None for v in (c.get("weights") or {}).values()):
        return None
    try:
        _check_axes(c, _typed_axes(argv))
        scale.plan(**_plan_args(c), pretrain=False, pretrain_config=None, check_weights=False)
    except UserError as e:
        return str(e)
    return None


def _check_axes(c: dict, typed: set[str]) -> None:
    from mvp_tr.core.errors import UserError

    if c["cells"] is not None and typed & {"model", "data"}:
        raise UserError(f"give the study as cells= or as model= / data=, not both (got {sorted(typed)})")


# an absolute path: Hydra looks a relative one up as the package recipes.conf.scale when main is imported
# (mvp-scale, a test), and conf/scale is a folder, not a package
@hydra.main(version_base=None, config_path=str(CONF / "scale"), config_name="scale")
def main(cfg: DictConfig) -> None:
    from recipes.cli import setup_process

    setup_process("scale")
    from mvp_tr.study import scale
    from mvp_tr.study.compare import check_compare
    from mvp_tr.core.checkpoint import atomic_write_text
    from mvp_tr.results.groups import aggregate, load_results
    from recipes.cli import user_errors
    from recipes.studies import check_demo_list, check_seed_list, run_study
    from recipes.compare import compare_kwargs

    hc = HydraConfig.get()
    run_dir = Path(hc.runtime.output_dir)
    with user_errors():
        c = OmegaConf.to_container(cfg, resolve=True)
        _check_axes(c, _typed_axes(hc.overrides.task))
        study = scale.plan(**_plan_args(c), pretrain=c["pretrain"], pretrain_config=pretrain_config_maker(c))
        cells = study.cells
        demos = check_demo_list(c["demos"])
        seeds = check_seed_list(c["seeds"])
        # every other input (task, split, variations, controller, BC, augment) before any pre-training;
        # the study's weights were checked by plan(), so an untrained twin stands in for them here
        # data is the study's pre-training axis here, not compare's recorded dataset: the cells' compare config
        # has none
        cells_c = {**c, "data": None}
        base = {k: v for k, v in compare_kwargs(cells_c).items() if k not in ("data_root", "progress")}
        check_compare(**{**base, "encoders": [f"{cells[0].encoder}:random"], "demos": demos[-1], "seed": seeds[0]},
                      echo=lambda *_: None)
        for cell in cells:
            print(f"[scale] {cell.alias}: {cell.encoder}, weights from {cell.source}"
                  + (f" ({cell.weights})" if cell.weights else "") + (" (beside, on the model-size axis)" if cell.beside else ""))
        for cell in study.left_out:
            print(f"[scale] left out {cell.problem}")
        defs = scale.build(cells, run_dir, progress=c["progress"])
        cells_c["encoders"] = [cell.alias for cell in cells]
        cells_c["encoder_defs"] = {**c["encoder_defs"], **defs}
        report = run_study("scale", cells_c, run_dir, demos=demos, seeds=seeds, title=f"Scale: {c['task']}",
                           extra={"scale": scale.grid_of(cells)})
        groups = aggregate(load_results(run_dir / "cells"))
        text = report.read_text()
        head, sep, sources = text.partition("## Sources")
        extra = scale.report_section(groups, study, c["figure"], axis_names=c["axis_names"],
                                     data_defs=c["datasets"])
        atomic_write_text(head + "\n".join(extra) + "\n" + sep + sources, report)
    print(report.read_text().split("## Sources")[0])
    print(run_dir)


def cli() -> None:
    """The command line (``python -m recipes.scale``, ``mvp-scale``): the import-light checks, then every
    override checked, then the study."""
    import sys

    error = fast_check(sys.argv[1:])
    if error is not None:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)
    from recipes.cli import CONF_DIR, entry

    entry(main, "scale", config_dir=CONF_DIR / "scale")


if __name__ == "__main__":
    cli()
