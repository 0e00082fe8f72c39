"""Trained policies for a robot: found, checked and loaded as actors.

A policy comes from a compare run dir (``policies/<alias>/`` + ``results.json``) or a bare policy folder
(``model.safetensors`` + ``config.json``; an old single-file ``policy.pt`` is read for one release). Its
frozen encoder is rebuilt from the policy's meta (registry name + weights id: a
random init from its seed, or the file whose sha256 is that id) and composed with the controller into
one actor, ``TensorDict(image, state) -> action``. Before anything moves, every policy is checked
against the robot: its embodiment (the recorded task's, an xArm policy on the Allegro and vice
versa), state / action sizes, camera and image size; each mismatch is one :class:`UserError` line.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict.nn import TensorDictSequential

from mvp_tr.core import keys
from mvp_tr.core.checkpoint import CheckpointError, sha256_file
from mvp_tr.core.errors import UserError
from tasks.real.base import make_robot_env, robot_spec

__all__ = ['DeployedPolicy', 'find_policies', 'check_policy', 'check_env', 'load_actor', 'prepare_deployment']


log = logging.getLogger(__name__)


@dataclass
class DeployedPolicy:
    """A policy checkpoint and what it was trained for (read without building anything).

    Attributes:
        alias: the model's name in reports (the compare alias, or the file's folder name).
        path: the policy's folder (an old ``policy.pt`` file: that file).
        task, robot, camera, image_size: what it was trained on (robot = the task's embodiment).
        state_dim, action_dim: the controller's input / output sizes.
        encoder, weights_id: its encoder's registry name and weights (``random-seed<N>`` or a sha256).
        info: the run's ``results.json`` entry of this model (``{}`` for a bare policy).
        run: the run's ``results.json`` without its ``encoders`` (``{}`` for a bare policy).
        actor: the composed encoder + controller once :func:`load_actor` has run.
    """

    alias: str
    path: Path
    task: str | None
    robot: str | None
    camera: str
    image_size: int | None
    state_dim: int
    action_dim: int
    encoder: str
    weights_id: str
    end_to_end: bool
    feature: str | None = None  # the encoder's feature mode at training (cls, mean, grid ...); None: the entry's default
    feature_dim: int | None = None  # the feature size its controller reads
    info: dict = field(default_factory=dict)
    run: dict = field(default_factory=dict)
    actor: torch.nn.Module | None = None

    def describe(self) -> str:
        return f"policy {self.alias} ({self.path})"


def _read_spec(path: Path, alias: str, info: Mapping, run: Mapping) -> DeployedPolicy:
    from mvp_tr.bc.saved import policy_path, read_policy_config

    path = policy_path(path)
    ck = read_policy_config(path)
    meta, ctrl = dict(ck.get("meta") or {}), ck["controller"]
    task = meta.get("task") or run.get("task")
    robot = meta.get("robot")
    if robot is None and task is not None:
        import tasks

        try:
            robot = tasks.task_class(task).embodiment
        except ValueError:  # a task this install does not have: the sizes are still checked
            robot = None
    if "encoder" not in meta or "weights_id" not in meta:
        raise UserError(f"{path} records no encoder (meta 'encoder', 'weights_id'): it was not saved by recipes.compare; "
                        "save it with save_policy(..., encoder=enc.name, weights_id=enc.weights_id)")
    size = meta.get("image_size") or run.get("image_size")
    return DeployedPolicy(alias=alias, path=path, task=task, robot=robot, camera=ck.get("camera") or run.get("camera"),
                          image_size=None if size is None else int(size), state_dim=int(ctrl["state_dim"]),
                          action_dim=int(ctrl["action_dim"]), encoder=str(meta["encoder"]),
                          weights_id=str(meta["weights_id"]), end_to_end=bool(ck.get("end_to_end")),
                          feature=meta.get("feature"), feature_dim=ctrl.get("feature_dim"), info=dict(info),
                          run={k: v for k, v in run.items() if k != "encoders"})


def _run_results(run_dir: Path) -> dict:
    """A compare run dir's ``results.json``, checked (:func:`mvp_tr.results.document.read_results`); ``{}`` when it has none."""
    from mvp_tr.results.document import read_results

    path = run_dir / "results.json"
    return read_results(path) if path.exists() else {}


def _unlisted(run_dir: Path, alias: str, run: Mapping) -> UserError:
    return UserError(f"{run_dir / 'policies' / alias} is not a model of {run_dir / 'results.json'} (it lists "
                     f"{list(run['encoders'])}): a leftover of another run in that folder, not what these results "
                     "evaluated; deploy one of those, or retrain it (recipes.compare with overwrite=true there)")


def _is_policy(path: Path) -> bool:
    """Whether ``path`` names a policy (:func:`mvp_tr.bc.saved.policy_path`'s rule)."""
    from mvp_tr.bc.saved import policy_path

    try:
        policy_path(path)
    except CheckpointError:
        return False
    return True


def find_policies(sources: str | os.PathLike | Sequence, *, aliases: Sequence[str] | None = None) -> list[DeployedPolicy]:
    """Every policy of the given compare run dirs and policy folders, in the runs' model order.

    Args:
        sources: a run dir (``policies/<alias>/`` + ``results.json``), a policy folder (or an old ``policy.pt``), or
            a list of them.
            A run dir with a ``results.json`` gives the models it lists only (read by
            :func:`mvp_tr.results.document.read_results`); one without (an unfinished run) every policy it holds.
        aliases: keep only these models (in this order); an alias found in two runs is ``alias@<run dir name>``.

    Raises:
        UserError: a path that is neither, a run dir without policies, an unknown alias, a policy its run's
            ``results.json`` does not list, a damaged ``results.json``.

    Example:
        >>> [p.alias for p in find_policies("outputs/compare/reach_block/run")]  # doctest: +SKIP
        ['mae_sim', 'scratch_convnet']
    """
    sources = [sources] if isinstance(sources, (str, os.PathLike)) else list(sources or [])
    if not sources:
        raise UserError("policy= is empty: give a compare run dir or a policy folder")
    found: list[DeployedPolicy] = []
    for src in map(lambda s: Path(s).expanduser(), sources):
        if _is_policy(src):  # one policy: its folder (or a file in it), or an old policy.pt
            folder = src if src.is_dir() else src.parent
            run_dir = folder.parent.parent if folder.parent.name == "policies" else None  # <run>/policies/<alias>/
            run = _run_results(run_dir) if run_dir is not None else {}
            if run and folder.name not in run["encoders"]:
                raise _unlisted(run_dir, folder.name, run)
            found.append(_read_spec(src, folder.name, run.get("encoders", {}).get(folder.name, {}), run))
        elif (src / "policies").is_dir():
            run = _run_results(src)
            stored = sorted(p.name for p in (src / "policies").iterdir() if _is_policy(p))
            if run:  # a finished run: its models only; another policy there is a leftover of another run
                names = [a for a in run["encoders"] if a in stored]
                unlisted = [a for a in stored if a not in run["encoders"] and a in (aliases or ())]
                if unlisted:
                    raise _unlisted(src, unlisted[0], run)
            else:  # an unfinished run (no results.json yet): every policy it saved
                names = stored
            if not names:
                of = " of the models its results.json lists" if run else ""
                raise UserError(f"{src}/policies holds no <alias>/ policy{of}: train with python -m recipes.compare "
                                "first")
            for a in names:
                found.append(_read_spec(src / "policies" / a, a, run.get("encoders", {}).get(a, {}), run))
        else:
            raise UserError(f"policy={src} is neither a policy (a folder with config.json + model.safetensors) nor a "
                            "compare run dir (policies/<alias>/)")
    counts = {p.alias: sum(q.alias == p.alias for q in found) for p in found}
    for p in found:
        if counts[p.alias] > 1:
            folder = p.path.parent if p.path.suffix == ".pt" else p.path
            p.alias = f"{p.alias}@{folder.parent.parent.name}"
    if aliases:
        by = {p.alias: p for p in found}
        unknown = [a for a in aliases if a not in by]
        if unknown:
            raise UserError(f"no policy named {unknown} in {[str(s) for s in sources]}; there are {list(by)}")
        found = [by[a] for a in aliases]
    # the privileged-state bound reads the simulator's object poses, which no robot has
    from mvp_tr.core.keys import ORACLE

    oracle = [p.alias for p in found if p.encoder == ORACLE]
    if oracle and aliases:
        raise UserError(f"{oracle} read the simulator's privileged state ({ORACLE}: object poses), which a robot "
                        "does not have: deploy a model that sees the camera")
    found = [p for p in found if p.encoder != ORACLE]
    if not found:
        raise UserError(f"{[str(s) for s in sources]} hold only {ORACLE} policies, which read the simulator's "
                        "privileged state: train a visual model to deploy")
    return found


def check_policy(p: DeployedPolicy, *, robot: str, cameras: Sequence[str] | None = None, image_size: int | None = None,
                 state_dim: int | None = None, action_dim: int | None = None, task: str | None = None) -> None:
    """Refuse a policy trained for another robot, camera, image size or state / action size (one line each).

    Raises:
        UserError: the first mismatch, naming the policy, what it was trained for and the fix.

    Example:
        >>> check_policy(policy, robot="allegro")  # doctest: +SKIP
        UserError: policy mae (run/policies/mae) was trained for the xarm7 (task reach_block), not ...
    """
    what = p.describe()
    robot_spec(robot)  # an unknown robot: one line naming the registered ones
    if p.robot is not None and p.robot != robot:
        raise UserError(f"{what} was trained for the {p.robot} (task {p.task}), not the {robot}: deploy it with "
                        f"robot={p.robot}, or train a policy on one of the {robot}'s tasks")
    if task is not None and p.task is not None and p.task != task:
        raise UserError(f"{what} was trained on task {p.task}, not {task}: deploy each task's policies apart")
    for name, have, want in (("state", p.state_dim, state_dim), ("action", p.action_dim, action_dim)):
        if want is not None and have != want:
            raise UserError(f"{what} has a {have}-d {name} but the {robot} has {want}: it was trained for another robot")
    if cameras is not None and p.camera not in cameras:
        raise UserError(f"{what} was trained on the {p.camera!r} camera; this robot's env has {list(cameras)}: "
                        f"set cameras=[{p.camera}] (and mount that camera), or deploy a policy of one of those")
    if image_size is not None and p.image_size is not None and int(image_size) != p.image_size:
        raise UserError(f"{what} was trained on {p.image_size} px images, the env gives {image_size} px: set "
                        f"image_size={p.image_size} (or image_size=null: the policy's)")


def check_env(p: DeployedPolicy, env, robot: str) -> None:
    """:func:`check_policy` against a built env's specs (cameras, image size, state / action size), before its reset."""
    spec = env.observation_spec
    images = spec.get((keys.OBSERVATION, "image"), None)
    cameras = list(images.keys()) if images is not None else []
    size = int(images[p.camera].shape[-2]) if p.camera in cameras else None  # [H, W, 3]
    check_policy(p, robot=robot, cameras=cameras, image_size=size, state_dim=int(spec[keys.STATE].shape[-1]),
                 action_dim=int(env.action_spec.shape[-1]), task=getattr(env, "task_name", None))


def _weights_file(p: DeployedPolicy, cfg) -> str:
    """``"published"`` or the weights file whose sha256 is the policy's ``weights_id``; else UserError naming where
    it was looked for."""
    from encoders.weights import published_cache_path

    published = str(published_cache_path(cfg)) if cfg.has_published else None
    candidates = [p.info.get("weights_file"), published]
    if cfg.family == "mae":  # the project's own MAE, where the pipeline builds and caches it
        from mvp_tr.mae.sim import mae_sim_info

        candidates.append(mae_sim_info()["file"])
    for c in filter(None, candidates):
        path = Path(c).expanduser()
        for f in (path.with_suffix(".safetensors"), path):  # the file read is the .safetensors twin where there is one
            if f.exists() and sha256_file(f) == p.weights_id:
                return "published" if str(path) == published else str(path)
    looked = ", ".join(str(c) for c in filter(None, candidates)) or "nowhere (no weights_file recorded)"
    raise UserError(f"the encoder weights of {p.describe()} ({p.encoder}, sha256 {p.weights_id[:12]}…) are not on this "
                    f"machine (looked at {looked}): copy that file from the training machine to one of those paths")


def load_actor(p: DeployedPolicy, *, device="cpu") -> torch.nn.Module:
    """Rebuild the policy's encoder and compose encoder + controller into one actor (also stored as ``p.actor``).

    The actor maps a TensorDict holding ``("observation","image",camera)`` uint8 ``[..., H, W, 3]`` and
    ``("observation","state")`` to ``"action"`` ``[..., action_dim]``, in eval mode.

    Raises:
        UserError / CheckpointError: the encoder's weights are not available, or another file has its name.

    Example:
        >>> actor = load_actor(find_policies("run")[0])  # doctest: +SKIP
        >>> actor(env.reset())["action"].shape  # doctest: +SKIP
        torch.Size([8])
    """
    from encoders import create_encoder, get_cfg

    from mvp_tr.bc.saved import load_policy

    try:
        cfg = get_cfg(p.encoder)
    except ValueError as e:
        raise UserError(f"{p.describe()}: {e}") from None
    if p.feature is not None and p.feature not in cfg.feature_dims:
        raise UserError(f"{p.describe()}: was trained on {p.encoder}'s feature {p.feature!r}, which this install's "
                        f"{p.encoder} does not have (it has {sorted(cfg.feature_dims)})")
    if p.weights_id.startswith("random-seed"):
        encoder = create_encoder(p.encoder, weights="random", seed=int(p.weights_id.removeprefix("random-seed")),
                                 feature=p.feature, device=device)
    else:
        encoder = create_encoder(p.encoder, weights=_weights_file(p, cfg), feature=p.feature, device=device)
    if not p.end_to_end and p.feature_dim is not None and encoder.embed_dim != p.feature_dim:  # an unrecorded mode
        raise UserError(f"{p.describe()}: its controller reads {p.feature_dim} feature values, {p.encoder}'s "
                        f"{encoder.feature!r} feature has {encoder.embed_dim}; it was trained on another feature mode")
    policy = load_policy(p.path, encoder=encoder).to(device)
    if not p.end_to_end:  # frozen: the encoder writes the feature the controller reads
        from encoders import EncoderModule

        enc = EncoderModule(encoder, in_keys=[keys.image_key(p.camera)], out_keys=[keys.feature_key(p.camera)])
        policy = TensorDictSequential(enc, policy)
    p.actor = policy.eval()
    return p.actor


def prepare_deployment(sources, *, robot: str, aliases: Sequence[str] | None = None, one: bool = False,
                       cameras: Sequence[str] | None = None, image_size: int | None = None, dry_run: bool = False,
                       device="cpu", env_options: Mapping | None = None):
    """Everything before the robot moves: the policies found, checked and loaded, then the env built and checked.

    The env gets the policies' camera and image size unless ``cameras`` / ``image_size`` say otherwise
    (then a policy that does not fit them is refused before the env is built). Nothing is reset: the
    robot has not moved when this returns.

    Args:
        one: exactly one policy is wanted (an episode): a run dir of several needs ``aliases=[<one>]``.

    Returns:
        ``(policies, env)``: :class:`DeployedPolicy` s with their actors loaded, and the robot's env.

    Raises:
        UserError: the first check that fails (:func:`check_policy`, :func:`check_env`, missing weights).
    """
    policies = find_policies(sources, aliases=aliases)
    if one and len(policies) > 1:
        raise UserError(f"{sources} holds {len(policies)} policies {[p.alias for p in policies]}: pick one with "
                        "alias=<name> (or mode=evaluate to run them all)")
    for p in policies:
        check_policy(p, robot=robot, cameras=cameras, image_size=image_size)
    if len({p.task for p in policies}) > 1:
        raise UserError(f"the policies' tasks are {sorted({str(p.task) for p in policies})}: deploy one task's at a time")
    from mvp_tr.core.runtime import resolve_device

    device = resolve_device(device)
    for p in policies:  # weights and encoders before anything is connected
        load_actor(p, device=device)
    options = {"cameras": list(cameras or sorted({p.camera for p in policies})),
               "image_size": image_size or policies[0].image_size or 224, **dict(env_options or {})}
    env = make_robot_env(robot, policies[0].task, dry_run=dry_run, **options)
    try:
        for p in policies:
            check_env(p, env, robot)
    except BaseException:
        env.close()
        raise
    return policies, env
