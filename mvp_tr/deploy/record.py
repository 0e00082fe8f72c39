"""Teleoperated demonstrations: record them, review them, replay them, prune them.

:func:`record_demos` runs one teleoperation device (:mod:`tasks.real.teleop`) on one env with the
task keys -- the real xArm7 or Allegro, their dry-run fakes, or a simulated task -- at the env's
control rate (a real core paces its own steps with its :class:`~tasks.real.loop.RateLoop`; a
simulated one is paced here, so the operator sees real time). The device starts and stops
episodes; each kept one is published by :class:`~mvp_tr.data.EpisodeWriter` with ``fsync=True``
(a recorder killed mid-episode leaves only the complete episodes before it), with

- the **rate actually achieved**: every step's ``"timestamp"`` (float64 s since the episode's
  first frame, when each observation arrived) is stored, ``meta.json`` keeps the nominal ``fps``
  (1 / control_dt), each episode's measured rate (its steps' mean period; the reset -> first step
  handoff excluded) in ``episode_fps`` and their median as ``fps_measured``. An episode more than
  ``fps_tolerance`` (10 %) off the nominal rate is refused (its frames would be labelled with the
  wrong times, LeRobot #2786) unless ``force_fps=True`` (``fps_forced`` then lists it);
- a **contact sheet** per episode, ``<root>/review/episode_XXXXXX.png`` (:func:`contact_sheet`).

:func:`replay` sends a recorded episode's actions back through an env (on the robot, to judge a
demo); :func:`delete_episode` removes one from the dataset, keeping ``meta.json`` true.
Episodes are named by their on-disk index (``EpisodeDataset.episode_ids``) throughout.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import step_mdp
from tqdm.auto import tqdm

from mvp_tr.core import keys as K
from mvp_tr.core.errors import UserError
from mvp_tr.core.paths import cache_dir
from mvp_tr.data import EpisodeDataset, EpisodeWriter
from mvp_tr.deploy.loop import KeyListener, stop_robot

__all__ = ["record_demos", "contact_sheet", "replay", "Replay", "delete_episode", "teleop_dir", "sheet_path",
           "TIMESTAMP", "REVIEW", "DELETED"]

log = logging.getLogger(__name__)

TIMESTAMP = "timestamp"  # float64 [T]: s since the episode's first frame, when each root observation arrived
REVIEW = "review"        # <root>/review/episode_XXXXXX.png: the contact sheets
DELETED = "deleted"      # <root>/deleted/episode_XXXXXX-<time>: episodes the operator deleted (recoverable)


def teleop_dir(task: str, robot: str, data_root: str | os.PathLike | None = None, date: str | None = None) -> Path:
    """Default dataset folder of a teleoperation session: ``<data_root>/teleop/<task>-<robot>-<YYYYMMDD>``.

    Example:
        >>> teleop_dir("reach_block", "xarm7", "/data", date="20260101").as_posix()
        '/data/teleop/reach_block-xarm7-20260101'
    """
    parent = Path(data_root).expanduser() / "teleop" if data_root is not None else cache_dir("teleop")
    return parent / f"{task}-{robot}-{date or time.strftime('%Y%m%d')}"


def sheet_path(root: str | os.PathLike, index: int) -> Path:
    """Where the contact sheet of episode ``index`` goes: ``<root>/review/episode_XXXXXX.png``."""
    return Path(root) / REVIEW / f"episode_{index:06d}.png"


def _control_dt(core) -> float:
    dt = getattr(getattr(core, "config", None), "control_dt", None)
    if not (isinstance(dt, (int, float)) and dt > 0):
        raise UserError(f"{type(core).__name__} has no config.control_dt; record_demos needs the env's control period")
    return float(dt)


@dataclass
class _Take:
    """One recorded episode before it is written."""

    rollout: TensorDictBase | None   # [T], None when nothing was stepped
    outcome: str                     # "toggle" (stopped), "done", "max_steps", "fault", "discard", "quit", "estop"
    fps: float


def _take(env, teleop, max_steps: int, pace, listener=None) -> _Take:
    """Run one episode from a reset until the device stops it, the env is done, ``max_steps``, or the operator's
    e-stop key (``listener``: a :class:`~mvp_tr.deploy.loop.KeyListener` that has already stopped the robot)."""
    core = env.core
    try:
        td = env.reset()
    except Exception:
        if listener is None or listener.stopped is None:
            raise
        log.warning("the reset ended by the operator's e-stop", exc_info=True)
        return _Take(None, "estop", float("nan"))
    pace(restart=True)
    state = td.get(K.STATE).cpu().numpy()
    stamps, steps, outcome = [time.monotonic()], [], "max_steps"
    teleop.begin(core, state)
    try:
        while len(steps) < max_steps:
            if listener is not None and listener.stopped is not None:
                outcome = "estop"
                break
            command = teleop.device.read()
            if command.event in ("toggle", "discard", "quit"):
                outcome = command.event
                break
            td.set(K.ACTION, torch.from_numpy(teleop.action(command, core, state)))
            td = env.step(td)
            pace()
            stamps.append(time.monotonic())
            next_state = td.get(K.next_key(K.STATE)).cpu().numpy()
            td.set(K.ACTION, torch.from_numpy(teleop.recorded(core, state, next_state)))  # what was actually sent
            steps.append(td.clone())
            if listener is not None and listener.stopped is not None:  # pressed during this step: not kept
                outcome = "estop"
                break
            if bool(td.get(K.NEXT_DONE).any()):   # success, the step limit, or a real core's fault
                failed = bool(td.get((K.NEXT, K.TERMINATED)).any()) and not bool(td.get(K.NEXT_SUCCESS).any())
                outcome = "fault" if failed else "done"
                break
            td, state = step_mdp(td), next_state
    finally:
        teleop.end(core)
    if not steps:
        return _Take(None, outcome, float("nan"))
    rollout = torch.stack(steps)                                              # [T]
    t = torch.tensor(stamps, dtype=torch.float64)                             # [T + 1]
    rollout.set(TIMESTAMP, t[:-1] - t[0])
    # the rate of the steps; the reset -> first step handoff is the core's reset, not its loop
    steady = t[1:] if len(steps) > 1 else t
    return _Take(rollout, outcome, (len(steady) - 1) / float(steady[-1] - steady[0]))


def record_demos(env, teleop, root: str | os.PathLike, episodes: int, *, max_steps: int | None = None,
                 meta: dict | None = None, force_fps: bool = False, fps_tolerance: float = 0.10,
                 sheets: bool = True, idle_timeout_s: float | None = None, progress: bool = True,
                 estop_keys=None) -> EpisodeDataset:
    """Record teleoperated episodes into ``root`` until it holds ``episodes`` more of them.

    The device (``teleop.device``) is read once per control period. Idle, ``"toggle"`` starts an
    episode (``env.reset()``); recording, ``"toggle"`` stops and keeps it, ``"discard"`` drops it,
    ``"quit"`` drops it and ends the session; an episode that ends itself is kept (success, the step
    limit) or dropped (terminated without success: a real core's fault, its guards logged). Ctrl-C
    ends the session the same way; the dataset stays complete and loadable.

    Args:
        env: a torchrl env with ``env.core`` (``tasks.real.xarm.make_xarm_env``, ``make_allegro_env``,
            ``tasks.make_env``).
        teleop: a :class:`tasks.real.teleop.Teleop` for that core (``make_teleop(env.core, device)``).
        root: dataset folder (created, or appended to: its ``fps``, cameras and schema must match).
        episodes: how many episodes to add (> 0).
        max_steps: per-episode step limit; default ``env.max_steps``.
        meta: extra dataset metadata (``task``, ``robot``, ``device`` ...).
        force_fps: keep an episode whose rate is off by more than ``fps_tolerance``.
        fps_tolerance: allowed relative deviation of the achieved rate from 1 / control_dt.
        sheets: write a contact sheet per kept episode.
        idle_timeout_s: end the session when no episode starts for this long (None: wait).
        progress: tqdm bar.
        estop_keys: the operator's e-stop keys, ``() -> str | None`` or a context manager giving one
            (:class:`mvp_tr.deploy.loop.TerminalKeys`), read for the whole session by a
            :class:`~mvp_tr.deploy.loop.KeyListener` thread: ``q`` or Esc calls the robot's ``stop()`` the moment it
            is read (not at the next step), the episode being recorded is dropped and the session ends (the e-stop
            latches: check the robot, then record again). Not the terminal a ``keyboard`` device reads. None: none
            (the robot's e-stop button is the primary stop in any case).

    Returns:
        the :class:`~mvp_tr.data.EpisodeDataset` of ``root``.

    Raises:
        UserError: an episode ran off the control rate (the episodes before it are kept).

    Example:
        >>> import tempfile
        >>> from tasks import make_env
        >>> from tasks.real.teleop import make_teleop
        >>> from tasks.real.fakes import dry_run_device
        >>> env = make_env("reach_block", image_size=32, max_steps=20)
        >>> teleop = make_teleop(env.core, dry_run_device("keyboard", episodes=1, steps=3))
        >>> ds = record_demos(env, teleop, tempfile.mkdtemp(), 1, progress=False, fps_tolerance=0.5)  # a busy CI box
        >>> len(ds), ds.lengths, ds.meta["fps"]
        (1, [3], 5)
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes <= 0:
        raise UserError(f"episodes must be a positive number, got {episodes!r}: pass e.g. episodes=20")
    if not 0 < fps_tolerance < 1:
        raise UserError(f"fps_tolerance={fps_tolerance!r} must be a fraction in (0, 1), e.g. 0.1 for 10 %")
    core, root = env.core, Path(root)
    dt = _control_dt(core)
    max_steps = int(max_steps or env.max_steps)
    nominal = round(1.0 / dt, 6)
    pace = _Pacer(None if getattr(core, "loop", None) is not None else dt)   # a real core paces its own steps
    cams = sorted(getattr(core.config, "cameras", ()) or ())  # checked against a dataset already there, up front
    meta = {"fps": nominal if nominal != int(nominal) else int(nominal), "source": "teleoperation",
            **({"cameras": cams, "image_size": core.config.image_size} if cams else {}), **(meta or {})}
    try:
        writer = EpisodeWriter(root, meta=meta, fsync=True)
    except ValueError as err:  # another dataset in that folder (other cameras, size, task, fps)
        raise UserError(f"{err} (out=<another folder>)") from None
    device, kept = teleop.device, 0
    keys_ctx = estop_keys if hasattr(estop_keys, "__enter__") else contextlib.nullcontext(estop_keys)
    device.start()
    try:
        with writer, keys_ctx as poll, \
                (KeyListener(poll, lambda: stop_robot(env)) if poll is not None else contextlib.nullcontext()) as listener, \
                tqdm(total=episodes, disable=not progress, unit="ep", desc=f"record {root.name}") as bar:
            idle = _Pacer(dt)
            idle_since = time.monotonic()
            while kept < episodes:
                if listener is not None and listener.stopped is not None:
                    log.error("e-stop: the robot is stopped and latched; the session ends (%d kept): check the robot "
                              "and its surroundings, then record again", kept)
                    break
                event = device.read().event
                if event == "quit":
                    break
                if event != "toggle":
                    if idle_timeout_s is not None and time.monotonic() - idle_since > idle_timeout_s:
                        log.warning("no episode started for %.0f s: ending the session", idle_timeout_s)
                        break
                    idle()
                    continue
                log.info("episode started (toggle again to stop and keep it, discard to drop it)")
                take = _take(env, teleop, max_steps, pace, listener)
                idle_since = time.monotonic()
                idle(restart=True)
                if take.rollout is None or take.outcome in ("discard", "quit", "fault", "estop"):
                    why = {"discard": "discarded", "quit": "dropped on quit", "estop": "dropped: e-stop",
                           "fault": "dropped: the robot faulted "
                           f"({', '.join(getattr(core, 'guards', []) or ['see the log'])})"}.get(take.outcome, "empty")
                    log.log(logging.WARNING if take.outcome in ("fault", "estop") else logging.INFO, "episode %s (%d steps)",
                            why, 0 if take.rollout is None else take.rollout.shape[0])
                    if take.outcome == "quit":
                        break
                    continue
                forced = _check_rate(take.fps, nominal, fps_tolerance, force_fps)
                index = writer.add(take.rollout)
                rates = {**writer.meta.get("episode_fps", {}), str(index): round(take.fps, 4)}
                extra = {"fps_forced": sorted({*writer.meta.get("fps_forced", []), index})} if forced else {}
                writer.update_meta(episode_fps=rates, fps_measured=_median(rates), **extra)
                sheet = contact_sheet(take.rollout, sheet_path(root, index), fps=take.fps,
                                      title=f"{root.name} episode {index}") if sheets else None
                kept += 1
                bar.update(1)
                log.info("episode %d kept: %d steps (%s), %.2f Hz%s", index, take.rollout.shape[0], take.outcome,
                         take.fps, f", review {sheet}" if sheet else "")
    except KeyboardInterrupt:
        log.warning("interrupted: the episode being recorded is dropped; %d kept this session", kept)
    finally:
        device.close()
        if hasattr(core, "hold"):
            core.hold()
    return EpisodeDataset(root, verify=False)


class _Pacer:
    """Waits out the control period ``dt`` (a core that does not pace itself: a simulated task); None: no wait."""

    def __init__(self, dt: float | None):
        from tasks.real.loop import RateLoop

        self.loop = None if dt is None else RateLoop(dt)

    def __call__(self, restart: bool = False) -> None:
        if self.loop is not None:
            if restart:
                self.loop.restart()
            self.loop.wait()


def _median(rates: dict) -> float | None:
    return round(float(np.median(list(rates.values()))), 4) if rates else None


def _check_rate(fps: float, nominal: float, tolerance: float, force: bool) -> bool:
    """Warn when the achieved rate is off, refuse past ``tolerance``; True when kept only by ``force``."""
    off = abs(fps - nominal) / nominal
    if off <= tolerance:
        if off > tolerance / 5:
            log.warning("the episode ran at %.2f Hz, %.1f%% off the %g Hz control rate (stored in meta episode_fps)",
                        fps, 100 * off, nominal)
        return False
    line = (f"the episode ran at {fps:.2f} Hz, {off:.0%} off the {nominal:g} Hz control rate (tolerance "
            f"{tolerance:.0%})")
    if not force:
        raise UserError(f"{line}: its frames would carry the wrong times, so it is not written; free the CPU (or "
                        "the USB bus) and record again, or pass force_fps=true to keep it with its measured rate")
    log.warning("%s: kept because force_fps is set (meta episode_fps has its measured rate)", line)
    return True


# ----------------------------------------------------------------------------- review
def contact_sheet(episode: TensorDictBase, path: str | os.PathLike, *, frames: int = 12, columns: int = 4,
                  camera: str | None = None, fps: float | None = None, title: str = "") -> Path:
    """A PNG to judge one episode at a glance: ~``frames`` evenly spaced camera frames labelled with
    their step, above the joint and gripper traces with those steps marked.

    Args:
        episode: a TED episode ``[T]`` (a rollout, or ``EpisodeDataset.episode(i)``).
        path: the PNG to write (atomically; parent folders created).
        frames, columns: how many frames, in how many columns.
        camera: which camera (default: the first of the episode; none: traces only).
        fps, title: for the heading.

    Example:
        >>> import tempfile
        >>> from mvp_tr.testing import FakeReachEnv, fake_expert
        >>> env = FakeReachEnv(image_size=16)
        >>> td = env.rollout(8, fake_expert(env), break_when_any_done=True)
        >>> contact_sheet(td, tempfile.mkdtemp() + "/ep.png").read_bytes()[:4]
        b'\\x89PNG'
    """
    from matplotlib.figure import Figure

    path = Path(path)
    T = episode.shape[0]
    cams = sorted(k[-1] for k in episode.keys(True, True) if isinstance(k, tuple) and k[:2] == K.image_key()[:2])
    camera = camera or (cams[0] if cams else None)
    state = torch.cat([episode.get(K.STATE), episode.get(K.next_key(K.STATE))[-1:]]).float().numpy()   # [T+1, S]
    picks = np.unique(np.linspace(0, T, min(frames, T + 1)).round().astype(int)) if camera else np.array([], int)
    rows = -(-len(picks) // columns)
    fig = Figure(figsize=(2.2 * columns, 2.2 * rows + 2.6), dpi=90)
    grid = fig.add_gridspec(rows + 1, columns, height_ratios=[2.2] * rows + [2.6])
    if camera:
        key = K.image_key(camera)
        images = torch.cat([episode.get(key), episode.get(K.next_key(key))[-1:]])           # [T+1, H, W, 3]
        for n, step in enumerate(picks):
            ax = fig.add_subplot(grid[n // columns, n % columns])
            ax.imshow(images[step].numpy())
            ax.set_title(f"step {step}", fontsize=8)
            ax.axis("off")
    ax = fig.add_subplot(grid[rows, :])
    arm = state[:, :7] if state.shape[1] == 8 else state
    ax.plot(arm, linewidth=0.9)
    ax.legend([f"J{j + 1}" for j in range(arm.shape[1])], ncol=min(arm.shape[1], 8), fontsize=6, loc="upper left",
              frameon=False)
    ax.set_xlabel("step")
    ax.set_ylabel("joints (rad)")
    for step in picks:
        ax.axvline(step, color="0.8", linewidth=0.6, zorder=0)
    if state.shape[1] == 8:  # the xArm's gripper, 0 open .. 1 closed, on its own axis
        grip = ax.twinx()
        grip.plot(state[:, 7], color="black", linewidth=2.0, label="gripper")
        grip.set_ylim(-0.05, 1.05)
        grip.set_ylabel("gripper")
    head = f"{title}: {T} steps" + (f", {fps:.2f} Hz" if fps else "") + (f", camera {camera}" if camera else "")
    fig.suptitle(head, fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    fig.savefig(tmp, format="png")
    os.replace(tmp, path)
    return path


@dataclass
class Replay:
    """A replayed episode: the ``rollout`` ``[T]``, the largest joint error to the recorded states at
    the start (``start_error``) and over the episode (``max_error``, rad)."""

    rollout: TensorDictBase
    start_error: float
    max_error: float


def _position(dataset: EpisodeDataset, index: int) -> int:
    if index not in dataset.episode_ids:
        raise UserError(f"{dataset.root} holds no episode {index!r}; its episodes are {dataset.episode_ids}")
    return dataset.episode_ids.index(index)


def replay(dataset: EpisodeDataset, episode: int, env, *, tolerance: float = 0.05) -> Replay:
    """Send recorded episode ``episode``'s actions back through ``env`` from a reset (on the robot: to judge it).

    The actions are deltas, so a replay from another start traces another path: the reset state must
    be within ``tolerance`` rad of the recorded first state, else nothing moves.

    Args:
        dataset: the recorded dataset.
        episode: on-disk index of the episode.
        env: the env to replay on (a real core paces itself at 5 Hz).
        tolerance: allowed start difference (rad, any joint).

    Raises:
        UserError: no such episode, or the reset state is too far from the recorded start.
    """
    ep = dataset.episode(_position(dataset, episode))
    actions, recorded = ep.get(K.ACTION), ep.get(K.next_key(K.STATE)).float()       # [T, A], [T, S]
    td = env.reset()
    start_error = float((td.get(K.STATE).float() - ep.get(K.STATE)[0].float()).abs().max())
    if start_error > tolerance:
        raise UserError(f"the robot starts {start_error:.3f} rad from episode {episode}'s first state (tolerance "
                        f"{tolerance}); its deltas would trace another path: reset to the recorded start or raise "
                        "tolerance")
    step = iter(actions)
    policy = TensorDictModule(lambda: next(step).clone(), in_keys=[], out_keys=[K.ACTION])   # the recorded actions
    rollout = env.rollout(len(actions), policy, tensordict=td, auto_reset=False, break_when_any_done=True)
    error = (rollout.get(K.next_key(K.STATE)).float() - recorded[:rollout.shape[0]]).abs()
    return Replay(rollout, start_error, float(error.max()) if error.numel() else 0.0)


def delete_episode(root: str | os.PathLike, episode: int) -> Path:
    """Remove episode ``episode`` (on-disk index) from the dataset at ``root``; returns where it went.

    Under the dataset's writer lock (so never beside a running recorder) the episode folder is moved
    by one ``os.rename`` into ``<root>/deleted/`` (recoverable until that folder is removed), with
    its contact sheet, and ``meta.json`` is rewritten from the episodes left. The next recording
    fills the freed index.

    Raises:
        UserError: no such episode; RuntimeError: a recorder holds the dataset.
    """
    root = Path(root)
    _position(EpisodeDataset(root, verify=False), episode)
    name = f"episode_{episode:06d}"
    dest = root / DELETED / f"{name}-{time.strftime('%Y%m%dT%H%M%S')}"
    with EpisodeWriter(root) as writer:
        dest.parent.mkdir(exist_ok=True)
        os.rename(root / name, dest)
        if sheet_path(root, episode).exists():
            os.rename(sheet_path(root, episode), dest / "contact_sheet.png")
        rates = {k: v for k, v in writer.meta.get("episode_fps", {}).items() if k != str(episode)}
        writer.update_meta(episode_fps=rates, fps_measured=_median(rates),
                           fps_forced=[i for i in writer.meta.get("fps_forced", []) if i != episode])
    log.info("deleted episode %d of %s (moved to %s)", episode, root, dest)
    return dest
