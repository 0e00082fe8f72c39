"""What ``recipes.deploy`` runs: the policies checked (:mod:`mvp_tr.deploy.policies`), then one episode at the
robot's rate (:mod:`mvp_tr.deploy.loop`) or the operator's walk through the paper's evaluation protocol
(Appendix B, :mod:`mvp_tr.deploy.operator_eval`) with success read from a key press.

The loop itself is the env's: a real env paces every ``step`` with its own ``RateLoop`` (5 Hz) and
lists the guards that fired (``env.core.guards``); the episode prints them, keeps a live preview and
stops on done, on ``q`` / Ctrl-C (the robot's ``stop()``) or a terminating guard. The evaluation runs
every model, in a fixed order, at each fixed variation before the next, records each trial after it
ends (atomically, so an interrupted evaluation resumes at the next trial) and writes ``results.json``
+ ``report.md`` shaped like a compare run's.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict
from pathlib import Path

from mvp_tr.core.checkpoint import atomic_write_text
from mvp_tr.core.errors import UserError
from mvp_tr.deploy.loop import Preview, run_episode
from mvp_tr.deploy.operator_eval import operator_evaluation
from mvp_tr.deploy.policies import prepare_deployment

__all__ = ['run_deploy']


def run_deploy(*, policy, robot: str, run_dir: str | os.PathLike, mode: str = "episode", alias: str | None = None,
               models: Sequence[str] | None = None, dry_run: bool = True, variations: int | None = None,
               split: str = "test", max_steps: int | None = None, device="cpu", threads: int | None = None,
               preview: bool = True, verbose: bool | None = None, cameras: Sequence[str] | None = None,
               image_size: int | None = None, env_options: Mapping | None = None, ask: Callable[[str], str] | None = None,
               poll_key=None, echo: Callable[[str], None] = print) -> dict | None:
    """What ``python -m recipes.deploy`` runs: one episode (``mode="episode"``: ``episode.json`` in ``run_dir``)
    or the operator's evaluation (``mode="evaluate"``: :func:`operator_evaluation`), after every check of
    :func:`prepare_deployment`. ``verbose`` (default: on for an episode and for a dry run) prints every step;
    ``threads`` sets torch's threads while the policy runs. Returns the episode / results dict (None when the
    operator stopped an evaluation early or pressed Ctrl-C at a prompt).
    """
    from mvp_tr.core.runtime import torch_state

    if mode not in ("episode", "evaluate"):
        raise UserError(f"mode={mode!r} is unknown; use mode=episode (one episode) or mode=evaluate (the operator's "
                        "walk-through of the fixed variations)")
    if mode == "evaluate" and ask is None:
        raise UserError("mode=evaluate needs the operator: run it in a terminal")
    policies, env = prepare_deployment(policy, robot=robot, aliases=[alias] if alias else models, one=mode == "episode",
                                       cameras=cameras, image_size=image_size, dry_run=dry_run, device=device,
                                       env_options=env_options)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    echo(f"[deploy] {robot}{' (dry run: SDK fakes)' if dry_run else ''}, task {policies[0].task}: "
         + ", ".join(f"{p.alias} ({p.encoder})" for p in policies))
    try:
        with torch_state(threads=threads):
            if mode == "episode":
                ep = run_episode(env, policies[0].actor, max_steps=max_steps, echo=echo,
                                 verbose=True if verbose is None else verbose, poll_key=poll_key,
                                 preview=Preview(run_dir / "preview.png") if preview else None)
                out = {"policy": str(policies[0].path), "robot": robot, "dry_run": dry_run, **asdict(ep)}
                atomic_write_text(json.dumps(out, indent=1), run_dir / "episode.json")
                lat = sorted(ep.latency_ms)
                echo(f"{ep.steps} steps, stopped: {ep.stopped}, guards: {ep.guard_counts() or 'none'}, policy latency "
                     f"p50 {lat[len(lat) // 2] if lat else float('nan'):.1f} ms, loop periods {ep.periods or '-'}")
                return out
            results = operator_evaluation(env, policies, run_dir, ask=ask, robot=robot, variations=variations,
                                          split=split, max_steps=max_steps, echo=echo, poll_key=poll_key,
                                          preview=preview, verbose=dry_run if verbose is None else verbose,
                                          dry_run=dry_run)
            if results is not None:
                echo(f"{results['variations']} variations: " + ", ".join(
                    f"{a} {100 * e['success_rate']:.0f}% (95% CI {100 * e['ci95'][0]:.0f}-{100 * e['ci95'][1]:.0f}%)"
                    for a, e in results["encoders"].items()))
            return results
    except KeyboardInterrupt:  # at a prompt (an episode e-stops and returns on its own): the robot is idle
        echo(f"[deploy] interrupted; the trials done are kept in {run_dir}")
        return None
    finally:
        env.close()
