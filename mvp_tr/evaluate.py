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
from mvp_tr.bc import flush_denormal

__all__ = ["Contender", "Trial", "evaluate_protocol"]


@dataclass
class Contender:
    """One model under evaluation: its policy and, for frozen encoders, the env transform."""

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


def _safety_counts(env: EnvBase) -> dict:
    safety = getattr(env, "safety", None)
    counts = getattr(safety, "counts", None)
    return dict(counts) if isinstance(counts, Mapping) else {}


def evaluate_protocol(env: EnvBase, contenders: Mapping[str, Contender], *, variations: int | None = None,
                      seed: int = 0, max_steps: int | None = None, progress: bool = True,
                      split: str = "test") -> dict[str, list[Trial]]:
    """Run every contender at each of the first ``variations`` fixed variations of ``split``, in turn.

    Args:
        env: a task env from ``tasks.make_env`` (must provide ``set_variation`` and
            ``num_variations``; for ``split="val"`` also ``num_val_variations`` and
            ``set_variation(k, split="val")``).
        contenders: alias -> :class:`Contender`; the order is the order within each variation.
        variations: how many of the split's fixed variations to use (1 ..= its count; default all:
            16 test, 9 val).
        seed: env seed; trial k of every model uses ``seed + k``.
        max_steps: step limit per trial (default: the env's own ``max_steps``).
        split: ``"test"`` (the reported variations) or ``"val"`` (where defaults are chosen).

    Returns:
        alias -> list of :class:`Trial`, one per variation, in variation order.

    Example:
        >>> # results = evaluate_protocol(tasks.make_env("reach_block"), {"mae": Contender(policy, t)})
    """
    if split not in keys.SPLITS:
        raise ValueError(f"split={split!r} is unknown; use one of {keys.SPLITS}")
    n_var = getattr(env, "num_variations" if split == "test" else "num_val_variations", None)
    if n_var is None or not hasattr(env, "set_variation"):
        what = "fixed variations (set_variation / num_variations)" if split == "test" else \
            "validation split (set_variation(k, split='val') / num_val_variations)"
        raise TypeError(f"{type(env).__name__} has no {what}")
    variations = n_var if variations is None else variations
    if isinstance(variations, bool) or not isinstance(variations, int) or not 1 <= variations <= n_var:
        raise ValueError(f"variations must be an integer in [1, {n_var}] for the {split} split, got {variations!r}")
    # the test split keeps the one-argument call, so any env with set_variation(k) can be evaluated
    set_variation = env.set_variation if split == "test" else (lambda k: env.set_variation(k, split=split))
    if not contenders:
        raise ValueError("no models to evaluate")
    max_steps = int(max_steps or env.max_steps)
    wrapped = {a: (TransformedEnv(env, c.transform) if c.transform is not None else env) for a, c in contenders.items()}
    results: dict[str, list[Trial]] = {a: [] for a in contenders}
    bar = tqdm(total=variations * len(contenders), desc=f"evaluate ({split})", unit="trial", disable=not progress)
    try:
        for k in range(variations):
            for alias, c in contenders.items():
                set_variation(k)
                env.set_seed(seed + k)
                before = _safety_counts(env)
                c.policy.eval()
                t0 = time.perf_counter()
                with torch.no_grad(), flush_denormal():
                    td = wrapped[alias].rollout(max_steps, c.policy, break_when_any_done=True)
                success = bool(td.get(keys.NEXT_SUCCESS).any())
                after = _safety_counts(env)
                results[alias].append(Trial(variation=k, success=success, steps=int(td.shape[-1]),
                                            seconds=time.perf_counter() - t0,
                                            safety={n: after[n] - before.get(n, 0) for n in after}, split=split))
                bar.update()
                bar.set_postfix(var=k, **{a: sum(t.success for t in r) for a, r in results.items()})
    finally:
        bar.close()
        env.set_variation(None)
    return results
