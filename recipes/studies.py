"""The plumbing every study recipe shares: check the axes, preflight once, collect the largest
demo sets first, run the cells resumably (``mvp_tr.study.cells.run_cells``), pool and report them."""

from __future__ import annotations

from pathlib import Path

from mvp_tr.core.errors import UserError


def check_demo_list(demos) -> list[int]:
    """``demos`` as a strictly increasing list of positive ints (one int is a list of one)."""
    values = [demos] if isinstance(demos, int) and not isinstance(demos, bool) else demos
    if not isinstance(values, (list, tuple)) or not values or \
            any(isinstance(d, bool) or not isinstance(d, int) or d < 1 for d in values):
        raise UserError(f"demos must be a non-empty list of positive integers, e.g. 'demos=[20,40,60,80]', got {demos!r}")
    if any(b <= a for a, b in zip(values, values[1:])):
        raise UserError(f"demos must be strictly increasing (smaller sets are the first episodes of larger ones), "
                        f"got {list(values)}; e.g. 'demos=[20,40,60,80]'")
    return list(values)


def check_seed_list(seeds) -> list[int]:
    """``seeds`` as a non-empty list of distinct non-negative ints."""
    if not isinstance(seeds, (list, tuple)) or not seeds or \
            any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in seeds):
        raise UserError(f"seeds must be a non-empty list of non-negative integers, e.g. 'seeds=[0,1,2]', got {seeds!r}")
    if len(set(seeds)) != len(seeds):
        raise UserError(f"seeds must be distinct, got {list(seeds)}")
    return list(seeds)


def apply_overrides(c: dict, overrides: dict, *, where: str) -> dict:
    """A copy of the resolved config ``c`` with dotted ``key: value`` overrides (``controller.use_state:
    false``); a key that is not in the config is a :class:`UserError` naming ``where`` it came from."""
    import copy

    out = copy.deepcopy(c)
    for key, value in (overrides or {}).items():
        node, parts = out, str(key).split(".")
        for part in parts[:-1]:
            if not isinstance(node.get(part), dict):
                raise UserError(f"{where}: {key!r} is not a key of the compare config")
            node = node[part]
        if parts[-1] not in node:
            raise UserError(f"{where}: {key!r} is not a key of the compare config")
        node[parts[-1]] = value
    return out


def run_study(study: str, c: dict, run_dir: Path, *, demos, seeds, title: str, echo=print,
              conditions: dict | None = None, extra: dict | None = None):
    """Cells (condition x seed x demos) of ``recipes.compare`` with config ``c`` (each condition's
    dotted overrides applied) under ``run_dir/cells``, then ``report.md`` and figures in ``run_dir``.
    Every input and every contender's weights are checked before any work. ``extra`` goes into
    every cell's ``results.json`` (the scale grid). A cell folder holding another config's outputs
    is refused before any work unless ``c["overwrite"]`` (then that cell is replaced whole); cells
    of this config resume. Returns the report's path; exits with code 1 after the report if a cell
    failed.
    """
    from mvp_tr.study.compare import check_compare, prepare_demos, run_compare
    from mvp_tr.results.folder import conflict
    from mvp_tr.stats import seed_count_warning
    from mvp_tr.study.cells import Cell, run_cells
    from mvp_tr.results.groups import aggregate, load_results
    from mvp_tr.reports.study import write_study_report
    from recipes.compare import compare_kwargs

    demos, seeds = check_demo_list(demos), check_seed_list(seeds)
    conditions = conditions or {"": {}}
    bases = {label: compare_kwargs(apply_overrides(c, o, where=f"{study} condition {label!r}"))
             for label, o in conditions.items()}
    env_cfgs = {}  # every condition's inputs and weights, once, before any work
    for label, base in bases.items():
        checked = {k: v for k, v in base.items() if k not in ("data_root", "progress")}  # where, not what
        env_cfgs[label], n_variations, *_ = check_compare(**{**checked, "demos": demos[-1], "seed": seeds[0]}, echo=echo)
    warning = seed_count_warning(len(seeds), n_variations)
    if warning:  # the seed is the unit the test counts: too few and nothing can be resolved
        echo(f"[{study}] warning: {warning}")
    cells, labels = [], {}
    for label, base in bases.items():
        for s in seeds:
            for n in demos:
                cfg = {**base, "demos": n, "seed": s, "bc": {**base["bc"], "seed": s},
                       "bc_end_to_end": {**base["bc_end_to_end"], "seed": s},
                       "augment": {**(base.get("augment") or {}), "seed": s}}  # as compare seed=s resolves it
                name = f"{label + '-' if label else ''}demos{n:03d}-seed{s}"
                cells.append(Cell(name, run_dir / "cells" / name, cfg))
                labels[name] = label
    todo = [cell for cell in cells if not cell.is_done()]
    overwrite = bool(c.get("overwrite"))
    taken = [problem for problem in (conflict(cell.run_dir, cell.hash) for cell in todo) if problem]
    if taken and not overwrite:
        raise UserError(f"{len(taken)} cell(s) of {run_dir / 'cells'} hold another config's outputs, e.g. {taken[0]}. "
                        "A run folder holds one config: give another hydra.run.dir, or pass overwrite=true to replace "
                        "those cells whole")
    # the largest set first (nested subsets), once per dataset a condition uses
    datasets = {(c.config["seed"], c.config["camera"], c.config["image_size"]): c for c in todo}
    for key, cell in sorted(datasets.items()):
        base = cell.config
        prepare_demos(base["task"], demos[-1], camera=base["camera"], image_size=base["image_size"], seed=key[0],
                      data_root=base["data_root"], progress=base["progress"], env_cfg=env_cfgs[labels[cell.name]],
                      num_envs=base["collect_envs"], ray=base.get("ray"))
    outcome = run_cells(cells, lambda cell: run_compare(**cell.config, run_dir=cell.run_dir, echo=echo,
                                                        extra={"study": study, **({"condition": labels[cell.name]}
                                                                                  if labels[cell.name] else {}),
                                                               **(extra or {})},
                                                        overwrite=overwrite), echo=echo)
    finished = [cell.run_dir for cell in cells if cell.is_done()]
    if not finished:
        raise UserError(f"every cell of the study failed ({outcome['failed'][0][1]}); see the error.txt in {run_dir / 'cells'}")
    report = write_study_report(aggregate(load_results(finished)), run_dir, title=title)
    if outcome["failed"]:
        echo(f"[{study}] report written from {len(finished)} of {len(cells)} cells: {report}")
        raise SystemExit(1)
    return report
