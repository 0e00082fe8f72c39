"""Compare encoders offline on a recorded dataset: BC on some episodes, action error on the others.

``python -m recipes.compare dataset=<folder>`` runs :func:`run_offline` on an episode dataset
(``recipes.convert`` from Open-X RLDS or LeRobot, or ``recipes.record``). Nothing is rolled out, so
there is **no success rate**: each policy is judged by its action error on held-out episodes.

* **Split** (:func:`split_episodes`): the first ``max(1, round(heldout * n))`` (at most n - 1) of
  ``numpy.random.default_rng(split_seed).permutation(n)`` are held out, the others train (both in
  dataset order; ``demos=N``: the first N). Seeds re-train the policies on the same split.
* **Training**: :func:`mvp_tr.study.compare.train_contender`, as ``run_compare`` does.
* **Error** (:func:`episode_errors`): per held-out episode, each action dimension's mean squared
  error over its steps, in the dataset's units and over that dimension's variance in the train
  actions (std floored at :data:`STD_FLOOR`). A model's number is the mean over episodes (each
  weighs the same, as each variation does online) and dimensions, with a percentile bootstrap 95%
  interval over episodes; models are compared on the same resampled episodes (paired). Zeros and
  the train mean (about 1 normalised) are baselines. **Gripper**: where the last dimension takes
  two values, the share of steps whose prediction is nearer the recorded one.
"""

from __future__ import annotations

import hashlib
import inspect
import itertools
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

from mvp_tr.core.runtime import flush_denormal, resolve_device
from mvp_tr.bc.train import refuse_evaluation_frames
from mvp_tr.core import keys
from mvp_tr.core.errors import UserError
from mvp_tr.data import EpisodeDataset
from mvp_tr.study.inputs import check_count, check_sections
from mvp_tr.reports.offline import plot_offline, write_offline_report
from mvp_tr.core.keys import ORACLE
from mvp_tr.study.contenders import preflight, resolve_encoders
from mvp_tr.study.compare import train_contender
from mvp_tr.config import PAPER_HIDDEN
from mvp_tr.results.document import hashed_arguments, run_hash, write_results
from mvp_tr.results.folder import claim, finished, swap_in
from mvp_tr.stats import resampled_means

__all__ = ["STD_FLOOR", "EpisodeSubset", "split_episodes", "check_offline", "predict_actions", "episode_errors",
           "summarise", "paired_differences", "run_offline"]

STD_FLOOR = 1e-3  # as the controller's standardisation (MVPController.set_statistics eps)
SPLIT_RULE = ("numpy.random.default_rng(split_seed).permutation(n): its first max(1, round(heldout * n)) episode "
              "positions (at most n - 1) are held out, the others train; demos=N takes the first N of those")


class EpisodeSubset(EpisodeDataset):
    """Some episodes of an :class:`EpisodeDataset`, in the order given: a view (nothing is re-read) that
    every reader takes; each episode keeps its fingerprint, so cached features are the parent's.

    Example:
        >>> import tempfile
        >>> from mvp_tr.data import EpisodeWriter
        >>> from mvp_tr.testing import FakeReachEnv, fake_expert
        >>> env, root = FakeReachEnv(image_size=8), tempfile.mkdtemp()
        >>> with EpisodeWriter(root) as w:
        ...     _ = [w.add(env.rollout(10, fake_expert(env), break_when_any_done=True)) for _ in range(3)]
        >>> sub = EpisodeSubset(EpisodeDataset(root), [2, 0])
        >>> len(sub), sub.episode_ids
        (2, [2, 0])
    """

    def __init__(self, dataset: EpisodeDataset, positions: Sequence[int]):  # no super().__init__: a view
        self.parent, self.positions = dataset, [int(p) for p in positions]
        if any(not 0 <= p < len(dataset) for p in self.positions):
            raise IndexError(f"positions {self.positions} out of range for a dataset of {len(dataset)} episodes")
        self.root = dataset.root
        self.lengths = [dataset.lengths[p] for p in self.positions]
        self.episode_ids = [dataset.episode_ids[p] for p in self.positions]
        self.episode_fingerprints = [dataset.episode_fingerprints[p] for p in self.positions]
        self.num_frames = int(sum(self.lengths))
        self.meta = {**dataset.meta, "num_episodes": len(self.positions), "num_frames": self.num_frames}
        self.fingerprint = hashlib.sha256("".join(self.episode_fingerprints).encode()).hexdigest()

    def __len__(self) -> int:
        return len(self.positions)

    def _load(self, i: int):
        if not isinstance(i, int) or not -len(self) <= i < len(self):
            raise IndexError(f"episode {i!r} out of range for a subset of {len(self)} episodes")
        return self.parent._load(self.positions[i])


def split_episodes(n: int, heldout: float = 0.2, seed: int = 0) -> tuple[list[int], list[int]]:
    """``(train, held_out)`` positions of a dataset of ``n`` episodes (the module docstring's rule).

    Example:
        >>> split_episodes(10, 0.2, seed=0)
        ([0, 1, 2, 3, 5, 7, 8, 9], [4, 6])
    """
    if isinstance(heldout, bool) or not isinstance(heldout, (int, float)) or not 0 < heldout < 1:
        raise UserError(f"offline.heldout must be a fraction in (0, 1), got {heldout!r}: pass e.g. offline.heldout=0.2")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise UserError(f"offline.split_seed must be an integer, got {seed!r}")
    if n < 2:
        raise UserError(f"the dataset holds {n} episode(s): offline evaluation holds out at least 1 and trains on the "
                        "others, so it needs at least 2 (record or convert more)")
    k = min(n - 1, max(1, round(heldout * n)))
    perm = np.random.default_rng(seed).permutation(n)
    return sorted(perm[k:].tolist()), sorted(perm[:k].tolist())


def check_offline(*, data, encoders: Sequence[str], demos: int | None = None, task: str | None = None,
                  camera: str | None = None, image_size=None, seed: int = 0, heldout: float = 0.2,
                  split_seed: int = 0, encoder_defs: Mapping | None = None, controller: Mapping | None = None,
                  bc: Mapping | None = None, bc_end_to_end: Mapping | None = None, augment: Mapping | None = None,
                  device: str = "auto", draws: int = 10000, echo: Callable[[str], None] = print) -> dict:
    """Every check of :func:`run_offline` before any work, weights too (:func:`~mvp_tr.study.contenders.preflight`).

    ``None`` is the dataset's: ``task`` its meta ``task`` or folder name (a given task only names
    the run), ``camera`` ``wrist`` if recorded or its only camera, ``image_size`` its frame size,
    ``demos`` every train episode. The controller's state and action sizes are the dataset's.
    Returns ``dataset``, ``train`` / ``heldout`` (:class:`EpisodeSubset`) and the resolved ``task``,
    ``camera``, ``image_size``, ``controller``, ``choices``, ``device``; raises UserError (one line).
    """
    hint = "pass the folder of an episode dataset (`python -m recipes.convert`, `python -m recipes.record`)"
    if data is None or not Path(str(data)).expanduser().exists():
        raise UserError(f"dataset={data} does not exist: {hint}")
    try:
        ds = EpisodeDataset(Path(str(data)).expanduser())
    except ValueError as e:
        raise UserError(f"dataset={data} is not an mvp_tr episode dataset ({e}): {hint}") from None
    if len(ds) == 0 or not ds.cameras:
        raise UserError(f"dataset={data} holds no complete episode with camera frames: {hint}")
    first, cams = ds.episode(0), ds.cameras
    if first.get(keys.STATE).ndim != 2 or first.get(keys.ACTION).ndim != 2:
        raise UserError(f"dataset={data}: state and action must be [T, n] per episode, got "
                        f"{list(first.get(keys.STATE).shape)} and {list(first.get(keys.ACTION).shape)}")
    if camera is None and keys.DEFAULT_CAMERA not in cams and len(cams) > 1:
        raise UserError(f"dataset={data} has cameras {cams}: choose one, e.g. camera={cams[0]}")
    camera = camera if camera is not None else keys.DEFAULT_CAMERA if keys.DEFAULT_CAMERA in cams else cams[0]
    if camera not in cams:
        raise UserError(f"camera={camera} is not in dataset={data} (its cameras: {cams}): pass camera={cams[0]}")
    size = ds.meta.get("image_size") or list(ds.images(0, camera).shape[-2:])
    if image_size is not None and np.broadcast_to(image_size, 2).tolist() != np.broadcast_to(size, 2).tolist():
        raise UserError(f"image_size={image_size} but dataset={data} holds {size} px frames: pass image_size=null "
                        f"(the dataset's) or image_size={size}")
    task = task if task is not None else str(ds.meta.get("task") or ds.root.name)
    if not isinstance(task, str) or not task:
        raise UserError(f"task only names an offline run and must be a string, got {task!r}")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise UserError(f"seed must be an integer, got {seed!r}")
    check_count("offline.draws", draws, low=100, example="offline.draws=10000")
    train, held = split_episodes(len(ds), heldout, split_seed)
    if demos is not None:
        train = train[:check_count("demos", demos, high=len(train), example=f"demos={len(train)} (the dataset's "
                                   f"{len(train)} train episodes) or demos=null (all of them)")]
    refuse_evaluation_frames(EpisodeSubset(ds, train).frames(), source=f"dataset={data}")  # non-image keys: cheap
    controller = dict(controller or {})
    for dim, key in (("state_dim", keys.STATE), ("action_dim", keys.ACTION)):
        n = int(first.get(key).shape[-1])
        if controller.get(dim) not in (None, n):
            raise UserError(f"controller.{dim}={controller[dim]} but dataset={data} has {n}: leave it out (the dataset's)")
        controller[dim] = n
    controller["hidden"] = list(PAPER_HIDDEN) if controller.get("hidden") is None else controller["hidden"]
    check_sections(controller=controller, bc=bc, bc_end_to_end=bc_end_to_end, augment=augment)
    dev = resolve_device(device)
    choices = resolve_encoders(encoders, encoder_defs)
    if any(c.name == ORACLE for c in choices) and keys.PRIVILEGED not in first.keys(True):
        raise UserError(f"oracle_state needs the privileged state a simulated task records, and dataset={data} has "
                        "none (a robot recording or an import): leave oracle_state out")
    for note in preflight(choices):
        echo(f"[preflight] {note}")
    return {"dataset": ds, "train": EpisodeSubset(ds, train), "heldout": EpisodeSubset(ds, held), "task": task,
            "camera": camera, "image_size": size, "controller": controller, "choices": choices, "device": dev}


def predict_actions(contender, dataset: EpisodeDataset, *, camera: str, cache_root: str | None = None,
                    batch_size: int = 256, progress: bool = False) -> list[torch.Tensor]:
    """The policy's action at every step of every episode: float32 ``[T_i, action_dim]`` each; a frozen
    contender reads cached features (no augmentation), an end-to-end one the uint8 images."""
    from mvp_tr.data import cached_features

    policy = contender.policy.eval()
    device = next(policy.parameters()).device
    feats = None if contender.transform is None else cached_features(
        dataset, contender.transform.encoder, camera=camera, cache_root=cache_root, progress=progress)
    out, row = [], 0
    with torch.no_grad(), flush_denormal():
        for i, T in enumerate(dataset.lengths):
            td = (dataset.episode(i).select(keys.image_key(camera), keys.STATE) if feats is None
                  else feats[row:row + T].select(keys.feature_key(camera), keys.STATE))
            row += T
            out.append(torch.cat([policy(td[s:s + batch_size].to(device)).get(keys.ACTION).float().cpu()
                                  for s in range(0, T, batch_size)]))  # [T, A]
    return out


def episode_errors(predicted: Sequence[torch.Tensor], recorded: Sequence[torch.Tensor], std: torch.Tensor,
                   levels: tuple[float, float] | None = None) -> dict:
    """Per episode: ``mse`` ``[E, A]`` (dataset units), ``nmse`` ``[E, A]`` (``mse / std**2``) and, with
    ``levels`` (the two values of a binary last dimension), ``gripper`` ``[E]`` accuracy.

    Example:
        >>> e = episode_errors([torch.ones(3, 2)], [torch.zeros(3, 2)], torch.tensor([1.0, 2.0]))
        >>> e["mse"].tolist(), e["nmse"].tolist()
        ([[1.0, 1.0]], [[1.0, 0.25]])
    """
    if len(predicted) != len(recorded) or any(p.shape != r.shape for p, r in zip(predicted, recorded)):
        raise ValueError("predicted and recorded actions need the same episodes and shapes")
    mse = np.stack([((p.double() - r.double()) ** 2).mean(0).numpy() for p, r in zip(predicted, recorded)])  # [E, A]
    out = {"mse": mse, "nmse": mse / std.double().numpy() ** 2}
    if levels is not None:
        mid = (levels[0] + levels[1]) / 2
        out["gripper"] = np.array([float(((p[:, -1] > mid) == (r[:, -1] > mid)).double().mean())
                                   for p, r in zip(predicted, recorded)])
    return out


def _interval(*values, draws: int, seed: int) -> list[float] | None:
    """Percentile 95% bootstrap interval over episodes of the mean of ``values[0]`` (paired: of
    ``values[0] - values[1]``, the same episodes drawn for both); None below 2 episodes."""
    if len(values[0]) < 2:
        return None
    means = resampled_means([np.asarray(v, dtype=np.float64)[None] for v in values], draws, seed)
    return [float(v) for v in np.quantile(means[0] - (means[1] if len(values) > 1 else 0), [0.025, 0.975])]


def summarise(errors: Mapping, *, draws: int = 10000, seed: int = 0) -> dict:
    """One model's results.json numbers from :func:`episode_errors`: means over episodes, intervals.

    Example:
        >>> s = summarise({"mse": np.array([[1.0, 3.0], [2.0, 2.0]]), "nmse": np.array([[1.0, 1.0], [2.0, 4.0]])})
        >>> s["action_mse"], s["action_nmse"], s["nmse_per_dim"], s["per_episode_nmse"]
        (2.0, 2.0, [1.5, 2.5], [1.0, 3.0])
    """
    out = {}
    for name, key in (("action_nmse", "nmse"), ("action_mse", "mse")):
        per_episode = errors[key].mean(1)
        out.update({name: float(per_episode.mean()), f"{name}_ci95": _interval(per_episode, draws=draws, seed=seed),
                    f"{key}_per_dim": errors[key].mean(0).tolist(), f"per_episode_{key}": per_episode.tolist()})
    if "gripper" in errors:
        out.update(gripper_accuracy=float(errors["gripper"].mean()),
                   gripper_accuracy_ci95=_interval(errors["gripper"], draws=draws, seed=seed))
    return out


def paired_differences(per_episode: Mapping[str, Sequence[float]], *, draws: int = 10000, seed: int = 0) -> list[dict]:
    """Every pair of models on the same episodes: the mean difference ``a - b`` of their per-episode
    errors with a paired bootstrap 95% interval; ``distinguishable`` when it excludes 0 (never with
    fewer than 2 episodes).

    Example:
        >>> d = paired_differences({"a": [0.1, 0.2, 0.1], "b": [0.5, 0.6, 0.7]})[0]
        >>> d["a"], d["b"], d["distinguishable"]
        ('a', 'b', True)
    """
    out = []
    for a, b in itertools.combinations(per_episode, 2):
        ci = _interval(per_episode[a], per_episode[b], draws=draws, seed=seed)
        out.append({"a": a, "b": b, "difference": float(np.mean(per_episode[a]) - np.mean(per_episode[b])), "ci95": ci,
                    "distinguishable": bool(ci is not None and (ci[0] > 0 or ci[1] < 0))})
    return out


def run_offline(*, data, encoders: Sequence[str], run_dir: str | Path, demos: int | None = None,
                task: str | None = None, camera: str | None = None, image_size=None, seed: int = 0,
                heldout: float = 0.2, split_seed: int = 0, draws: int = 10000, encoder_defs: Mapping | None = None,
                controller: Mapping | None = None, bc: Mapping | None = None, bc_end_to_end: Mapping | None = None,
                augment: Mapping | None = None, data_root: str | None = None, device: str = "auto",
                progress: bool = True, echo: Callable[[str], None] = print, extra: Mapping | None = None,
                resume: bool = False, overwrite: bool = False) -> dict:
    """Train one BC policy per encoder on the train episodes of ``data``, measure each one's action
    error on the held-out episodes (module docstring); write ``results.json``, ``report.md``,
    ``offline.png`` and ``policies/<alias>/`` into ``run_dir``; return the results.

    Arguments as :func:`mvp_tr.study.compare.run_compare`'s, ``None`` meaning the dataset's
    (:func:`check_offline`, whose UserError comes before any training); ``heldout`` / ``split_seed``
    the split, ``draws`` the bootstrap's. ``resume=True``: a ``run_dir`` whose ``results.json`` has
    this ``config_hash`` (of the arguments and the dataset's fingerprint) is returned as it is; a
    ``run_dir`` of another config is refused before any training unless ``overwrite=True`` (replaced
    whole when this run is done; :mod:`mvp_tr.results.folder`), as for ``run_compare``.
    """
    arguments = dict(locals())
    plan = check_offline(**{k: arguments[k] for k in inspect.signature(check_offline).parameters})
    ds, train, held, camera, dev = plan["dataset"], plan["train"], plan["heldout"], plan["camera"], plan["device"]
    run_config = {**arguments, "dataset_fingerprint": ds.fingerprint}  # hashed as compare's arguments are
    previous = finished(run_dir, run_hash(run_config)) if resume else None
    if previous is not None:
        echo(f"[compare] {run_dir} already holds the results of this config: not recomputed")
        return previous
    out = claim(run_dir, run_config, overwrite=overwrite)  # run_dir, or where its replacement is built
    echo(f"[offline] {ds.root}: {len(ds)} episodes; training on {train.episode_ids}, held out {held.episode_ids}")
    t0 = time.perf_counter()
    train_actions = train.frames(keys=[keys.ACTION]).get(keys.ACTION).float()  # [N, A]
    std = train_actions.double().std(0, unbiased=False).clamp_min(STD_FLOOR)
    recorded = [held.episode(i).get(keys.ACTION).float() for i in range(len(held))]
    values = torch.unique(torch.cat([train_actions, *recorded])[:, -1])
    levels = (float(values[0]), float(values[1])) if len(values) == 2 else None  # a binary gripper command
    cache_root = str(Path(data_root) / "features") if data_root else None
    infos, errors, trace, train_s = {}, {}, {}, 0.0
    for c in plan["choices"]:
        t = time.perf_counter()
        contender, infos[c.alias] = train_contender(
            c, train, camera=camera, controller=plan["controller"], bc=bc or {}, bc_end_to_end=bc_end_to_end or {},
            out_dir=out / "policies" / c.alias, cache_root=cache_root, progress=progress, device=dev,
            augment=augment)
        train_s += time.perf_counter() - t
        predicted = predict_actions(contender, held, camera=camera, cache_root=cache_root, progress=progress)
        errors[c.alias] = summarise(episode_errors(predicted, recorded, std, levels), draws=draws, seed=seed)
        trace[c.alias] = predicted[0].tolist()
    guesses = {"zeros": torch.zeros(std.shape), "train mean": train_actions.mean(0)}
    baselines = {name: summarise(episode_errors([g.expand_as(r) for r in recorded], recorded, std, levels),
                                 draws=draws, seed=seed) for name, g in guesses.items()}
    total_s = time.perf_counter() - t0
    results = {
        **dict(extra or {}), "task": plan["task"], "evaluation": "offline: action error on held-out episodes",
        "dataset": {"path": str(ds.root), "fingerprint": ds.fingerprint, "episodes": len(ds), "frames": ds.num_frames,
                    "cameras": ds.cameras, "source": ds.meta.get("source")},
        "split": {"rule": SPLIT_RULE, "heldout": heldout, "split_seed": split_seed, "train_episodes": train.episode_ids,
                  "heldout_episodes": held.episode_ids, "heldout_frames": held.num_frames},
        "demos": len(train), "seed": seed, "camera": camera, "image_size": plan["image_size"],
        "state_dim": plan["controller"]["state_dim"], "action_dim": plan["controller"]["action_dim"],
        "device": str(dev), "train_action_std": std.tolist(), "gripper_levels": list(levels) if levels else None,
        "encoders": {a: {**infos[a], **e} for a, e in errors.items()}, "baselines": baselines,
        "paired": paired_differences({a: e["per_episode_nmse"] for a, e in errors.items()}, draws=draws, seed=seed),
        "trace": {"episode": held.episode_ids[0], "recorded": recorded[0].tolist(), "predicted": trace},
        "bootstrap_draws": draws,
        "config": {"encoders": list(encoders), "controller": plan["controller"], "bc": dict(bc or {}),
                   "bc_end_to_end": dict(bc_end_to_end or {}), "augment": dict(augment or {}), "device": str(dev),
                   "heldout": heldout, "split_seed": split_seed,
                   "encoder_defs": {c.alias: dict((encoder_defs or {}).get(c.alias) or {}) for c in plan["choices"]}},
        "config_hash": run_hash(run_config), "arguments": hashed_arguments(run_config),
        "timings": {"train_s": round(train_s, 1), "evaluate_s": round(total_s - train_s, 1), "total_s": round(total_s, 1)},
        "notes": {f"{a} weights file": i["weights_file"] or "none (random init)" for a, i in infos.items()},
    }
    write_results(results, out)
    write_offline_report(results, out)
    plot_offline(results, out)
    swap_in(out, run_dir)
    return results
