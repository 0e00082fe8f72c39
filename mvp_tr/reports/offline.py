"""The outputs of an offline comparison (:func:`mvp_tr.study.offline.run_offline`): ``report.md`` and ``offline.png``.

Both read only the results dict that ``results.json`` holds, so a run can be re-reported from its file.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from mvp_tr.core.checkpoint import atomic_write_text

__all__ = ["BANNER", "write_offline_report", "plot_offline"]

BANNER = ("> **OFFLINE EVALUATION**: the action error of each policy on held-out recorded episodes, **not task "
          "success** (no robot ran); a lower error need not mean more successes.")


def _ci(v: float, ci, fmt: str = "{:.3g}", scale: float = 1.0) -> str:
    return fmt.format(scale * v) + (" [" + ", ".join(fmt.format(scale * x) for x in ci) + "]" if ci
                                    else " (no interval: 1 episode)")


def _table(rows: Mapping, head: str, cells: Callable) -> list[str]:
    return [f"| model | {head} |", "|---|" + "---|" * (head.count("|") + 1)] + [
        f"| {a} | " + " | ".join(cells(r)) + " |" for a, r in rows.items()]


def write_offline_report(results: Mapping, run_dir: str | Path, *, plot_name: str = "offline.png") -> Path:
    """``report.md`` of :func:`run_offline`: the banner, the table with intervals, then per episode, per
    action dimension and the paired differences."""
    split, d, grip = results["split"], results["dataset"], results["gripper_levels"] is not None
    n_held = len(split["heldout_episodes"])
    rows = {**{a: dict(e, name=f"`{e['name']}`") for a, e in results["encoders"].items()},
            **{f"predict {n} (baseline)": dict(b, name="", weights="") for n, b in results["baselines"].items()}}
    head = ("encoder | weights | action error (normalised MSE) [95% CI] | action MSE (dataset units) [95% CI]"
            + (" | gripper accuracy [95% CI]" if grip else ""))
    lines = [f"# {results['task']}: offline action error, {results['demos']} train episodes, seed {results['seed']}",
             "", BANNER, "",
             f"Dataset `{d['path']}` ({d['episodes']} episodes, {d['frames']} frames; camera {results['camera']}, "
             f"{results['image_size']} px): trained on episodes {split['train_episodes']}, evaluated on the "
             f"{n_held} held-out episodes {split['heldout_episodes']} ({split['heldout_frames']} "
             f"steps). Split: {split['rule']} (heldout={split['heldout']}, split_seed={split['split_seed']}).", ""]
    lines += _table(rows, head, lambda e: [e["name"], e["weights"], _ci(e["action_nmse"], e["action_nmse_ci95"]),
                                           _ci(e["action_mse"], e["action_mse_ci95"])]
                    + ([_ci(e["gripper_accuracy"], e["gripper_accuracy_ci95"], "{:.1f}%", 100)] if grip else []))
    lines += ["", "Normalised MSE: each action dimension's squared error over that dimension's variance in the train "
              "actions, averaged over dimensions (predicting the train mean scores about 1). Every number is the mean "
              "over held-out episodes of the episode's mean over its steps; intervals: percentile bootstrap over "
              f"held-out episodes ({results['bootstrap_draws']} draws)"
              + (f", rough with only {n_held} of them." if n_held < 10 else ".")
              + (f" Gripper: the last action dimension takes the two values {results['gripper_levels']}." if grip else ""),
              "", "Per episode (normalised MSE):", ""]
    lines += _table(rows, " | ".join(f"ep {i}" for i in split["heldout_episodes"]),
                    lambda e: [f"{v:.3g}" for v in e["per_episode_nmse"]])
    lines += ["", "Per action dimension (MSE in dataset units):", ""]
    lines += _table(rows, " | ".join(f"a{i}" for i in range(results["action_dim"])),
                    lambda e: [f"{v:.3g}" for v in e["mse_per_dim"]])
    if results["paired"]:
        lines += ["", "Paired differences (normalised MSE, a - b, on the same held-out episodes):", ""]
        for p in results["paired"]:
            verdict = (f"{p['a'] if p['difference'] < 0 else p['b']} has the lower error" if p["distinguishable"]
                       else "cannot be told apart")
            lines.append(f"- {p['a']} - {p['b']}: {_ci(p['difference'], p['ci95'], '{:+.3g}')}: {verdict}")
    for key in ("timings", "notes"):
        lines += ["", f"## {key}", ""] + [f"- {k}: {v}" for k, v in results[key].items()]
    lines += ["", f"![offline action error]({plot_name})", ""]
    return atomic_write_text("\n".join(lines), Path(run_dir) / "report.md")


def plot_offline(results: Mapping, run_dir: str | Path, name: str = "offline.png") -> Path:
    """Each model's normalised action error with its interval (the baselines as lines), and one held-out
    episode's recorded action dimensions beside every model's prediction (own Agg canvas, no pyplot)."""
    from matplotlib.figure import Figure

    enc, trace, dims = results["encoders"], results["trace"], results["action_dim"]
    cols = min(dims, 4)
    rows = 1 + -(-dims // cols)  # the bar chart, then one small panel per action dimension
    fig = Figure(figsize=(3.2 * cols, 2.4 * rows), dpi=110)
    grid = fig.add_gridspec(rows, cols)
    ax = fig.add_subplot(grid[0, :])
    values = [e["action_nmse"] for e in enc.values()]
    cis = [e["action_nmse_ci95"] or [v, v] for e, v in zip(enc.values(), values)]  # no interval from 1 episode
    err = [[v - lo for v, (lo, _) in zip(values, cis)], [hi - v for v, (_, hi) in zip(values, cis)]]
    ax.bar(list(enc), values, yerr=err, capsize=4, color="tab:blue", alpha=0.85)
    for (base, b), style in zip(results["baselines"].items(), ("--", ":")):
        ax.axhline(b["action_nmse"], color="grey", linestyle=style, label=f"predict {base}")
    ax.set_ylim(bottom=0)
    ax.set_ylabel("normalised action MSE")
    ax.set_title(f"{results['task']} · offline action error on {len(results['split']['heldout_episodes'])} held-out "
                 "episodes (not success) · 95% bootstrap CI", fontsize=9)
    ax.legend(fontsize=7)
    recorded = np.asarray(trace["recorded"])
    for d in range(dims):
        a = fig.add_subplot(grid[1 + d // cols, d % cols])
        a.plot(recorded[:, d], color="black", linewidth=2, label="recorded")
        for alias, p in trace["predicted"].items():
            a.plot(np.asarray(p)[:, d], linewidth=1, label=alias)
        a.set_title(f"held-out episode {trace['episode']} · action {d}", fontsize=8)
        a.tick_params(labelsize=7)
    fig.axes[1].legend(fontsize=6)
    fig.tight_layout()
    path = Path(run_dir) / name
    fig.savefig(path)
    return path
