"""One run's report: ``report.md`` (the success table, per variation, the evaluation sets) and a bar chart
with Wilson intervals."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from mvp_tr.core.checkpoint import atomic_write_text
from mvp_tr.results.document import is_bound
from mvp_tr.stats import mcnemar_exact

__all__ = ['write_report', 'plot_success']


def _mark(s: bool) -> str:
    return "✓" if s else "·"


def write_report(results: dict, run_dir: str | Path, *, plot_name: str = "success.png") -> Path:
    """``report.md``: the results table, per-variation outcomes and paired tests against the best."""
    enc = results["encoders"]
    lines = [f"# {results['task']}: {results['demos']} demos, {results['variations']} variations, "
             f"seed {results['seed']}", ""]
    lines += ["| model | encoder | weights | success | 95% CI (Wilson) |", "|---|---|---|---|---|"]
    for alias, e in enc.items():
        lo, hi = e["ci95"]
        lines.append(f"| {alias} | `{e['name']}` | {e['weights']} | {100 * e['success_rate']:.1f}% "
                     f"({sum(e['successes'])}/{len(e['successes'])}) | [{100 * lo:.1f}, {100 * hi:.1f}] |")
    k = results["variations"]
    lines += ["", "Per variation (✓ success, · failure), all models run at each variation in turn:", "",
              "| model | " + " | ".join(str(i) for i in range(k)) + " |", "|---|" + "---|" * k]
    for alias, e in enc.items():
        lines.append(f"| {alias} | " + " | ".join(_mark(s) for s in e["successes"]) + " |")
    visual = [a for a in enc if not is_bound(enc[a])]
    if len(visual) > 1:
        best = max(visual, key=lambda a: enc[a]["success_rate"])
        lines += ["", f"Paired exact McNemar test over the variations against the best visual model ({best}); with "
                  "one seed it is about these trained policies, not the encoders (a study over seeds: "
                  "`recipes.report`):", ""]
        for alias in visual:
            if alias != best:
                p = mcnemar_exact(enc[best]["successes"], enc[alias]["successes"])
                lines.append(f"- {best} vs {alias}: p = {p:.3g}")
    bounds = [a for a in enc if is_bound(enc[a])]
    if bounds and visual:
        lines += ["", "The pipeline's bound (the same controller and BC on the task's privileged state, no pixels): "
                  + "; ".join(f"{b} − {v} = {100 * (enc[b]['success_rate'] - enc[v]['success_rate']):+.1f} points"
                              for b in bounds for v in visual)
                  + ". A visual model near the bound leaves no room to rank encoders on this task."]
    if results.get("eval_sets"):
        lines += _eval_sets_section(results)
    for key in ("timings", "notes"):
        if key in results:
            lines += ["", f"## {key}", ""] + [f"- {k}: {v}" for k, v in results[key].items()]
    lines += ["", f"![success rates]({plot_name})", ""]
    return atomic_write_text("\n".join(lines), Path(run_dir) / "report.md")


def _rate(summary: Mapping) -> str:
    succ = summary["successes"]
    lo, hi = summary["ci95"]
    return f"{100 * summary['success_rate']:.1f}% ({sum(succ)}/{len(succ)}) [{100 * lo:.1f}, {100 * hi:.1f}]"


def _eval_sets_section(results: dict) -> list[str]:
    """Success on the task's own variations beside each held-out evaluation set (Wilson 95% intervals)."""
    sets = results["eval_sets"]
    enc = results["encoders"]
    lines = ["", "## Evaluation sets", "",
             "Every model was also run on these held-out conditions (each block: the same variations with "
             "other env options); success, (successes/trials), 95% CI (Wilson):", "",
             "| model | the task's variations | " + " | ".join(sets) + " |", "|---|---|" + "---|" * len(sets)]
    for alias, e in enc.items():
        lines.append(f"| {alias} | {_rate(e)} | " + " | ".join(_rate(s["encoders"][alias]) for s in sets.values()) + " |")
    lines.append("")
    for name, s in sets.items():
        lines.append(f"- {name}: " + "; ".join(", ".join(f"{k}={v}" for k, v in block.items()) or "as trained"
                                              for block in s["env"]))
    return lines


def plot_success(results: dict, run_dir: str | Path, name: str = "success.png") -> Path:
    """Bar chart of success rates with Wilson 95% error bars.

    Drawn on a ``matplotlib.figure.Figure`` with its own Agg canvas: neither pyplot's figure list
    nor the process's matplotlib backend is touched.
    """
    from matplotlib.figure import Figure

    enc = results["encoders"]
    aliases = list(enc)
    rates = [100 * enc[a]["success_rate"] for a in aliases]
    err = [[r - 100 * enc[a]["ci95"][0] for a, r in zip(aliases, rates)],  # Wilson: exact at 0 and K (stats)
           [100 * enc[a]["ci95"][1] - r for a, r in zip(aliases, rates)]]
    fig = Figure(figsize=(max(3.0, 1.2 * len(aliases) + 1), 3.2), dpi=120)
    ax = fig.subplots()
    colors = ["tab:gray" if is_bound(enc[a]) else "tab:blue" for a in aliases]  # the privileged-state bound apart
    ax.bar(aliases, rates, yerr=err, capsize=4, color=colors, alpha=0.85)
    for i, (r, up) in enumerate(zip(rates, err[1])):
        ax.text(i + 0.08, r + up + 1.5, f"{r:.0f}%", ha="left", va="bottom", fontsize=8)
    ax.set_ylim(0, 110)
    ax.set_ylabel("success (%)")
    ax.set_title(f"{results['task']} · {results['demos']} demos · {results['variations']} variations", fontsize=9)
    ax.tick_params(axis="x", labelsize=8)
    fig.tight_layout()
    path = Path(run_dir) / name
    fig.savefig(path)  # Figure's default canvas is Agg
    return path
