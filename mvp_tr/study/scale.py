"""The paper's scaling study: a list of (model, pre-training data) MAE encoders, all frozen under
one compare protocol (``python -m recipes.scale``).

The study is a list of cells ``<model>_<data>`` (``vits_hoi``), not a rectangle: either named
(``cells=[vits_hoi,vitb_ego,vitl_ego]``) or the cross product ``model`` x ``data``. In the cross
product a cell with no source is listed and left out (with what would build it); the published
cells of models that would otherwise have no cell are run beside them (``beside=published``), so
``model=vitl`` sets ViT-L/256 Ego beside MVP's ViT-S HoI and ViT-B Ego on the paper's model-size
axis. A cell the user named (in ``cells=`` or by ``weights.<cell>=``) that cannot be built is fatal.

Each cell takes its encoder from, in this order:

1. a path the user gives (``weights.<cell>=PATH``): an exported ``encoder.pth`` or a
   ``recipes.pretrain`` run dir (its ``encoder.pth``);
2. the published MVP checkpoint of that cell, where one exists (the data entry's ``published``);
3. its own pre-training, with ``pretrain=true``: the model's and the data's pre-training config
   (the paper's schedule of that data: :data:`mvp_tr.mae.config.PAPER_SCHEDULES`).
   Rendered sim frames are pre-trained once into the user cache, keyed by the whole config
   (:func:`mvp_tr.mae.sim.mae_sim_path`), so the cell equal to the sim default *is* the
   default's cached MAE; other data pre-train resumably under ``<run dir>/pretrain/<cell>/``.

:func:`plan` resolves every cell and raises one :class:`~mvp_tr.core.errors.UserError` listing
everything that stops the study, before any work. :func:`missing_published` is its first,
import-light part (no torch): offline, every absent published file with its URL and destination.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from mvp_tr.core.errors import UserError

__all__ = ["ScaleCell", "ScalePlan", "PUBLISHED_FILES", "select", "missing_published", "plan", "build", "grid_of",
           "report_section"]

_BOX = "https://berkeley.box.com/shared/static/"
# The published MVP files of the scaling study: registry name -> (file, URL), so the offline check
# needs no torch (the registry's own entries are in encoders/mae.py; tests/recipes/test_scale.py
# checks that this table is theirs).
PUBLISHED_FILES = {
    "mae_vit_small.mvp_hoi": ("mae_pretrain_hoi_vit_small.pth", _BOX + "m93ynem558jo8vltlads5rcmnahgsyzr.pth"),
    "mae_vit_base.mvp_ego": ("mae_pretrain_egosoup_vit_base.pth", _BOX + "0ckepd2ja3pi570z89ogd899cn387yut.pth"),
    "mae_vit_large_256.mvp_ego": ("mae_pretrain_egosoup_vit_large_256.pth",
                                  _BOX + "6p0pc47mlpp4hhwlin2hf035lxlgddxr.pth"),
}
BESIDE = ("published", "none")


@dataclass
class ScaleCell:
    """One (model, data) cell: its encoder name and where its weights come from.

    ``source`` is ``path`` (``weights`` holds it), ``published`` (``encoder`` is the published
    registry entry), ``pretrain`` (``pretrain_cfg`` is the run's :class:`PretrainConfig`) or
    ``missing`` (``problem`` says what would build it). ``explicit``: the user named it.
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
    explicit: bool = False
    beside: bool = False

    @property
    def alias(self) -> str:
        return f"{self.model}_{self.data}"

    @property
    def on_sim_frames(self) -> bool:
        d = getattr(self.pretrain_cfg, "data", None)
        return d is not None and d.root is None and not d.sources


@dataclass
class ScalePlan:
    """The cells that run (``cells``, smallest model first) and those left out (``left_out``, each
    with its ``problem``). Iterating a plan iterates its cells."""

    cells: list[ScaleCell]
    left_out: list[ScaleCell] = field(default_factory=list)

    def __iter__(self):
        return iter(self.cells)

    def __len__(self):
        return len(self.cells)

    def __getitem__(self, i):
        return self.cells[i]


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


def _declared_meta(path: str) -> dict | None:
    """The ``meta`` an export declares in its ``.safetensors`` header (the file, or the twin beside a
    ``.pth``), read without loading a tensor; None when there is no such header to read."""
    import json
    import struct

    p = Path(path)
    st = p if p.suffix == ".safetensors" else p.with_suffix(".safetensors")
    if not st.is_file():
        return None
    try:
        with open(st, "rb") as f:
            (n,) = struct.unpack("<Q", f.read(8))
            header = json.loads(f.read(n)) if 0 < n < 1 << 26 else {}
        meta = json.loads((header.get("__metadata__") or {}).get("meta", "null"))
    except (OSError, ValueError, struct.error):
        return None
    return meta if isinstance(meta, dict) else None


def _wrong_arch(cell: ScaleCell) -> str | None:
    """A ``weights.<cell>`` file whose declared architecture is not the cell's: one line naming both."""
    from encoders.registry import get_cfg, resolve_name
    from encoders.weights import ARCH_KEYS, clean_meta

    meta = _declared_meta(cell.weights)
    if not meta:
        return None  # undeclared: the loader's own checks (preflight) decide
    meta = clean_meta(meta)
    want_cfg = get_cfg(cell.encoder)
    want = {k: want_cfg.params[k] for k in ARCH_KEYS if k in want_cfg.params and k != "img_size"}
    declared = {k: meta[k] for k in ARCH_KEYS if k in meta and k != "img_size"}
    arch = meta.get("arch")
    if isinstance(arch, str) and not declared:
        try:
            other = get_cfg(resolve_name(arch))
            declared = {k: other.params[k] for k in want if k in other.params}
        except ValueError:
            return None
    if all(declared.get(k, v) == v for k, v in want.items()):
        return None
    dims = lambda d: ", ".join(f"{k} {d[k]}" for k in want if k in d)  # noqa: E731
    return (f"{cell.alias}: weights.{cell.alias}={cell.weights} is a {arch or 'ViT'} file ({dims(declared)}), not of the "
            f"cell's architecture {want_cfg.name.split('.')[0]} ({dims(want)}): give a {cell.model} file, or name "
            f"the cell of the file's architecture")


def _missing_data(cfg) -> str | None:
    """What a pre-training data config lacks on this machine (None: every folder it reads exists)."""
    d = cfg.data
    if d.root is None and not d.sources:
        return None  # rendered sim frames: made here
    if d.root is not None:
        return None if Path(d.root).expanduser().is_dir() else f"data.root={d.root} is not a folder"
    absent = [f"{name}: {s.root}" for name, s in d.sources.items() if not Path(str(s.root)).expanduser().exists()]
    return ("missing source folders (" + "; ".join(absent) + ")") if absent else None


def offline() -> bool:
    """True when downloads are off (``HF_HUB_OFFLINE`` / ``MVP_TR_OFFLINE``), as :func:`encoders.weights.offline`
    decides it (read here without importing torch)."""
    return any(os.environ.get(v, "").strip().lower() in ("1", "true", "yes", "on")
               for v in ("HF_HUB_OFFLINE", "MVP_TR_OFFLINE"))


def _cell_names(cells, model_defs: Mapping, data_defs: Mapping) -> list[tuple[str, str]]:
    known = {f"{m}_{d}": (m, d) for m in model_defs for d in data_defs}
    values = [cells] if isinstance(cells, str) else cells
    if not isinstance(values, (list, tuple)) or not values:
        raise UserError(f"cells must be a non-empty list of <model>_<data>, e.g. 'cells=[{','.join(list(known)[:2])}]', "
                        f"got {cells!r}")
    unknown = [v for v in values if v not in known]
    if unknown:
        raise UserError(f"unknown cell {unknown[0]!r}: a cell is <model>_<data> of models {list(model_defs)} and "
                        f"datasets {list(data_defs)}; known cells: {list(known)}")
    if len(set(values)) != len(values):
        raise UserError(f"cells must not repeat, got {list(values)}")
    return [known[v] for v in values]


def select(models: Sequence[str] | None, data: Sequence[str] | None, cells: Sequence[str] | None = None, *,
           model_defs: Mapping, data_defs: Mapping, weights: Mapping | None = None,
           beside: str = "published") -> list[ScaleCell]:
    """The study's cells, smallest model first, each with its path or published source (the
    others ``source="missing"`` until :func:`plan` resolves them). Import-light: no torch.

    ``cells`` names them (each then ``explicit``); else the cross product ``models`` x ``data``, where
    a ``weights.<cell>`` key makes its cell explicit, and (``beside="published"``) every published
    cell on ``data`` of a model smaller than the largest in ``models`` and not in ``models`` is
    added (``beside``), so ``model=vitl`` is measured beside ViT-S HoI and ViT-B Ego.
    """
    if beside not in BESIDE:
        raise UserError(f"beside={beside!r} must be one of {BESIDE}")
    weights = {k: v for k, v in dict(weights or {}).items() if v is not None}
    mrank = {m: i for i, m in enumerate(model_defs)}
    drank = {d: i for i, d in enumerate(data_defs)}
    if cells is not None:
        pairs, named = _cell_names(cells, model_defs, data_defs), True
    else:
        models, data = _names("model", models, model_defs), _names("data", data, data_defs)
        pairs, named = [(m, d) for m in models for d in data], False
    aliases = [f"{m}_{d}" for m, d in pairs]
    stray = [k for k in weights if k not in aliases]
    if stray:
        raise UserError(f"weights.{stray[0]} names no cell of this study; its cells: {aliases} (name it in cells= "
                        "or model= / data= to add it)")
    out = []
    for m, d in pairs:
        c = ScaleCell(m, d, mrank[m], drank[d], encoder=str(model_defs[m]["encoder"]), source="missing",
                      explicit=named or f"{m}_{d}" in weights)
        published = (data_defs[d] or {}).get("published") or {}
        if c.alias in weights:
            c.weights, c.problem = _user_weights(c.alias, weights[c.alias])
            c.source = "path" if c.problem is None else "missing"
        elif m in published:
            c.source, c.encoder = "published", str(published[m])
        out.append(c)
    if not named and beside == "published":
        largest = max(mrank[m] for m, _ in pairs)
        for m in model_defs:
            if mrank[m] >= largest or m in models:
                continue
            for d in data:
                published = (data_defs[d] or {}).get("published") or {}
                if m in published:
                    out.append(ScaleCell(m, d, mrank[m], drank[d], encoder=str(published[m]), source="published",
                                         beside=True))
    return sorted(out, key=lambda c: (c.model_rank, c.data_rank))


def _rerank(cells: list[ScaleCell]) -> list[ScaleCell]:
    """Ranks 0, 1, ... along each axis among the cells that run (the report's grid order)."""
    dense_m = {m: i for i, m in enumerate(dict.fromkeys(c.model for c in cells))}
    dense_d = {d: i for i, d in enumerate(sorted({c.data for c in cells}, key={c.data: c.data_rank for c in cells}.get))}
    for c in cells:
        c.model_rank, c.data_rank = dense_m[c.model], dense_d[c.data]
    return cells


def missing_published(cells: Sequence[ScaleCell]) -> list[str]:
    """``"<cell> (<entry>): <URL> -> <destination>"`` for each published cell whose file is not in
    the weights cache (``$MVP_TR_HOME/weights``), for the entries of :data:`PUBLISHED_FILES`. No torch."""
    from mvp_tr.core.paths import cache_root

    out = []
    for c in cells:
        if c.source == "published" and c.encoder in PUBLISHED_FILES:
            file, url = PUBLISHED_FILES[c.encoder]
            dest = cache_root() / "weights" / file
            if not dest.is_file():
                out.append(f"{c.alias} ({c.encoder}): {url} -> {dest}")
    return out


def _no_source(cell: ScaleCell) -> str:
    return (f"{cell.alias}: no published checkpoint for {cell.model} on {cell.data}; give weights.{cell.alias}=PATH "
            f"(an encoder.pth or a recipes.pretrain run dir) or pretrain=true (pre-trains it on data={cell.data})")


def plan(models: Sequence[str] | None, data: Sequence[str] | None, *, model_defs: Mapping, data_defs: Mapping,
         weights: Mapping | None, pretrain: bool, pretrain_config: Callable[[str, str], object] | None,
         cells: Sequence[str] | None = None, beside: str = "published", check_weights: bool = True) -> ScalePlan:
    """Resolve every cell's encoder (:func:`select`); raise one error naming all that stops the study.

    Args:
        models, data: the cross product's axes (names of ``model_defs`` / ``data_defs``); ignored
            when ``cells`` names the cells.
        model_defs: ``name -> {encoder: registry name}`` (``recipes/conf/scale/scale.yaml``, ``models:``),
            smallest first: the order of the model-size axis.
        data_defs: ``name -> {published: {model: registry name}, ...}`` (``datasets:``), smallest first.
        weights: ``<model>_<data> -> PATH`` given by the user.
        pretrain: pre-train the cells that have neither a path nor published weights.
        pretrain_config: ``(model, data) -> PretrainConfig`` of a cell's own pre-training (called
            only for cells that need it, so a study of published cells needs no data config).
        cells: the cells by name (``["vits_hoi", "vitl_ego"]``): each must be buildable.
        beside: ``published`` adds the published cells of smaller models (:func:`select`); ``none``.
        check_weights: read every path and published file now (:func:`mvp_tr.study.contenders.preflight`:
            torch); False stops after the import-light checks.

    Returns:
        A :class:`ScalePlan`: a cross-product cell with no source is in ``left_out`` with what would
        build it; the study needs one cell at least.

    Raises:
        UserError: an unknown or repeated name, a ``weights`` key that is no cell of the study, a
            named cell without a source, a pre-training config or its data missing, no cell left,
            every published file missing offline (URL and destination each), a local file that is
            unreadable or of another architecture than its cell's.

    Example (a fresh machine, offline: nothing runs until the published file is placed):
        >>> plan(["vits"], ["hoi"], model_defs={"vits": {"encoder": "mae_vit_small"}},
        ...      data_defs={"hoi": {"published": {"vits": "mae_vit_small.mvp_hoi"}}}, weights={},
        ...      pretrain=False, pretrain_config=None)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        mvp_tr.core.errors.UserError: ...published weight file(s) missing...: vits_hoi (mae_vit_small.mvp_hoi): https://...
    """
    chosen = select(models, data, cells, model_defs=model_defs, data_defs=data_defs, weights=weights, beside=beside)
    problems = []
    for cell in chosen:
        if cell.source != "missing" or cell.problem:
            continue
        if not pretrain:
            cell.problem = _no_source(cell)
            continue
        try:
            cell.pretrain_cfg = pretrain_config(cell.model, cell.data)
        except UserError as e:
            cell.problem = str(e)
            problems.append(cell.problem)
            continue
        lack = _missing_data(cell.pretrain_cfg)
        if lack:
            group = (data_defs[cell.data] or {}).get("pretrain_data", cell.data)
            cell.problem = (f"{cell.alias}: pretrain=true needs its data={cell.data} on this machine: {lack}; "
                            f"set data_base=<folder holding them> (recipes/conf/pretrain/data/{group}.yaml)")
            problems.append(cell.problem)
        else:
            cell.source = "pretrain"
    run = [c for c in chosen if c.source != "missing"]
    left = [c for c in chosen if c.source == "missing" and not c.explicit and c.problem not in problems]
    problems += [c.problem for c in chosen if c.source == "missing" and c.explicit]
    if not any(not c.beside for c in run) and not problems:  # the cells beside are context, not a study
        problems.append("no cell of this study can be built: " + " | ".join(c.problem for c in left))
    files = missing_published(run) if offline() else []
    if files:
        problems.insert(0, f"{len(files)} published weight file(s) missing and downloads are off (HF_HUB_OFFLINE/"
                           "MVP_TR_OFFLINE), so nothing was run; download each elsewhere and place it at the path "
                           "shown: " + "; ".join(files))
    absent = {f.split(" ", 1)[0] for f in files}
    if check_weights:  # a user file of another architecture: one line naming both, before the loader reads it
        for c in run:
            wrong = _wrong_arch(c) if c.source == "path" else None
            if wrong:
                problems.append(wrong)
                absent.add(c.alias)
    ready = {c.alias: _encoder_def(c) for c in run if c.source in ("path", "published") and c.alias not in absent}
    if ready and check_weights:  # published files present (downloaded now online), local files of the cell's architecture
        from mvp_tr.study.contenders import preflight, resolve_encoders

        try:
            preflight(resolve_encoders(list(ready), ready))
        except UserError as e:
            problems.append(str(e))
    if problems:
        note = f", {len(left)} left out for want of a source: {', '.join(c.alias for c in left)}" if left else ""
        raise UserError(f"scale cells that cannot be built, so nothing was run ({len(chosen)} cells in the study{note}): "
                        + " | ".join(problems))
    return ScalePlan(_rerank(run), left)


def _encoder_def(cell: ScaleCell, weights: str | None = None) -> dict:
    return {"name": cell.encoder, "weights": weights or (cell.weights if cell.source == "path" else "published")}


def build(cells: Sequence[ScaleCell], run_dir: str | Path, *, progress: bool = True,
          echo: Callable[[str], None] = print) -> dict[str, dict]:
    """Pre-train the cells that need it (resumably) and return compare's ``encoder_defs`` per cell alias.

    Sim-frame cells go through :func:`mvp_tr.mae.sim.mae_sim_path` (built once, cached by
    config: the cell equal to the sim default reuses its file); other data pre-train under
    ``<run_dir>/pretrain/<cell>/`` with ``resume=auto``, so a killed study continues the run.
    Each pre-trained cell's log line names its schedule (:func:`mvp_tr.mae.config.schedule_of`).
    """
    from mvp_tr.mae.sim import mae_sim_config_equal, mae_sim_path
    from mvp_tr.mae.config import schedule_of

    defs = {}
    for cell in cells:
        if cell.source in ("path", "published"):
            defs[cell.alias] = _encoder_def(cell)
        elif cell.source == "pretrain":
            echo(f"[scale] {cell.alias}: schedule {schedule_of(cell.pretrain_cfg)}")
            if cell.on_sim_frames and mae_sim_config_equal(cell.pretrain_cfg):
                echo(f"[scale] {cell.alias}: the sim default's MAE (cached; built on first use)")
                defs[cell.alias] = _encoder_def(cell, "sim")
                continue
            if cell.on_sim_frames:
                echo(f"[scale] {cell.alias}: pre-training on {cell.pretrain_cfg.data.sim_frames} sim frames "
                     "(cached by config; reused on a rerun)")
                path = mae_sim_path(progress=progress, cfg=cell.pretrain_cfg)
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
    ``scale`` so :mod:`mvp_tr.reports.study` can draw the grid."""
    return {c.alias: {"model": c.model, "data": c.data, "model_rank": c.model_rank, "data_rank": c.data_rank,
                      "source": c.source} for c in cells}


def _params(g, alias: str):
    p = g.encoders.get(alias, {}).get("params_m")
    return f" ({p:g}M)" if p is not None else ""


def report_section(groups: Sequence, study: ScalePlan, figure: Sequence[str], *, axis_names: Mapping | None = None,
                   data_defs: Mapping | None = None) -> list[str]:
    """The scale report's own section: the model-size axis (per model, smallest first, its cell on
    the largest data that ran: ViT-S HoI → ViT-B Ego → ViT-L/256 Ego in the paper's figure) with
    each step as a paired difference, then every cell of the study left out and every cell of the
    paper's figure (``figure``) that did not run, each with why and what would build it."""
    from mvp_tr.reports.study import percent, step_verdict

    ran = {c.alias: c for c in study.cells}
    lines = []
    for g in groups:
        here = [ran[a] for a in g.aliases() if a in ran]
        if not here:
            continue
        axis = {}
        for c in sorted(here, key=lambda c: (c.model_rank, c.data_rank)):
            axis[c.model] = c  # the largest data of each model wins
        cells = list(axis.values())
        lines += [f"## Model-size axis: {g.task} · {g.demos} demos · {len(g.seeds)} seeds × {g.variations} variations",
                  "", "| model | cell | success | 95% CI |", "|---|---|---|---|"]
        for c in cells:
            p = g.pooled(c.alias)
            name = (axis_names or {}).get(c.model, c.model)
            lines.append(f"| {name}{_params(g, c.alias)} | {c.alias} ({c.source}) | {percent(p['success_rate'])}% | "
                         f"[{percent(p['ci95'][0])}, {percent(p['ci95'][1])}] |")
        if len(cells) > 1:
            lines += ["", "Each step up the model-size axis (paired seed by seed):", ""]
            lines += [step_verdict(g, big.alias, small.alias, f"{small.alias} → {big.alias}") for small, big in zip(cells, cells[1:])]
        lines.append("")
    left = {c.alias: c for c in study.left_out}
    absent = [a for a in figure if a not in ran and a not in left]
    if left or figure:
        lines += ["## Cells not run", ""]
        in_fig = set(figure)
        for a, c in left.items():
            why = c.problem.removeprefix(f"{a}: ")
            lines.append(f"- {a}{' (in the paper figure)' if a in in_fig else ''}: left out: {why}")
        for a in absent:
            m, _, d = a.partition("_")
            published = ((data_defs or {}).get(d) or {}).get("published") or {}
            why = ("MVP published it: name it in cells= or model= / data=" if m in published else
                   f"no published checkpoint; cells=[{a}] with weights.{a}=PATH or pretrain=true builds it")
            lines.append(f"- {a} (in the paper figure): not in this study ({why})")
        if not left and not absent:
            lines.append("- none: every cell of the paper's figure ran")
        lines.append("")
    return lines
