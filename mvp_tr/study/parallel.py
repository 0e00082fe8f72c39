"""Demo collection and the evaluation protocol across machines, on torchrl's ``RayCollector``.

For when one machine is not enough for rollouts (``pip install -e '.[ray]'``; ``ray start`` on each
machine, or a local cluster made by ``ray.init``). Each Ray worker is one torchrl collector actor
holding one simulator; the policy (and a frozen encoder's transform) travel to the actors once.

* :func:`ray_collect_demos`: N workers run the expert from their own random resets (worker w
  seeded with ``attempt_seed(seed, w)``); the batches are read in order (``sync=True``) and every
  successful episode is written, so the dataset is reproducible for the same N (its folder says
  ``-rayN``), like the N-worker datasets of ``collect_envs=N``; growing a folder skips the
  successes it already holds, so it equals a fresh collection of the larger count.
* :func:`ray_evaluate`: the fixed-variation protocol. Variation k goes to worker ``k % N``, whose
  env, before each reset, takes the next variation of its list with env seed ``seed + k``
  (:class:`VariationSchedule`), so every trial starts from the state it starts from in
  :func:`mvp_tr.evaluate.evaluate_protocol`. Every model runs all variations in turn, one
  collector per model; fixed variations are deterministic, so the trials equal the in-process
  ones (tested), though their order in time is model by model. Workers get CPU copies of the
  policy and transform (they see no GPU; the caller's stay on their device).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Mapping, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.envs import Compose, EnvBase, Transform, TransformedEnv

from mvp_tr.core import keys
from mvp_tr.core.errors import UserError

__all__ = ["VariationSchedule", "expert_policy", "ray_collect_demos", "ray_evaluate", "require_ray", "task_env"]


def require_ray(address: str | None = None, num_cpus: int | None = None):
    """Import Ray and connect (``address``: a running cluster, e.g. ``auto``) or start a local one.

    Raises:
        UserError: Ray is not installed (the ``[ray]`` extra).
    """
    try:
        import ray
    except ImportError:
        raise UserError("distributed rollouts need Ray: pip install -e '.[ray]' -c constraints.txt") from None
    if not ray.is_initialized():
        ray.init(address=address, num_cpus=None if address else num_cpus, include_dashboard=False,
                 log_to_driver=False, ignore_reinit_error=True)
    return ray


class VariationSchedule(Transform):
    """Before each reset of a task env, set env seed ``seed + k`` and fixed variation k of ``split``,
    for k in ``variations`` in turn (then around again).

    Example:
        >>> # env = TransformedEnv(tasks.make_env("reach_block"), VariationSchedule([0, 2], seed=0))
    """

    def __init__(self, variations: Sequence[int], *, split: str = "test", seed: int = 0):
        super().__init__(in_keys=[], out_keys=[])
        if not variations:
            raise ValueError("VariationSchedule needs at least one variation")
        self.variations, self.split, self.seed = list(variations), split, int(seed)
        self._next = 0

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase | None:
        k = self.variations[self._next % len(self.variations)]
        self._next += 1
        base = self.parent.base_env
        base.set_seed(self.seed + k)
        base.set_variation(k, split=self.split)
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset


def task_env(task: str, cameras: tuple, image_size: int, env_cfg: Mapping, max_steps: int | None = None,
             expert_actions: bool = False, seed: int | None = None) -> EnvBase:
    """``tasks.make_env`` with these options (module-level, so ``functools.partial`` of it pickles to Ray)."""
    import tasks

    return tasks.make_env(task, cameras=tuple(cameras), image_size=image_size, max_steps=max_steps, seed=seed,
                          expert_actions=expert_actions, **dict(env_cfg))


class _CopyExpertAction(torch.nn.Module):
    def forward(self, action: torch.Tensor) -> torch.Tensor:
        return action.clone()


def expert_policy() -> TensorDictModule:
    """The policy that plays the env's ``"expert_action"`` (``tasks.make_env(..., expert_actions=True)``)."""
    from tasks.envs.expert_actions import EXPERT_ACTION

    return TensorDictModule(_CopyExpertAction(), in_keys=[EXPERT_ACTION], out_keys=[keys.ACTION])


def _episodes(rows: list[TensorDictBase]) -> tuple[list[TensorDictBase], TensorDictBase]:
    """One worker's steps ``[T]`` (what was pending, then the new batch) as (its complete episodes,
    cut after each done; the unfinished tail)."""
    td = torch.cat(rows)
    done = td.get(keys.NEXT_DONE).reshape(len(td), -1).any(-1)
    ends = (done.nonzero().squeeze(-1) + 1).tolist()
    out, start = [], 0
    for end in ends:
        out.append(td[start:end])
        start = end
    return out, td[start:]


def _strip(td: TensorDictBase) -> TensorDictBase:
    from tasks.envs.expert_actions import EXPERT_ACTION

    drop = [k for k in ("collector", EXPERT_ACTION, ("next", EXPERT_ACTION)) if k in td.keys(True)]
    return td.exclude(*drop)


def _collector(makers: list[Callable[[], EnvBase]], policy, frames_per_worker: int):
    from torchrl.collectors.distributed import RayCollector

    # one CPU per worker and no memory reservation (a reservation the cluster cannot grant would
    # leave the actors unscheduled, waiting silently); total_frames: until we stop iterating
    return RayCollector(makers, policy=policy, frames_per_batch=frames_per_worker * len(makers), total_frames=10 ** 12,
                        sync=True, remote_configs={"num_cpus": 1, "num_gpus": 0})


def _on_cpu(module):
    """A CPU copy of a policy or transform for the workers (they see no GPU; the simulator is on
    the CPU), leaving the caller's where it is."""
    import copy

    return copy.deepcopy(module).cpu() if module is not None else None


def _worker_env(make_env: Callable[[], EnvBase], transforms: tuple = ()) -> EnvBase:
    env = make_env()
    return TransformedEnv(env, Compose(*transforms)) if transforms else env


def ray_collect_demos(make_env: Callable[[int], EnvBase], writer_root, n: int, *, num_workers: int = 2,
                      seed: int = 0, max_steps: int, meta: Mapping | None = None, progress: bool = True,
                      address: str | None = None):
    """Record ``n`` successful expert episodes into ``writer_root`` with ``num_workers`` Ray workers.

    Args:
        make_env: ``env_seed -> env`` made with ``expert_actions=True`` (the expert runs in the worker).
        writer_root: the dataset folder (episodes already there count).
        max_steps: the task's episode limit (each worker's batch holds at least one episode).

    Returns:
        ``EpisodeDataset(writer_root, num_episodes=n)``.
    """
    from tqdm.auto import tqdm

    from mvp_tr.data import EpisodeDataset, EpisodeWriter
    from mvp_tr.data.episodes import attempt_seed

    require_ray(address, num_cpus=num_workers)
    makers = [functools.partial(make_env, attempt_seed(seed, w)) for w in range(num_workers)]
    meta = {**dict(meta or {}), "seed": seed, "ray_workers": num_workers, "only_success": True,
            "max_steps": max_steps}
    with EpisodeWriter(writer_root, meta=meta, wait=True) as writer:
        have = len(writer)
        if have < n:
            # the workers replay the same episodes from the start: the k-th success is episode k, kept
            # where the folder lacks it (a fresh run, a kill, a quarantined episode), so the dataset is
            # the one a fresh run would make
            k, tries, budget = 0, 0, 3 * (n - have) + 10 + have
            collector = _collector(makers, expert_policy(), max_steps)
            pending: list[list[TensorDictBase]] = [[] for _ in makers]
            try:
                with tqdm(total=n, initial=have, disable=not progress, unit="ep", desc="demos (ray)") as bar:
                    for batch in collector:                                   # [W, F], workers in order
                        for w in range(num_workers):
                            done, rest = _episodes([*pending[w], batch[w]])
                            pending[w] = [rest] if len(rest) else []
                            for ep in done:
                                tries += 1
                                if len(writer) >= n or not bool(ep.get(keys.NEXT_SUCCESS).any()):
                                    continue
                                k += 1
                                if k - 1 in writer:
                                    continue
                                writer.add(_strip(ep))
                                bar.update(1)
                        if len(writer) >= n:
                            break
                        if tries >= budget:
                            raise RuntimeError(f"only {len(writer)} of {n} demos in {writer_root} after {tries} "
                                               "episodes on Ray workers: check the expert/task")
            finally:
                collector.shutdown()
    return EpisodeDataset(writer_root, num_episodes=n)


def ray_evaluate(make_env: Callable[[], EnvBase], contenders: Mapping, *, variations: int, split: str = "test",
                 seed: int = 0, max_steps: int, num_workers: int = 2, progress: bool = True,
                 address: str | None = None) -> dict[str, list]:
    """The fixed-variation protocol on Ray workers; returns ``alias -> [Trial]`` as
    :func:`mvp_tr.evaluate.evaluate_protocol` does (``Trial.seconds``: the model's wall time per trial).

    Args:
        make_env: ``() -> task env`` (``tasks.make_env(...)``, picklable: a ``functools.partial``).
        contenders: alias -> :class:`mvp_tr.evaluate.Contender`.
        variations: how many of the split's fixed variations.
    """
    from mvp_tr.evaluate import Trial

    require_ray(address, num_cpus=num_workers)
    workers = min(num_workers, variations)
    lists = [list(range(w, variations, workers)) for w in range(workers)]
    first = {variation: k for k, variation in enumerate(keys.variation_id(k, split) for k in range(variations))}
    results = {}
    for alias, c in contenders.items():
        transform = _on_cpu(c.transform.clone() if c.transform is not None else None)
        makers = [functools.partial(_worker_env, make_env, (VariationSchedule(ks, split=split, seed=seed),
                                                              *((transform,) if transform is not None else ())))
                  for ks in lists]
        policy = _on_cpu(c.policy).eval()
        t0 = time.perf_counter()
        found: dict[int, Trial] = {}
        collector = _collector(makers, policy, max_steps)
        pending: list[list[TensorDictBase]] = [[] for _ in makers]
        try:
            for batch in collector:
                for w in range(workers):
                    done, rest = _episodes([*pending[w], batch[w]])
                    pending[w] = [rest] if len(rest) else []
                    for ep in done:
                        k = first.get(int(ep.get(keys.VARIATION).reshape(len(ep), -1)[0, 0]))
                        if k is not None and k not in found:
                            found[k] = Trial(variation=k, success=bool(ep.get(keys.NEXT_SUCCESS).any()),
                                             steps=len(ep), seconds=0.0, split=split)
                if len(found) == variations:
                    break
        finally:
            collector.shutdown()
        seconds = (time.perf_counter() - t0) / variations
        results[alias] = [Trial(**{**vars(found[k]), "seconds": seconds}) for k in range(variations)]
        if progress:
            print(f"[ray] {alias}: {sum(t.success for t in results[alias])}/{variations} in {seconds * variations:.0f} s")
    return results
