"""A study's ``report.md`` and figures from pooled groups (:func:`mvp_tr.results.groups.aggregate`).

* a table per task: every (condition, demo count, encoder) with the pooled success over seeds x
  variations, its 95% interval (a t interval over per-seed rates; Wilson with one seed), per-seed rates;
* paired comparisons against each group's best encoder, seed by seed (a paired t test over per-seed
  differences; exact McNemar over variations with one seed, about those trained policies), saying
  when two encoders cannot be told apart and when the seed count cannot resolve much at all;
* ``success.png``: bars with intervals per task and encoder (the paper's basic-tasks figure);
* ``sample_complexity_<task>.png`` and the line "demos needed to reach the best other encoder's
  largest-demo success" wherever a condition was run at several demo counts;
* for a ``recipes.scale`` grid: the (model x data) table, ``scale_<task>.png`` (success per model,
  a line per data, with intervals) and the paired steps along each axis (the paper's "scale model
  and data together").

Figures are drawn on ``matplotlib.figure.Figure`` (Agg canvas; no pyplot state, no backend change).
"""

from __future__ import annotations

import errno
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path

from mvp_tr.core.checkpoint import atomic_write_text
from mvp_tr.core.errors import UserError
from mvp_tr.stats import cluster_bootstrap, paired_difference, seed_count_warning
from mvp_tr.results.document import is_random_weights
from mvp_tr.results.groups import Group, aggregate, load_results

__all__ = ["condition_labels", "series", "demos_to_reach", "models_table", "scale_section", "write_study_report",
           "report"]

# why an output folder cannot be written: the user's to fix (another ``out`` / ``--out``), not a bug
UNWRITABLE = (errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOSPC, errno.EDQUOT, errno.ENOTDIR, errno.EEXIST)

# what each encoder family learned from (the "supervision" column of the paper's table of concurrent work)
SUPERVISION = {"mae": "image-only (MAE)", "vc1": "image-only (MAE)", "dinov2": "image-only (self-distillation)",
               "clip": "image-text", "r3m": "video-text", "vip": "video (value-implicit)",
               "imagenet": "image labels", "scratch": "none (trained on the demos)",
               "oracle": "none: the task's privileged state, no pixels (the bound)"}


def _flat(d: Mapping, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _set(value) -> bool:
    """Whether a condition sets this value (not off: None, or a number 0)."""
    return value is not None and not (isinstance(value, (int, float)) and not isinstance(value, bool) and value == 0)


def condition_labels(groups: Sequence[Group]) -> dict[str, str]:
    """condition hash -> a readable label: the config entries in which it differs from the other
    conditions of its task (``"default"`` where a task has one condition), after the study's name of the
    condition where its runs recorded one (``recipes.ablate``)."""
    labels: dict[str, str] = {}
    by_task: dict[tuple, dict[str, dict]] = {}
    names = {g.condition: g.name for g in groups if g.name}
    for g in groups:
        by_task.setdefault((g.task, g.split), {})[g.condition] = _flat(g.config)
    for conds in by_task.values():  # labels are unique within a task and split
        keys = set().union(*conds.values())
        varying = sorted(k for k in keys if len({repr(c.get(k)) for c in conds.values()}) > 1 and k != "encoders")
        used: list[str] = []
        for i, (h, flat) in enumerate(conds.items()):
            label = "unrecorded config" if h.startswith("unrecorded-") else \
                ", ".join(f"{k}={flat.get(k)}" for k in varying) or "default"
            if h in names:  # the study's own name first, then what it sets: "shift (augment.copies=2, augment.shift=8)"
                own = ", ".join(f"{k}={flat.get(k)}" for k in varying if _set(flat.get(k)))
                label = f"{names[h]} ({own})" if own else names[h]
            label = label if label not in used else f"{label} #{i}"
            used.append(label)
            labels.setdefault(h, label)
    return labels


def series(groups: Sequence[Group]) -> dict[tuple, list[Group]]:
    """(task, split, variations, condition) -> its groups in increasing demo count."""
    out: dict[tuple, list[Group]] = {}
    for g in groups:
        out.setdefault((g.task, g.split, g.variations, g.condition), []).append(g)
    return {k: sorted(v, key=lambda g: g.demos) for k, v in out.items()}


def demos_to_reach(curve: Sequence[Group], alias: str) -> tuple[float, int | None]:
    """(target, demos): the best *other* encoder's success at the largest demo count, and the
    fewest demos at which ``alias`` reaches it (None: not within the curve)."""
    last = curve[-1]
    others = [a for a in last.aliases() if a != alias]
    if not others:
        return float("nan"), None
    target = max(last.pooled(a)["success_rate"] for a in others)
    for g in curve:
        if alias in g.aliases() and g.pooled(alias)["success_rate"] >= target - 1e-12:
            return target, g.demos
    return target, None


def percent(x: float) -> str:
    return f"{100 * x:.1f}"


def _group_table(g: Group, label: str) -> list[str]:
    lines = []
    for alias in g.aliases():
        p = g.pooled(alias)
        per_seed = ", ".join(f"{100 * r:.0f}" for r in p["per_seed"])
        k = sum(sum(g.outcomes[alias][s]) for s in g.seeds)
        lines.append(f"| {label} | {g.demos} | {alias} | {percent(p['success_rate'])}% ({k}/{g.variations * len(g.seeds)}) "
                     f"| [{percent(p['ci95'][0])}, {percent(p['ci95'][1])}] | {per_seed} |")
    return lines


def models_table(g: Group) -> list[str]:
    """One group in the layout of the paper's table of concurrent work: model, supervision,
    parameters (M), success (%). ``random init`` weights are named as such (no pre-training)."""
    lines = ["| model | supervision | params (M) | success (%) |", "|---|---|---|---|"]
    for alias in sorted(g.aliases(), key=lambda a: (g.encoders[a].get("params_m") or 0, a)):
        e = g.encoders[alias]
        sup = SUPERVISION.get(e.get("family") or "", "?")
        if is_random_weights(e):
            sup = "none (random weights)"
        params = "?" if e.get("params_m") is None else f"{e['params_m']:g}"
        lines.append(f"| {alias} | {sup} | {params} | {100 * g.pooled(alias)['success_rate']:.1f} |")
    return lines


def _evidence(d: Mapping) -> str:
    """The paired difference's interval and test, named (never a p-value over pooled seed x variation cells)."""
    test = (f"paired t over {d['n_seeds']} seeds p = {d['p']:.3g}" if d["n_seeds"] > 1 else
            f"exact McNemar over variations p = {d['p']:.3g} (one seed: these two trained policies, not the encoders)")
    return f"{100 * d['difference']:+.1f} points, 95% CI [{100 * d['ci95'][0]:+.1f}, {100 * d['ci95'][1]:+.1f}], {test}"


def _comparisons(g: Group, label: str) -> list[str]:
    if len(g.aliases()) < 2:
        return []
    best = g.best()
    lines = [f"- {g.task} · {label} · {g.demos} demos · best {best}:"]
    warning = seed_count_warning(len(g.seeds), g.variations)
    if warning:
        lines.append(f"  - note: {warning}")
    for alias in g.visual():
        if alias == best:
            continue
        d = g.compare(best, alias)
        verdict = "better" if d["distinguishable"] else "cannot be told apart"
        lines.append(f"  - {best} − {alias}: {_evidence(d)}: {verdict}")
    for bound in g.bounds():  # the room a representation has on this task
        for alias in g.visual():
            d = g.compare(bound, alias)
            lines.append(f"  - the bound {bound} − {alias}: {_evidence(d)}")
    room = g.room()
    span = "" if room["span"] is None else f"; visual models {percent(room['span'][0])}–{percent(room['span'][1])}%"
    lines.append(f"  - room for a representation: **{room['verdict']}** ({room['why']}{span})")
    return lines


def _bars(groups: Sequence[Group], labels: Mapping[str, str], path: Path) -> Path:
    fig = bars_figure(groups, labels)
    fig.savefig(path, bbox_inches="tight")  # nothing outside the axes (legend, labels) is cut off
    return path


def bars_figure(groups: Sequence[Group], labels: Mapping[str, str]):
    """The success bars of every task and condition at its largest demo count (a matplotlib ``Figure``)."""
    from matplotlib.figure import Figure

    curves = series(groups)
    panels = [(k, c[-1]) for k, c in curves.items()]  # each series at its largest demo count
    aliases = list(dict.fromkeys(a for _, g in panels for a in g.aliases()))
    import textwrap

    names = []
    for (task, split, _, cond), g in panels:
        lab = labels.get(cond, "default")  # a long condition wraps at its commas, 30 characters a line
        lab = "\n".join(textwrap.wrap(lab, 30, break_long_words=False, break_on_hyphens=False))
        names.append(f"{task}\n{g.demos} demos · {len(g.seeds)} seeds" + ("" if lab == "default" else f"\n{lab}")
                     + ("" if split == "test" else " · VAL"))
    longest = max(len(line) for name in names for line in name.split("\n"))  # 7-pt labels: ~0.06 in a character
    legend = [a + (" (bound)" if any(a in g.bounds() for _, g in panels) else "") for a in aliases]
    legend_w = max(sum(0.06 * len(t) + 0.45 for t in legend[i:i + 4]) for i in range(0, len(legend), 4))
    wide = max(4.0, 1.1 * len(panels) * max(1, len(aliases)) * 0.5 + 2, len(panels) * (0.06 * longest + 0.2) + 1.0,
               legend_w + 0.4)  # the legend row above the axes fits the figure
    lines = max(name.count("\n") + 1 for name in names)  # room under the axis for the tallest label
    fig = Figure(figsize=(wide, 3.2 + 0.12 * lines), dpi=120)
    ax = fig.subplots()
    width = 0.8 / max(1, len(aliases))
    for j, alias in enumerate(aliases):
        xs, ys, lo, hi = [], [], [], []
        for i, (_, g) in enumerate(panels):
            if alias in g.aliases():
                p = g.pooled(alias)
                xs.append(i + (j - (len(aliases) - 1) / 2) * width)
                ys.append(100 * p["success_rate"])
                lo.append(100 * (p["success_rate"] - p["ci95"][0]))
                hi.append(100 * (p["ci95"][1] - p["success_rate"]))
        bound = any(alias in g.bounds() for _, g in panels)  # the privileged-state bound: grey, apart
        ax.bar(xs, ys, width=width, yerr=[lo, hi], capsize=3, label=alias + (" (bound)" if bound else ""), alpha=0.85,
               color="0.65" if bound else None, hatch="//" if bound else None)
    ax.set_xticks(range(len(panels)), names, fontsize=7)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success (%)")
    # above the axes: bars near 100 % would hide under a legend inside them
    ax.legend(fontsize=7, ncols=min(4, len(aliases)), loc="lower center", bbox_to_anchor=(0.5, 1.0), frameon=False)
    fig.suptitle("pooled success over seeds × variations, 95% interval", fontsize=9)
    fig.tight_layout()
    return fig


def _curve(curve: Sequence[Group], label: str, path: Path) -> Path:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.6, 3.4), dpi=120)
    ax = fig.subplots()
    for alias in dict.fromkeys(a for g in curve for a in g.aliases()):
        pts = [(g.demos, g.pooled(alias)) for g in curve if alias in g.aliases()]
        xs = [d for d, _ in pts]
        ax.plot(xs, [100 * p["success_rate"] for _, p in pts], marker="o", label=alias)
        ax.fill_between(xs, [100 * p["ci95"][0] for _, p in pts], [100 * p["ci95"][1] for _, p in pts], alpha=0.15)
    g = curve[-1]
    ax.set_xticks([c.demos for c in curve])
    ax.set_xlabel("demonstrations")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.set_title(f"{g.task} · {len(g.seeds)} seeds × {g.variations} variations" + ("" if label == "default" else f"\n{label}"),
                 fontsize=8)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    return path


def _axes(g: Group) -> tuple[list[str], list[str], dict[tuple[str, str], str]]:
    """(models, data, (model, data) -> alias) of a scale group, each axis in its grid order."""
    cells = {a: g.scale[a] for a in g.aliases() if a in g.scale}
    models = sorted({c["model"]: c["model_rank"] for c in cells.values()}.items(), key=lambda kv: kv[1])
    data = sorted({c["data"]: c["data_rank"] for c in cells.values()}.items(), key=lambda kv: kv[1])
    return [m for m, _ in models], [d for d, _ in data], {(c["model"], c["data"]): a for a, c in cells.items()}


def step_verdict(g: Group, big: str, small: str, what: str) -> str:
    d = g.compare(big, small)
    verdict = ("higher" if d["difference"] > 0 else "lower") if d["distinguishable"] else "cannot be told apart"
    return (f"- {what}: {small} {percent(g.pooled(small)['success_rate'])}% → {big} {percent(g.pooled(big)['success_rate'])}%: "
            f"{_evidence(d)}: {verdict}")


def scale_section(g: Group, path: Path) -> list[str]:
    """The scale grid of one group: a (model x data) table of pooled success with intervals, the
    figure at ``path``, and every one-step move along an axis plus the diagonal (smallest model on
    the smallest data vs the largest on the largest), each as a paired difference."""
    from matplotlib.figure import Figure

    models, data, at = _axes(g)
    lines = [f"## Scale grid: {g.task} · {g.demos} demos · {len(g.seeds)} seeds × {g.variations} variations", "",
             "| model \\ data | " + " | ".join(data) + " |", "|---" * (len(data) + 1) + "|"]
    for m in models:
        row = []
        for d in data:
            a = at.get((m, d))
            p = g.pooled(a) if a else None
            row.append("—" if p is None else f"{percent(p['success_rate'])}% [{percent(p['ci95'][0])}, {percent(p['ci95'][1])}]")
        params = next((g.encoders[at[(m, d)]].get("params_m") for d in data if (m, d) in at), None)
        lines.append(f"| {m} ({params:g}M) | " + " | ".join(row) + " |" if params is not None else
                     f"| {m} | " + " | ".join(row) + " |")
    lines += ["", "Each step along one axis, and both together (paired seed by seed):", ""]
    for d in data:
        for small, big in zip(models, models[1:]):
            if (small, d) in at and (big, d) in at:
                lines.append(step_verdict(g, at[(big, d)], at[(small, d)], f"model {small} → {big} on {d}"))
    for m in models:
        for small, big in zip(data, data[1:]):
            if (m, small) in at and (m, big) in at:
                lines.append(step_verdict(g, at[(m, big)], at[(m, small)], f"data {small} → {big} with {m}"))
    lo, hi = (models[0], data[0]), (models[-1], data[-1])
    if len(models) > 1 and len(data) > 1 and lo in at and hi in at:  # a 1-row grid: the step above already
        lines.append(step_verdict(g, at[hi], at[lo], "model and data together"))
    fig = Figure(figsize=(4.6, 3.4), dpi=120)
    ax = fig.subplots()
    for d in data:
        pts = [(i, g.pooled(at[(m, d)])) for i, m in enumerate(models) if (m, d) in at]
        xs = [i for i, _ in pts]
        ax.plot(xs, [100 * p["success_rate"] for _, p in pts], marker="o", label=f"data {d}")
        ax.fill_between(xs, [100 * p["ci95"][0] for _, p in pts], [100 * p["ci95"][1] for _, p in pts], alpha=0.15)
    ax.set_xticks(range(len(models)), models)
    ax.set_xlabel("model")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.set_title(f"{g.task} · {len(g.seeds)} seeds × {g.variations} variations, 95% interval", fontsize=8)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    return lines + ["", f"![scale]({path.name})", ""]


def _sets_section(g: Group, label: str) -> list[str]:
    """The held-out evaluation sets of a group (``recipes.probe``'s objects, allegro_reach's unseen ones), pooled
    over its seeds like the task's own variations, each model against the best on that set, seed by seed."""
    lines = ["", f"Evaluation sets ({label}, {len(g.seeds)} seeds): success pooled over seeds × variations, 95% "
             "interval over the seeds; per seed, the successes", "", "| set | model | success | 95% CI | per seed |",
             "|---|---|---|---|---|"]
    notes = []
    for name, per_alias in g.sets.items():
        full = {a: per for a, per in per_alias.items() if set(per) == set(g.seeds)}
        pooled = {a: cluster_bootstrap([per[s] for s in g.seeds]) for a, per in full.items()}
        for a, p in pooled.items():
            lines.append(f"| {name} | {a} | {percent(p['success_rate'])}% | [{percent(p['ci95'][0])}, {percent(p['ci95'][1])}] | "
                         + " ".join(str(sum(full[a][s])) for s in g.seeds) + f" (of {len(full[a][g.seeds[0]])}) |")
        if len(full) > 1:
            best = max(pooled, key=lambda a: pooled[a]["success_rate"])
            for a in full:
                if a != best:
                    d = paired_difference([full[best][s] for s in g.seeds], [full[a][s] for s in g.seeds])
                    notes.append(f"- {name}: {best} − {a}: {100 * d['difference']:+.1f} points, 95% CI "
                                 f"[{100 * d['ci95'][0]:+.1f}, {100 * d['ci95'][1]:+.1f}], p = {d['p']:.3g}: "
                                 + ("better" if d["distinguishable"] else "cannot be told apart"))
    return lines + ([""] + notes if notes else [])


def write_study_report(groups: Sequence[Group], out_dir: str | Path, *, title: str = "Study") -> Path:
    """``report.md``, ``success.png`` and one ``sample_complexity_<task>[_k].png`` per multi-demo
    series into ``out_dir``; returns the report's path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    labels = condition_labels(groups)
    n_runs = sum(len(g.paths) for g in groups)
    lines = [f"# {title}", "", f"{n_runs} runs in {len(groups)} groups (runs that differ only in their seed pool "
             "together). Success is pooled over seeds × variations; the 95% interval is a t interval over the "
             "per-seed rates, the seed being the unit that was trained (Wilson over variations for one seed, "
             "about that trained policy).", ""]
    if any(g.split == "val" for g in groups):
        lines += ["> Groups marked VAL are on the **validation split**: for choosing defaults, not test results.", ""]
    for task in dict.fromkeys(g.task for g in groups):
        lines += [f"## {task}", "", "| condition | demos | model | success | 95% CI | per seed (%) |", "|---|---|---|---|---|---|"]
        for g in (g for g in groups if g.task == task):
            lab = labels[g.condition] + ("" if g.split == "test" else " (VAL)")
            lines += _group_table(g, lab)
        lines += ["", "Paired comparisons, seed by seed (a paired t test over the per-seed differences; with one "
                  "seed exact McNemar over the variations):", ""]
        for g in (g for g in groups if g.task == task):
            lines += _comparisons(g, labels[g.condition])
        for g in (g for g in groups if g.task == task and g.sets):
            lines += _sets_section(g, labels[g.condition])
        largest = max((g for g in groups if g.task == task), key=lambda g: (g.split == "test", g.demos))
        lines += ["", f"Models at {largest.demos} demos ({labels[largest.condition]}), in the layout of the paper's "
                  "table of concurrent work:", ""] + models_table(largest)
        lines.append("")
    figures = [_bars(groups, labels, out_dir / "success.png")]
    lines += ["![success](success.png)", ""]
    per_task: dict[str, int] = {}
    for (task, split, _, cond), curve in ((k, c) for k, c in series(groups).items() if len(c) > 1):
        i = per_task[task] = per_task.get(task, -1) + 1  # the first curve of a task: sample_complexity_<task>.png
        name = f"sample_complexity_{task}{'' if i == 0 else f'_{i}'}.png"
        figures.append(_curve(curve, labels[cond], out_dir / name))
        lines += [f"## Sample complexity: {task} · {labels[cond]}", ""]
        for alias in curve[-1].aliases() if len(curve[-1].aliases()) > 1 else ():
            target, n = demos_to_reach(curve, alias)
            what = f"the best other encoder's {curve[-1].demos}-demo success ({percent(target)}%)"
            lines.append(f"- {alias}: reaches {what} at {n} demos" if n is not None else
                         f"- {alias}: does not reach {what} within {curve[-1].demos} demos")
        lines += ["", f"![sample complexity]({name})", ""]
    for task in dict.fromkeys(g.task for g in groups):
        grids = [g for g in groups if g.task == task and len([a for a in g.aliases() if a in g.scale]) > 1]
        for i, g in enumerate(grids):
            lines += scale_section(g, out_dir / f"scale_{task}{'' if i == 0 else f'_{i}'}.png")
    notes = [n for g in groups for n in g.notes]
    if notes:
        lines += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    lines += ["## Sources", ""] + [f"- {p}" for g in groups for p in g.paths] + [""]
    return atomic_write_text("\n".join(lines), out_dir / "report.md")


def report(runs: str | Path | Iterable[str | Path], out: str | Path | None = None, *, title: str = "Study report",
           echo: Callable[[str], None] = print) -> Path:
    """Pool any mix of ``results.json`` into one report: what ``recipes.report`` (``mvp-report``) runs.

    Runs that differ only in their seed pool together (:func:`mvp_tr.results.groups.aggregate`); every file
    is checked as it is read (:func:`mvp_tr.results.document.read_results`). Writes ``report.md``,
    ``success.png`` and a ``sample_complexity_<task>.png`` per multi-demo series
    (:func:`write_study_report`), then says how many runs it pooled to ``echo``.

    Args:
        runs: folders searched recursively for ``results.json``, or ``results.json`` files.
        out: the output folder (default: the first folder of ``runs``, or the first file's folder).
        title: the report's title.

    Returns:
        The path of ``report.md``.

    Raises:
        UserError: a missing or damaged ``results.json``, an offline run, or an output folder that
            cannot be written.

    Example:
        >>> import tempfile
        >>> from mvp_tr.results.document import build_results, write_results
        >>> run = tempfile.mkdtemp()
        >>> _ = write_results(build_results(task="reach_block", demos=2, seed=0, outcomes={"mae": [True, False]},
        ...                                 encoders={"mae": {"name": "mae_vit_base"}}), run)
        >>> report(run).name
        1 runs pooled
        'report.md'
    """
    runs = [runs] if isinstance(runs, (str, Path)) else list(runs)
    docs = load_results(runs)
    groups = aggregate(docs)
    first = Path(runs[0])
    out = Path(out) if out is not None else (first if first.is_dir() else first.parent)
    try:
        path = write_study_report(groups, out, title=title)
    except UserError:  # already one line (a full disk: mvp_tr.core.errors.NoSpace)
        raise
    except OSError as e:
        if e.errno not in UNWRITABLE:
            raise
        raise UserError(f"cannot write {e.filename or out}: {e.strerror}; pass --out <folder> (one you can "
                        "write)") from None  # out= here
    echo(f"{len(docs)} runs pooled")
    return path
