"""The paper's scaling study: a grid of (model, pre-training data) MAE encoders, all frozen under
one compare protocol (``python -m recipes.scale``).

Each cell ``<model>_<data>`` (``vits_hoi``) takes its encoder from, in this order:

1. a path the user gives (``weights.<model>_<data>=PATH``): an exported ``encoder.pth`` or a
   ``recipes.pretrain`` run dir (its ``encoder.pth``);
2. the published MVP checkpoint of that cell, where one exists (the data entry's ``published``);
3. its own pre-training, with ``pretrain=true``: the model's and the data's pre-training config.
   Rendered sim frames are pre-trained once into the user cache, keyed by the whole config
   (:func:`mvp_tr.mae.embedded_encoder_path`), so the cell equal to the embedded default *is* the
   default's cached MAE; other data pre-train resumably under ``<run dir>/pretrain/<cell>/``.

:func:`plan` resolves every cell and raises one :class:`~mvp_tr.core.errors.UserError` listing
each cell that cannot be built, with what to place where, before any work.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from mvp_tr.core.errors import UserError

__all__ = ["ScaleCell", "plan", "build", "grid_of"]


@dataclass
class ScaleCell:
    """One (model, data) cell: its encoder name and where its weights come from.

    ``source`` is ``path`` (``weights`` holds it), ``published`` (``encoder`` is the published
    registry entry), ``pretrain`` (``pretrain_cfg`` is the run's :class:`PretrainConfig`) or
    ``missing`` (``problem`` says what to do).
    """

    model: str
    data: str
    model_rank: int
    data_rank: int
    encoder: str
    source: str
    weights: str | None = None
    pretrain_cfg: object | None = None
    problem: str | None = None

    @property
    def alias(self) -> str:
        return f"{self.model}_{self.data}"

    @property
    def on_sim_frames(self) -> bool:
        d = getattr(self.pretrain_cfg, "data", None)
        return d is not None and d.root is None and not d.sources


def _names(kind: str, values, known: Mapping) -> list[str]:
    values = [values] if isinstance(values, str) else values
    if not isinstance(values, (list, tuple)) or not values:
        raise UserError(f"{kind} must be a non-empty list, e.g. '{kind}=[{','.join(list(known)[:2])}]', got {values!r}")
    unknown = [v for v in values if v not in known]
    if unknown:
        section = "models" if kind == "model" else "datasets"
        raise UserError(f"unknown {kind} {unknown[0]!r}; available: {sorted(known)} "
                        f"(add one under `{section}:` in recipes/conf/scale/scale.yaml)")
    if len(set(values)) != len(values):
        raise UserError(f"{kind} must not repeat, got {list(values)}")
    return list(values)


def _user_weights(alias: str, path: str) -> tuple[str | None, str | None]:
    """(file, problem) of a ``weights.<cell>=PATH``: a file, or a run dir holding ``encoder.pth``."""
    p = Path(str(path)).expanduser()
    if p.is_dir():
        if (p / "encoder.pth").is_file():
            return str(p / "encoder.pth"), None
        return None, (f"{alias}: weights.{alias}={path} is a folder without encoder.pth (a recipes.pretrain run "
                      "dir has it once the run finished: resume that run, or give the exported file)")
    if p.is_file():
        return str(p), None
    return None, f"{alias}: weights.{alias}={path} does not exist"


def _missing_data(cfg) -> str | None:
    """What a pre-training data config lacks on this machine (None: every folder it reads exists)."""
    d = cfg.data
    if d.root is None and not d.sources:
        return None  # rendered sim frames: made here
    if d.root is not None:
        return None if Path(d.root).expanduser().is_dir() else f"data.root={d.root} is not a folder"
    absent = [f"{name}: {s.root}" for name, s in d.sources.items() if not Path(str(s.root)).expanduser().exists()]
    return ("missing source folders (" + "; ".join(absent) + ")") if absent else None


def plan(models: Sequence[str], data: Sequence[str], *, model_defs: Mapping, data_defs: Mapping,
         weights: Mapping | None, pretrain: bool, pretrain_config: Callable[[str, str], object]) -> list[ScaleCell]:
    """Resolve every (model, data) cell's encoder; raise one error naming every cell that cannot be built.

    Args:
        models, data: the grid's axes, smallest first (names of ``model_defs`` / ``data_defs``).
        model_defs: ``name -> {encoder: registry name}`` (``recipes/conf/scale/scale.yaml``, ``models:``).
        data_defs: ``name -> {published: {model: registry name}, ...}`` (``datasets:``).
        weights: ``<model>_<data> -> PATH`` given by the user.
        pretrain: pre-train the cells that have neither a path nor published weights.
        pretrain_config: ``(model, data) -> PretrainConfig`` of a cell's own pre-training (called
            only for cells that need it, so a grid of published cells needs no data config).

    Raises:
        UserError: an unknown or repeated model / data name, a ``weights`` key that is no cell of
            the grid, or (one message) every cell without weights, with what to place where.

    Example (a fresh machine, offline: nothing runs until the published file is placed):
        >>> cells = plan(["vits"], ["hoi"], model_defs={"vits": {"encoder": "mae_vit_small"}},
        ...              data_defs={"hoi": {"published": {"vits": "mae_vit_small.mvp_hoi"}}}, weights={},
        ...              pretrain=False, pretrain_config=None)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        mvp_tr.core.errors.UserError: scale cells that cannot be built, so nothing was run ...: vits_hoi ...
    """
    models, data = _names("model", models, model_defs), _names("data", data, data_defs)
    weights = dict(weights or {})
    aliases = [f"{m}_{d}" for m in models for d in data]
    stray = [k for k, v in weights.items() if k not in aliases and v is not None]
    if stray:
        raise UserError(f"weights.{stray[0]} names no cell of this grid; cells: {aliases}")
    cells, problems = [], []
    for i, m in enumerate(models):
        for j, d in enumerate(data):
            cell = ScaleCell(m, d, i, j, encoder=str(model_defs[m]["encoder"]), source="missing")
            published = (data_defs[d] or {}).get("published") or {}
            if weights.get(cell.alias):
                cell.weights, cell.problem = _user_weights(cell.alias, weights[cell.alias])
                cell.source = "path" if cell.problem is None else "missing"
            elif m in published:
                cell.source, cell.encoder = "published", str(published[m])
            elif pretrain:
                try:
                    cell.pretrain_cfg = pretrain_config(m, d)
                except UserError as e:
                    cell.problem = str(e)
                    problems.append(cell.problem)
                    cells.append(cell)
                    continue
                lack = _missing_data(cell.pretrain_cfg)
                cell.source = "pretrain" if lack is None else "missing"
                if lack:
                    group = (data_defs[d] or {}).get("pretrain_data", d)
                    cell.problem = (f"{cell.alias}: pretrain=true needs its data={d} on this machine: {lack}; "
                                    f"set data_base=<folder holding them> (recipes/conf/data/{group}.yaml)")
            else:
                cell.problem = (f"{cell.alias}: no published checkpoint for {m} on {d}; give weights.{cell.alias}=PATH "
                                "(an encoder.pth or a recipes.pretrain run dir) or pretrain=true (pre-trains it on "
                                f"data={d})")
            if cell.problem:
                problems.append(cell.problem)
            cells.append(cell)
    ready = {c.alias: _encoder_def(c) for c in cells if c.source in ("path", "published")}
    if ready:  # published files present, local files readable and of the cell's architecture
        from mvp_tr.contenders import preflight, resolve_encoders

        try:
            preflight(resolve_encoders(list(ready), ready))
        except UserError as e:
            problems.append(str(e))
    if problems:
        raise UserError(f"scale cells that cannot be built, so nothing was run ({len(cells)} cells in the grid): "
                        + " | ".join(problems))
    return cells


def _encoder_def(cell: ScaleCell, weights: str | None = None) -> dict:
    return {"name": cell.encoder, "weights": weights or (cell.weights if cell.source == "path" else "published")}


def build(cells: Sequence[ScaleCell], run_dir: str | Path, *, progress: bool = True,
          echo: Callable[[str], None] = print) -> dict[str, dict]:
    """Pre-train the cells that need it (resumably) and return compare's ``encoder_defs`` per cell alias.

    Sim-frame cells go through :func:`mvp_tr.mae.embedded_encoder_path` (built once, cached by
    config: the cell equal to the embedded default reuses its file); other data pre-train under
    ``<run_dir>/pretrain/<cell>/`` with ``resume=auto``, so a killed study continues the run.
    """
    from mvp_tr.mae import embedded_config_equal, embedded_encoder_path

    defs = {}
    for cell in cells:
        if cell.source in ("path", "published"):
            defs[cell.alias] = _encoder_def(cell)
        elif cell.source == "pretrain":
            if cell.on_sim_frames and embedded_config_equal(cell.pretrain_cfg):
                echo(f"[scale] {cell.alias}: the embedded default's MAE (cached; built on first use)")
                defs[cell.alias] = _encoder_def(cell, "embedded")
                continue
            if cell.on_sim_frames:
                echo(f"[scale] {cell.alias}: pre-training on {cell.pretrain_cfg.data.sim_frames} sim frames "
                     "(cached by config; reused on a rerun)")
                path = embedded_encoder_path(progress=progress, cfg=cell.pretrain_cfg)
            else:
                from mvp_tr.mae.engine import pretrain

                out = Path(run_dir) / "pretrain" / cell.alias
                echo(f"[scale] {cell.alias}: pre-training into {out} (resumable)")
                cfg = cell.pretrain_cfg
                cfg.resume, cfg.progress = "auto", progress
                summary = pretrain(cfg, out)
                if summary.get("encoder") is None:
                    raise RuntimeError(f"pre-training {cell.alias} in {out} stopped before its export "
                                       f"({summary.get('epochs')} of {cfg.epochs} epochs); rerun to resume it")
                path = summary["encoder"]
            defs[cell.alias] = _encoder_def(cell, str(path))
        else:  # plan() refuses these
            raise ValueError(f"cell {cell.alias} has no weights: {cell.problem}")
    return defs


def grid_of(cells: Sequence[ScaleCell]) -> dict[str, dict]:
    """``alias -> {model, data, model_rank, data_rank, source}``: what ``results.json`` records as
    ``scale`` so :mod:`mvp_tr.study_report` can draw the grid."""
    return {c.alias: {"model": c.model, "data": c.data, "model_rank": c.model_rank, "data_rank": c.data_rank,
                      "source": c.source} for c in cells}
