"""The paper's fixed-variation evaluation protocol (Appendix B).

K fixed variations per task (16 by default), identical for every model. At each variation
**all models run one after another** from the same start state with the same seed before the
next variation, so slow drifts (robot wear, lighting, on a real robot) hit every model alike.
Per-trial success is recorded; nothing is selected over evaluations.

Two splits of fixed variations (``split=``): ``"test"`` (default), the 16 variations that are only
ever reported, and ``"val"``, 9 fixed positions off the test grid where defaults and
hyper-parameters are chosen (``env.set_variation(k, split="val")``; docs/compare.md).

Rollouts use torchrl's ``EnvBase.rollout``; frozen encoders run as an ``EncoderTransform`` on
the environment (``("observation","image",cam)`` -> ``("observation","feature",cam)``), end-to-end
policies read the image themselves.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch
from torchrl.envs import EnvBase, Transform, TransformedEnv
from tqdm.auto import tqdm

from mvp_tr.core import keys
from mvp_tr.core.runtime import FairShare, flush_denormal

__all__ = ["Contender", "Trial", "evaluate_protocol", "evaluate"]


@dataclass
class Contender:
    """One model under evaluation: its policy (a module, or any ``TensorDict -> TensorDict`` callable)
    and, for frozen encoders, the env transform."""

    policy: torch.nn.Module
    transform: Transform | None = None


@dataclass
class Trial:
    variation: int  # index within the split
    success: bool
    steps: int
    seconds: float
    safety: dict = field(default_factory=dict)
    split: str = "test"


def _safety(env: EnvBase, batched: bool) -> list[dict]:
    """The safety layer's counts per env (one dict; one per worker of a batched env; ``{}`` without one)."""
    if batched:
        counts = getattr(env, "safety_counts", None)
        return [dict(c) for c in counts()] if counts is not None else [{}] * env.batch_size[0]
    counts = getattr(getattr(env, "safety", None), "counts", None)
    return [dict(counts) if isinstance(counts, Mapping) else {}]


def _task_attr(env: EnvBase, name: str, batched: bool):
    """``env.<name>``; on a batched env, the value every worker agrees on (``ParallelEnv`` asks them all)."""
    value = getattr(env, name, None)
    if batched and value is not None:
        values = list(value)
        if len(set(map(repr, values))) != 1:
            raise ValueError(f"the workers of {type(env).__name__} disagree on {name}: {values}")
        value = values[0]
    return value


def _device_of(policy) -> torch.device | None:
    """The device of a policy's first parameter (None for a parameter-free policy)."""
    try:
        return next(policy.parameters()).device
    except (StopIteration, AttributeError):
        return None


def _outcomes(td, batched: bool) -> tuple[list[bool], list[int]]:
    """Per env of a rollout (``[T]`` or ``[N, T]``): success before the episode's end, and its length."""
    done = td.get(keys.NEXT_DONE).reshape(*td.shape, -1).any(-1)
    success = td.get(keys.NEXT_SUCCESS).reshape(*td.shape, -1).any(-1)
    if not batched:
        done, success = done[None], success[None]
    t = done.shape[-1]
    steps = torch.where(done.any(-1), done.float().argmax(-1) + 1, torch.full_like(done[:, 0], t, dtype=torch.long))
    # after its end an env of a batch is no longer stepped (torchrl repeats its last entry)
    return success.any(-1).tolist(), steps.tolist()


def evaluate_protocol(env: EnvBase, contenders: Mapping[str, Contender], *, variations: int | None = None,
                      seed: int = 0, max_steps: int | None = None, progress: bool = True,
                      split: str = "test", after_trial=None) -> dict[str, list[Trial]]:
    """Run every contender at each of the first ``variations`` fixed variations of ``split``, in turn.

    On a batched env (``tasks.make_env(name, num_envs=N)``, batch size ``[N]``) the variations are
    run N at a time: variations k .. k+N-1 go to the N workers (``reset(list_of_kwargs=...)``), every
    contender runs on that block in turn, then the next block. Fixed variations are deterministic, so
    the trials are the same as on one env; the order "all models at a variation before the next"
    holds per block. ``Trial.seconds`` is then the block's time divided by its trials.

    Args:
        env: a task env from ``tasks.make_env`` (must provide ``set_variation`` and
            ``num_variations``; for ``split="val"`` also ``num_val_variations`` and
            ``set_variation(k, split="val")``), or N of them (``num_envs=N``; their ``reset`` takes
            ``variation=`` and ``split=``).
        contenders: alias -> :class:`Contender`; the order is the order within each variation.
        variations: how many of the split's fixed variations to use (1 ..= its count; default all:
            16 test, 9 val).
        seed: env seed; trial k of every model uses ``seed + k`` (a block: ``seed`` + its first k).
        max_steps: step limit per trial (default: the env's own ``max_steps``).
        split: ``"test"`` (the reported variations) or ``"val"`` (where defaults are chosen).
        after_trial: ``after_trial(alias, variation, rollout)`` after each trial, with its rollout TensorDict
            ``[T]`` up to its last step (videos: :func:`mvp_tr.results.log.trial_videos`), or None.

    Returns:
        alias -> list of :class:`Trial`, one per variation, in variation order.

    Example:
        >>> # results = evaluate_protocol(tasks.make_env("reach_block"), {"mae": Contender(policy, t)})
    """
    if split not in keys.SPLITS:
        raise ValueError(f"split={split!r} is unknown; use one of {keys.SPLITS}")
    if len(env.batch_size) > 1:
        raise ValueError(f"evaluate_protocol takes one env or a batch of envs (batch size [N]), got {env.batch_size}")
    batched = len(env.batch_size) == 1
    if batched and getattr(env, "is_closed", False):
        env.start()  # a batched env answers attribute queries once its workers run
    n_var = _task_attr(env, "num_variations" if split == "test" else "num_val_variations", batched)
    if n_var is None or not hasattr(env, "set_variation"):
        what = "fixed variations (set_variation / num_variations)" if split == "test" else \
            "validation split (set_variation(k, split='val') / num_val_variations)"
        raise TypeError(f"{type(env).__name__} has no {what}")
    variations = n_var if variations is None else variations
    if isinstance(variations, bool) or not isinstance(variations, int) or not 1 <= variations <= n_var:
        raise ValueError(f"variations must be an integer in [1, {n_var}] for the {split} split, got {variations!r}")
    if not contenders:
        raise ValueError("no models to evaluate")
    max_steps = int(max_steps or _task_attr(env, "max_steps", batched))
    wrapped = {a: (TransformedEnv(env, c.transform) if c.transform is not None else env) for a, c in contenders.items()}
    width = env.batch_size[0] if batched else 1
    blocks = [list(range(k, min(k + width, variations))) for k in range(0, variations, width)]
    results: dict[str, list[Trial]] = {a: [] for a in contenders}
    bar = tqdm(total=variations * len(contenders), desc=f"evaluate ({split})", unit="trial", disable=not progress)
    with FairShare() as share:  # frozen encoders run on every thread: a fair share on a shared machine
        try:
            for block in blocks:
                for alias, c in contenders.items():
                    share.tick()
                    env.set_seed(seed + block[0])
                    before = _safety(env, batched)
                    if isinstance(c.policy, torch.nn.Module):
                        c.policy.eval()
                    # a policy on another device (cuda) than the env (the simulator, cpu): torchrl moves the
                    # data to it and back every step
                    cast = _device_of(c.policy) not in (None, env.device or torch.device("cpu"))
                    t0 = time.perf_counter()
                    with torch.no_grad(), flush_denormal():
                        if batched:  # a short last block repeats its last variation on the idle workers
                            ks = block + block[-1:] * (width - len(block))
                            td = wrapped[alias].reset(list_of_kwargs=[{"variation": k, "split": split} for k in ks])
                            td = wrapped[alias].rollout(max_steps, c.policy, auto_reset=False, tensordict=td,
                                                        break_when_any_done=False, break_when_all_done=True,
                                                        auto_cast_to_device=cast)
                        else:
                            env.set_variation(block[0]) if split == "test" else env.set_variation(block[0], split=split)
                            td = wrapped[alias].rollout(max_steps, c.policy, break_when_any_done=True,
                                                        auto_cast_to_device=cast)
                    seconds = (time.perf_counter() - t0) / len(block)
                    success, steps = _outcomes(td, batched)
                    after = _safety(env, batched)
                    for i, k in enumerate(block):
                        results[alias].append(Trial(variation=k, success=bool(success[i]), steps=int(steps[i]),
                                                    seconds=seconds, split=split,
                                                    safety={n: after[i][n] - before[i].get(n, 0) for n in after[i]}))
                        if after_trial is not None:
                            after_trial(alias, k, (td[i] if batched else td)[: int(steps[i])])
                    bar.update(len(block))
                    bar.set_postfix(var=block[-1], **{a: sum(t.success for t in r) for a, r in results.items()})
        finally:
            bar.close()
            env.set_variation(None)  # on a ParallelEnv: on every worker
    return results


def evaluate(env: EnvBase, policies, *, variations: int | None = None, seed: int = 0, split: str = "test",
             max_steps: int | None = None, progress: bool = True, after_trial=None) -> dict[str, list[Trial]]:
    """Evaluate policies under the paper's fixed-variation protocol (:func:`evaluate_protocol`, what
    ``recipes.compare`` runs after training): every model at each variation before the next.

    Args:
        env: a task env (``tasks.make_env(name)``, or ``num_envs=N`` of them).
        policies: alias -> policy (a trained one from :func:`mvp_tr.bc.saved.load_policy`, an expert, any
            ``TensorDict -> TensorDict`` callable) or :class:`Contender` (a policy on features with
            its encoder's env transform); or one policy, evaluated as ``"policy"``.
        variations, seed, split, max_steps, progress, after_trial: as for :func:`evaluate_protocol`.

    Returns:
        alias -> list of :class:`Trial`, one per variation, in variation order.

    Example:
        >>> from mvp_tr.testing import FakeReachEnv, fake_expert
        >>> env = FakeReachEnv(seed=0)
        >>> trials = evaluate(env, {"expert": fake_expert(env)}, variations=3, progress=False)
        >>> [t.success for t in trials["expert"]]
        [True, True, True]
    """
    if not isinstance(policies, Mapping):
        policies = {"policy": policies}
    contenders = {alias: p if isinstance(p, Contender) else Contender(p) for alias, p in policies.items()}
    return evaluate_protocol(env, contenders, variations=variations, seed=seed, max_steps=max_steps,
                             progress=progress, split=split, after_trial=after_trial)
