"""A tiny, fast torchrl task with the project's keys, for testing the library without MuJoCo.

A point in the plane must reach a target. The 16x16 image shows the target as a bright pixel, so
the policy needs the image (target) and the state (own position). Variations put the target on a
4x4 grid; random resets sample it uniformly. Joint-space shapes match the xArm7 (8-d state/action).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from mvp_tr.core import keys

SIZE = 16


class PointReachEnv(EnvBase):
    num_variations = 16

    def __init__(self, max_steps: int = 12, cap: float = 0.25, seed: int = 0):
        super().__init__(batch_size=torch.Size([]))
        self.max_steps, self.cap = max_steps, cap
        self._variation = None
        self.observation_spec = Composite({
            keys.image_key("wrist"): Bounded(0, 255, shape=(3, SIZE, SIZE), dtype=torch.uint8),
            keys.STATE: Unbounded(shape=(8,)),
            keys.VARIATION: Unbounded(shape=(1,), dtype=torch.int64),
        })
        self.action_spec = Bounded(-cap, cap, shape=(8,))
        self.reward_spec = Unbounded(shape=(1,))
        self.full_done_spec = Composite({k: Categorical(2, shape=(1,), dtype=torch.bool)
                                         for k in ("done", "terminated", "truncated", "success")})
        self.set_seed(seed)

    def set_variation(self, k):
        if k is not None and not (isinstance(k, int) and 0 <= k < 16):
            raise ValueError(f"variation must be in [0, 16) or None, got {k!r}")
        self._variation = k

    def _set_seed(self, seed):
        self.rng = torch.Generator().manual_seed(int(seed or 0))

    def _image(self):
        img = torch.zeros(3, SIZE, SIZE, dtype=torch.uint8)
        ij = ((self.target + 1) / 2 * (SIZE - 1)).round().long().clamp(0, SIZE - 1)
        img[:, ij[1], ij[0]] = 255
        return img

    def _obs(self, done=False, success=False):
        state = torch.zeros(8)
        state[:2] = self.pos
        v = -1 if self._variation is None else self._variation
        return TensorDict({keys.image_key("wrist"): self._image(), keys.STATE: state,
                           keys.VARIATION: torch.tensor([v]), "reward": torch.tensor([float(success)]),
                           "done": torch.tensor([done]), "terminated": torch.tensor([success]),
                           "truncated": torch.tensor([done and not success]), "success": torch.tensor([success])}, [])

    def _reset(self, td=None):
        if self._variation is None:
            self.target = torch.rand(2, generator=self.rng) * 1.6 - 0.8
        else:
            i, j = divmod(self._variation, 4)
            self.target = torch.tensor([-0.6 + 0.4 * j, -0.6 + 0.4 * i])
        self.pos = torch.rand(2, generator=self.rng) * 0.2 - 0.1
        self.t = 0
        return self._obs()

    def _step(self, td):
        a = td["action"]
        if not torch.isfinite(a).all():
            a = torch.zeros(8)
        self.pos = self.pos + a[:2].clamp(-self.cap, self.cap)
        self.t += 1
        success = bool((self.pos - self.target).norm() < 0.08)
        return self._obs(done=success or self.t >= self.max_steps, success=success)


class PointExpert(nn.Module):
    def __init__(self, env: PointReachEnv):
        super().__init__()
        self.env = env

    def forward(self, td):
        a = torch.zeros(8)
        a[:2] = (self.env.target - self.env.pos).clamp(-self.env.cap, self.env.cap)
        td["action"] = a
        return td


class PixelEncoder(nn.Module):
    """Frozen stand-in encoder with the Encoder attributes the library reads."""

    embed_dim = 2 * SIZE
    trainable = False

    def __init__(self, name="fake_encoder"):
        super().__init__()
        self.name, self.weights_id, self.weights_description = name, "none", "fixed projection"
        self.fingerprint = name
        self.calls = 0

    def forward(self, images):  # uint8 [..., 3, H, W] -> [..., 2*SIZE] row/col intensity profiles
        self.calls += 1
        x = images.float()[..., 0, :, :] / 255.0
        return torch.cat([x.sum(-2), x.sum(-1)], dim=-1)
