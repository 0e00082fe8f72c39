"""The operator's walk-through of the fixed-variation protocol on a robot (the paper's Appendix B, a human
judging success): :func:`variation_setup` says how to set each variation's scene, :func:`operator_evaluation`
runs every model, in one fixed order, at each variation before the next, reads each trial's success from
a key press (``y`` / ``n``; ``r`` voids and reruns the trial, its reason logged), appends every finished
trial to ``trials.json`` atomically (a rerun in the same run dir resumes at the next trial) and writes
``results.json`` + ``report.md`` + ``success.png`` as a compare run does, so ``recipes.report`` reads them.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from mvp_tr.core import keys
from mvp_tr.bc.saved import policy_sha256
from mvp_tr.core.checkpoint import atomic_write_text
from mvp_tr.core.errors import UserError
from mvp_tr.deploy.loop import Preview, run_episode

__all__ = ["variation_setup", "operator_evaluation"]

log = logging.getLogger(__name__)


def _object_poses(task: str, ks: Sequence[int], split: str) -> list[str]:
    """The free objects' poses in the simulated task at each variation (``""`` where it places none)."""
    import tasks

    core = tasks.make_sim(task, cameras=("wrist",), image_size=16)  # built, never rendered: only the placement is read
    try:
        m, d, out = core.model, core.data, []
        free = [j for j in range(m.njnt) if int(m.jnt_type[j]) == 0]  # mjJNT_FREE
        for k in ks:
            core.place_objects(k, split=split)
            poses = []
            for j in free:
                q = d.qpos[m.jnt_qposadr[j]:m.jnt_qposadr[j] + 7]
                if q[2] > -0.005:  # objects a task parks for this variation wait under the table
                    yaw = math.degrees(2 * math.atan2(q[6], q[3]))
                    poses.append(f"{m.body(int(m.jnt_bodyid[j])).name} at x {q[0]:.3f} m, y {q[1]:+.3f} m, yaw {yaw:.0f}°")
            out.append("; ".join(poses))
        return out
    finally:
        core.close()


def variation_setup(task: str | None, variations: int, split: str = "test", *, env=None) -> list[str]:
    """What the operator sets up for each of the first ``variations`` fixed variations of ``split``.

    The env's own description where its core has one (``describe_variation(k, split) -> str``), else the
    objects' poses in the simulated task at that variation (its scene frame: x forward from the robot
    base, y to its left) beside the grid cell, else the grid cell alone.

    Example:
        >>> variation_setup("reach_block", 1)[0]  # doctest: +SKIP
        'grid cell 0 of 4 x 4 (row 0 nearest the robot, column 0 at -y): block at x 0.375 m, y -0.075 m, yaw 0°'
    """
    core = getattr(env, "core", env)
    hook = getattr(core, "describe_variation", None)
    if callable(hook):
        return [str(hook(k, split)) for k in range(variations)]
    cells = [f"grid cell {k} of 4 x 4 (row {k // 4} nearest the robot, column {k % 4} at -y)" if split == "test" else
             f"validation point {k} (interior grid corner row {k // 3}, column {k % 3})" for k in range(variations)]
    try:
        poses = _object_poses(task, range(variations), split) if task else [""] * variations
    except (ValueError, RuntimeError, AttributeError) as e:  # a task not simulated here (or an external one)
        log.info("no simulated placement for %s: %s", task, e)
        poses = [""] * variations
    return [f"{c}: {p}" if p else c for c, p in zip(cells, poses)]


def _until_end_of_input(ask: Callable[[str], str], record: Path, progress: dict, total: int) -> Callable[[str], str]:
    """``ask``, with the end of the operator's input (EOF: a closed pipe, Ctrl-D) as one :class:`UserError`
    that says how many trials are kept and how to resume, instead of an ``EOFError`` traceback."""
    def ask_or_stop(prompt: str) -> str:
        try:
            return ask(prompt)
        except EOFError:
            raise UserError(f"the operator's input ended (end of file) at the prompt {prompt.strip()!r}; "
                            f"{len(progress['trials'])} of {total} trials are kept in {record}: run the same "
                            "command in a terminal to resume") from None
    return ask_or_stop


def _ask_outcome(ask: Callable[[str], str], label: str) -> str:
    """``y``, ``n`` or ``r`` from the operator (asked again on anything else)."""
    while True:
        answer = ask(f"{label} success? [y]es / [n]o / [r]erun (void this trial): ").strip().lower()[:1]
        if answer in ("y", "n", "r"):
            return answer


def _progress(path: Path, protocol: dict) -> dict:
    """The trials recorded so far in ``path`` (a fresh record when it does not exist)."""
    if not path.exists():
        return {"protocol": protocol, "trials": [], "voided": []}
    saved = json.loads(path.read_text())
    if saved.get("protocol") != protocol:
        raise UserError(f"{path} records an operator evaluation of other policies or settings "
                        f"({saved.get('protocol')}); resume it with those, or give another run dir")
    return saved


def _results(policies, progress: dict, n: int, *, robot: str, split: str, dry_run: bool) -> dict:
    from mvp_tr.results.document import build_results

    got = {(t["variation"], t["model"]): t for t in progress["trials"]}
    outcomes = {p.alias: [got[k, p.alias]["success"] for k in range(n)] for p in policies}
    infos = {}
    for p in policies:
        keep = {k: p.info[k] for k in ("family", "params_m", "weights_file", "trainable") if k in p.info}
        infos[p.alias] = {"name": p.info.get("name", p.encoder), "weights": p.info.get("weights", p.weights_id),
                          "weights_id": p.weights_id, **keep, "policy": str(p.path), "demos": p.run.get("demos"),
                          "steps": [got[k, p.alias]["steps"] for k in range(n)]}
    demos, seeds = {p.run.get("demos") for p in policies}, {p.run.get("seed") for p in policies}
    voided = progress["voided"]
    notes = {"evaluation": f"an operator judged every trial on the {robot}" + (" (dry run: SDK fakes)" if dry_run else ""),
             "voided trials": "; ".join(f"variation {v['variation']} {v['model']}: {v['reason']}" for v in voided)
             or "none"}
    if len(demos) > 1:
        notes["demos"] = "differ per model (encoders.<alias>.demos)"
    config = {"evaluation": "operator", "robot": robot, "encoders": [p.alias for p in policies],
              "source": {p.alias: p.run.get("config") for p in policies}}
    cameras = sorted({p.camera for p in policies})
    one = lambda values: (next(iter(values)) or 0) if len(values) == 1 else 0  # noqa: E731  (unknown or mixed: 0)
    return build_results(task=policies[0].task or "unknown", demos=one(demos), seed=one(seeds), outcomes=outcomes,
                         encoders=infos,
                         extra={"split": split, "camera": cameras[0] if len(cameras) == 1 else cameras,
                                "image_size": policies[0].image_size, "robot": robot, "evaluation": "operator",
                                "dry_run": bool(dry_run), "config": config, "trials": progress["trials"],
                                "voided": voided, "notes": notes})


def _clear_latch(core, stopped: str, ask, echo, label: str) -> None:
    """After a trial: what the robot latched (the e-stop; on the xArm also a controller error, ``core.latched``) is
    cleared only by an explicit ``enable()``, once the operator has checked the robot and pressed Enter; the prompt
    names what it clears. An enable the controller refuses (an E-stop button still pressed) is said and asked again."""
    enable = getattr(core, "enable", None)
    if enable is None:
        return
    while True:
        latched = getattr(core, "latched", None)
        if latched is None and not stopped.endswith("e-stop"):
            return
        what = latched or "the e-stop"
        clears = "" if what == "the e-stop" else f", which clears {what.split(' (')[0]}"
        ask(f"{label} {what} is latched: check the robot and its surroundings, Enter to re-enable{clears}: ")
        try:
            enable()  # commands the measured pose: nothing moves until the next trial's reset
            return
        except RuntimeError as err:
            echo(f"{label} could not re-enable: {err}")
            stopped = ""


def operator_evaluation(env, policies: Sequence, run_dir: str | os.PathLike, *, ask: Callable[[str], str], robot: str,
                        variations: int | None = None, split: str = "test", max_steps: int | None = None,
                        echo: Callable[[str], None] = print, poll_key=None, preview: bool = True,
                        verbose: bool = False, dry_run: bool = False) -> dict | None:
    """The paper's protocol on a robot: at each fixed variation, every model in turn, success from the operator.

    For each of the first ``variations`` variations of ``split`` the operator is told how to set the scene
    (:func:`mvp_tr.deploy.operator_eval.variation_setup`); then every policy runs once at it, in the order given (the same
    at every variation), each trial started by ``ask`` (Enter; ``q`` stops: the trials so far are kept) and
    judged by it (``y`` / ``n``; ``r`` voids the trial, asks why, logs it and runs it again). Each finished
    trial is appended to ``run_dir/trials.json`` atomically, so a rerun with the same policies and run dir
    resumes at the next trial. When every trial is done, ``results.json``, ``report.md`` and ``success.png``
    are written as a compare run's (rate, Wilson interval, per-variation outcomes, paired McNemar tests),
    so ``recipes.report`` pools them.

    Args:
        env: the robot's env (checked against every policy first: :func:`mvp_tr.deploy.policies.check_env`).
        policies: :class:`mvp_tr.deploy.policies.DeployedPolicy` s (their actors loaded or loaded here).
        run_dir: where ``trials.json``, ``preview.png`` and the results go.
        ask: ``prompt -> answer``, the operator's input (``input`` in the recipe; a script in tests).
        robot: ``"xarm7"`` or ``"allegro"``.
        variations: how many of the split's variations (default all: 16 test, 9 val).
        poll_key, verbose, max_steps: as :func:`run_episode`; ``preview``: keep ``run_dir/preview.png``.

    Returns:
        The results dict, or None when the operator stopped before the last trial.

    Raises:
        UserError: a policy that does not fit the env, policies of different tasks, a bad ``variations``, or a
            ``trials.json`` of another evaluation in ``run_dir``.
    """
    from mvp_tr.deploy.policies import check_env, load_actor
    from mvp_tr.reports.run import plot_success, write_report
    from mvp_tr.results.document import write_results

    if not policies:
        raise UserError("no policies to evaluate: give policy=<run dir> or a list of them")
    if len({p.task for p in policies}) > 1:
        raise UserError(f"the policies were trained on different tasks {sorted({str(p.task) for p in policies})}: "
                        "evaluate each task apart")
    for p in policies:
        check_env(p, env, robot)
    n_split = keys.num_variations(split)
    n = n_split if variations is None else variations
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= n_split:
        raise UserError(f"variations must be an integer in [1, {n_split}] for the {split} split, got {variations!r}")
    for p in policies:
        if p.actor is None:
            load_actor(p)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    protocol = {"task": policies[0].task, "robot": robot, "split": split, "variations": n,
                "models": [[p.alias, policy_sha256(p.path)] for p in policies]}
    record = run_dir / "trials.json"
    progress = _progress(record, protocol)
    done = {(t["variation"], t["model"]) for t in progress["trials"]}
    if done:
        echo(f"[evaluate] resuming {record}: {len(done)} of {n * len(policies)} trials done")
    setups = variation_setup(policies[0].task, n, split, env=env)
    view = Preview(run_dir / "preview.png") if preview else None
    ask = _until_end_of_input(ask, record, progress, n * len(policies))
    try:
        for k in range(n):
            todo = [p for p in policies if (k, p.alias) not in done]
            if todo:
                echo(f"\n== variation {k + 1}/{n} ({split} {k}): {setups[k]}")
            for p in todo:
                label = f"[variation {k} · {p.alias}]"
                while True:
                    if ask(f"{label} set the scene ({setups[k]}), Enter to start, q to stop: ").strip().lower() == "q":
                        echo(f"[evaluate] stopped; {len(progress['trials'])} trials kept in {record}: run the same "
                             "command with this run dir to resume")
                        return None
                    env.set_variation(k, split)
                    ep = run_episode(env, p.actor, max_steps=max_steps, echo=echo, verbose=verbose, preview=view,
                                     poll_key=poll_key)
                    echo(f"{label} {ep.steps} steps, stopped: {ep.stopped}, guards: {ep.guard_counts() or 'none'}")
                    answer = _ask_outcome(ask, label)
                    _clear_latch(getattr(env, "core", env), ep.stopped, ask, echo, label)
                    trial = {"variation": k, "model": p.alias, "steps": ep.steps, "stopped": ep.stopped,
                             "guards": ep.guard_counts(), "periods": ep.periods, "time": time.time()}
                    if answer == "r":
                        reason = ask(f"{label} why is this trial void? ").strip() or "no reason given"
                        log.warning("%s trial voided: %s", label, reason)
                        progress["voided"].append({**trial, "reason": reason})
                        atomic_write_text(json.dumps(progress, indent=1), record)
                        continue
                    progress["trials"].append({**trial, "success": answer == "y"})
                    atomic_write_text(json.dumps(progress, indent=1), record)
                    break
    finally:
        env.set_variation(None)
        if view is not None:
            view.close()
    results = _results(policies, progress, n, robot=robot, split=split, dry_run=dry_run)
    write_results(results, run_dir)
    write_report(results, run_dir)
    plot_success(results, run_dir)
    return results
