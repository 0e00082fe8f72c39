"""Test doubles of the task and encoder layers: a torchrl env and frozen encoders, in-process.

They speak the same keys as the real layers (``mvp_tr.core.keys``), so tests of episodes, the
feature cache, BC, evaluation or encoder transforms (and a user's own tests) need neither MuJoCo
nor a ViT. The project's tests use these and no other fake env.

* :class:`FakeReachEnv` — a torchrl ``EnvBase`` with the task keys: an 8-d "joint" state walks
  towards a target whose position is drawn into the image (so a policy needs image and state);
  16 test and 9 validation variations, ``set_variation(k, split=)`` and ``reset(variation=k)``
  as on the real tasks; it can sleep per step, write a progress marker (for kill tests), inject a
  NaN into the state and fail chosen episodes.
* :func:`fake_expert` — the scripted policy for it (reads the privileged target).
* :class:`FakeEncoder` — an ``nn.Module`` with ``name``, ``embed_dim``, ``fingerprint`` and
  ``trainable``: a fixed Linear on mean-pooled pixels, or (``spatial=True``) the row and column
  profiles of the target channel; it counts its forward calls.
"""

from __future__ import annotations

import hashlib
import os
import time
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from mvp_tr.core.keys import NUM_VAL_VARIATIONS, NUM_VARIATIONS, RANDOM_VARIATION, SPLITS, variation_id

__all__ = ["FakeReachEnv", "fake_expert", "FakeEncoder"]

_DIM = 8
_CAP = 0.2  # per-step delta cap: episodes last ~4-7 steps
_REACH = 0.8  # the target's first two coordinates lie in [-_REACH, _REACH]


def _grid(k: int, split: str) -> tuple[float, float]:
    """Target (x, y) of variation k: a 4 x 4 grid (test), or the 3 x 3 points between (val)."""
    n, off = (4, 0.0) if split == "test" else (3, 0.2)
    i, j = divmod(k, n)
    return -0.6 + off + 0.4 * j, -0.6 + off + 0.4 * i


class FakeReachEnv(EnvBase):
    """A ReachBlock stand-in with the task layer's keys; no physics, no rendering library.

    The target is ``(x, y, 0, ..., 0)``; the state starts within 0.2 of zero and moves by the
    action (capped at 0.2 per step); success when every coordinate is within 0.08 of the target.
    Image channel 0 is black but for the target's pixel (255); channels 1 and 2 are shaded from
    the state, so consecutive frames differ.

    Args:
        cameras: camera names; each yields ``("observation","image",cam)`` uint8 ``[H,W,3]``.
        image_size: H = W of the frames.
        max_steps: episode step limit (``done`` is set at it).
        seed: seed of the reset generator.
        step_delay: seconds to sleep in every step (makes a recorder deterministically slow).
        marker: file rewritten at every reset/step with ``"<resets> <step>"`` so a test can tell
            where a recorder is.
        nan_at: ``(episode, step)`` — write NaN into the state of that reset count and step.
        fail_episodes: reset counts (1-based) at which the target is out of the expert's reach,
            so the episode ends unsuccessful.

    Example:
        >>> env = FakeReachEnv(image_size=8, max_steps=10)
        >>> td = env.rollout(10, fake_expert(env), break_when_any_done=True)
        >>> td["observation", "image", "wrist"].dtype, td["next", "success"][-1].item()
        (torch.uint8, True)
    """

    num_variations = NUM_VARIATIONS
    num_val_variations = NUM_VAL_VARIATIONS

    def __init__(self, *, cameras=("wrist",), image_size: int = 16, max_steps: int = 10, seed: int = 0,
                 step_delay: float = 0.0, marker: str | os.PathLike | None = None,
                 nan_at: tuple[int, int] | None = None, fail_episodes=()):
        super().__init__(batch_size=torch.Size([]))
        self.cameras = tuple(cameras)
        self.image_size = int(image_size)
        self.max_steps = int(max_steps)
        self.step_delay = float(step_delay)
        self.marker = Path(marker) if marker is not None else None
        self.nan_at = nan_at
        self.fail_episodes = set(fail_episodes)
        self.variation: int | None = None
        self.split = "test"
        self._gen = torch.Generator().manual_seed(seed)
        self.resets = 0
        self.t = 0
        self._state = torch.zeros(_DIM)
        self.target = torch.zeros(_DIM)
        h = self.image_size
        self.observation_spec = Composite(
            observation=Composite(
                image=Composite({c: Bounded(0, 255, shape=(h, h, 3), dtype=torch.uint8) for c in self.cameras}),
                state=Unbounded(shape=(_DIM,), dtype=torch.float32),
            ),
            variation=Unbounded(shape=(1,), dtype=torch.int64),
            success=Unbounded(shape=(1,), dtype=torch.bool),
        )
        self.action_spec = Bounded(-_CAP, _CAP, shape=(_DIM,), dtype=torch.float32)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32)

    # ------------------------------------------------------------------ task-layer surface
    def set_variation(self, k: int | None, split: str = "test") -> None:
        """Fix the next resets to variation ``k`` of ``split`` (a target on its grid), or ``None`` for random."""
        if split not in SPLITS:
            raise ValueError(f"split={split!r} is unknown; use one of {SPLITS}")
        n = self.num_variations if split == "test" else self.num_val_variations
        if k is not None and (isinstance(k, bool) or not isinstance(k, int) or not 0 <= k < n):
            raise ValueError(f"{split} variation {k!r} is out of range; use an int in [0, {n}) or None")
        self.variation, self.split = k, split

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self._gen.manual_seed(int(seed))

    def safety_counts(self) -> dict[str, int]:
        """No safety layer here: no interventions (the task envs' method, so batched evaluation works)."""
        return {}

    # ------------------------------------------------------------------ internals
    def _render(self, state: torch.Tensor, cam_i: int) -> torch.Tensor:
        h = self.image_size
        ramp = torch.linspace(0, 1, h)
        img = (state[1:3, None, None] * 40 + 128 + 20 * cam_i).expand(2, h, h).clone()  # [2,H,W]
        img = img + 30 * ramp[None, :, None] * torch.cos(state[3:5, None, None])
        img = img + 30 * ramp[None, None, :] * torch.sin(state[5:7, None, None])
        target = torch.zeros(1, h, h)
        ij = ((self.target[:2] + 1) / 2 * (h - 1)).round().long().clamp(0, h - 1)
        target[0, ij[1], ij[0]] = 255
        chw = torch.cat([target, img]).nan_to_num(0).clamp(0, 255).to(torch.uint8)  # [3,H,W]
        return chw.permute(1, 2, 0).contiguous()  # [H,W,3], the image key's layout

    def _obs(self, success: bool) -> TensorDict:
        images = {c: self._render(self._state, i) for i, c in enumerate(self.cameras)}
        var = RANDOM_VARIATION if self.variation is None else variation_id(self.variation, self.split)
        return TensorDict({
            "observation": {"image": images, "state": self._state.clone()},
            "variation": torch.tensor([var], dtype=torch.int64),
            "success": torch.tensor([success]),
        }, [])

    def _mark(self) -> None:
        if self.marker is not None:
            tmp = self.marker.with_suffix(".tmp")
            tmp.write_text(f"{self.resets} {self.t}")
            os.replace(tmp, self.marker)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if "variation" in kwargs:  # reset(variation=k[, split=...]), as on the real tasks
            self.set_variation(kwargs.pop("variation"), kwargs.pop("split", "test"))
        self.resets += 1
        self.t = 0
        self.target = torch.zeros(_DIM)
        if self.variation is None:
            self.target[:2] = (torch.rand(2, generator=self._gen) * 2 - 1) * _REACH
            self._state = (torch.rand(_DIM, generator=self._gen) * 2 - 1) * 0.2
        else:
            self.target[:2] = torch.tensor(_grid(self.variation, self.split))
            self._state = torch.zeros(_DIM)
        if self.resets in self.fail_episodes:
            self.target = self.target + 100.0
        out = self._obs(False)
        out.update({"done": torch.zeros(1, dtype=torch.bool), "terminated": torch.zeros(1, dtype=torch.bool)})
        self._mark()
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.step_delay:
            time.sleep(self.step_delay)
        self.t += 1
        action = tensordict["action"]
        action = torch.where(action.isfinite(), action, torch.zeros_like(action)).clamp(-_CAP, _CAP)
        self._state = self._state + action
        if self.nan_at is not None and (self.resets, self.t) == tuple(self.nan_at):
            self._state[2] = float("nan")
        dist = (self._state - self.target).abs().max()
        success = bool(dist < 0.08)
        done = success or self.t >= self.max_steps
        out = self._obs(success)
        out.update({"reward": torch.tensor([float(success)]), "done": torch.tensor([done]),
                    "terminated": torch.tensor([success])})
        self._mark()
        return out


def fake_expert(env: FakeReachEnv):
    """Scripted policy for :class:`FakeReachEnv`: step towards the privileged target.

    Example:
        >>> env = FakeReachEnv()
        >>> policy = fake_expert(env)
        >>> policy(env.reset())["action"].shape
        torch.Size([8])
    """
    def policy(td: TensorDictBase) -> TensorDictBase:
        delta = (env.target - td["observation", "state"]).clamp(-_CAP, _CAP)   # [8]
        td.set("action", delta.to(torch.float32))
        return td

    return policy


class FakeEncoder(nn.Module):
    """Frozen stand-in for ``encoders.create_encoder``: uint8 ``[...,3,H,W]`` -> float32 ``[...,D]``.

    Args:
        embed_dim: output width D.
        seed: seed of the fixed Linear(3 -> D); part of the fingerprint.
        name: encoder name (part of the fingerprint).
        delay: seconds to sleep per forward call (for kill tests).
        marker: file touched with the call count after every forward call.
        spatial: instead of mean-pooling, return image channel 0's column and row means
            (``embed_dim`` = 2 H; :class:`FakeReachEnv` draws its target there), so a policy on
            these features can find the target.

    Attributes:
        calls: number of forward calls; frames: number of images encoded.

    Example:
        >>> enc = FakeEncoder(embed_dim=4)
        >>> enc(torch.zeros(2, 5, 3, 8, 8, dtype=torch.uint8)).shape, enc.calls
        (torch.Size([2, 5, 4]), 1)
    """

    trainable = False

    def __init__(self, embed_dim: int = 6, *, seed: int = 0, name: str = "fake_pool", delay: float = 0.0,
                 marker: str | os.PathLike | None = None, spatial: bool = False):
        super().__init__()
        self.name = name
        self.spatial = bool(spatial)
        self.embed_dim = int(embed_dim)
        self.proj = nn.Linear(3, self.embed_dim)
        with torch.no_grad():
            g = torch.Generator().manual_seed(seed)
            self.proj.weight.copy_(torch.randn(self.embed_dim, 3, generator=g))
            self.proj.bias.copy_(torch.randn(self.embed_dim, generator=g))
        self.requires_grad_(False)
        self.fingerprint = hashlib.sha256(f"{name}|seed={seed}|{'profiles' if spatial else 'mean-pool'}/255|D={embed_dim}".encode()).hexdigest()
        self.delay = float(delay)
        self.marker = Path(marker) if marker is not None else None
        self.calls = 0
        self.frames = 0

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.dtype != torch.uint8 or images.shape[-3] != 3:
            raise ValueError(f"FakeEncoder expects uint8 [...,3,H,W] images, got {images.dtype} {tuple(images.shape)}")
        self.calls += 1
        self.frames += images[..., 0, 0, 0].numel()
        if self.delay:
            time.sleep(self.delay)
        if self.marker is not None:
            self.marker.write_text(str(self.calls))
        if self.spatial:
            x = images[..., 0, :, :].float() / 255.0             # [...,H,W]
            if 2 * x.shape[-1] != self.embed_dim:
                raise ValueError(f"FakeEncoder(spatial=True, embed_dim={self.embed_dim}) needs {self.embed_dim // 2} px "
                                 f"images, got {x.shape[-1]}")
            return torch.cat([x.mean(-2), x.mean(-1)], dim=-1)    # [...,2H]
        pooled = images.float().mean(dim=(-1, -2)) / 255.0   # [...,3]
        return self.proj(pooled)                               # [...,D]
