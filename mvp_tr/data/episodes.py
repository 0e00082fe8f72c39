"""Demonstrations on disk: one memmap TensorDict per episode, published atomically.

Layout of a dataset folder (details and guarantees in ``docs/data.md``)::

    root/
      meta.json                  dataset metadata + counts, rewritten atomically after every episode
      .writer.lock               flock held by the one EpisodeWriter open on root
      episode_000000/            one complete episode, made visible by os.rename
        manifest.json            length, schema, sha256 + size of every file below
        data/<key>.memmap        raw tensor bytes of the TED rollout [T] without any image, one file per key
        frames/<key>.memmap      the camera frames [T+1]: root images + the final frame
      .partial-episode_000007-*  an episode being written (removed when a writer next opens root)
      quarantine/                episodes that failed verification, with the reason

Images are stored once, channels first (``[T+1,3,H,W]``, the encoders' input and the layout of
every dataset written so far): ``("observation","image",c)`` of an episode is ``frames[:-1]`` and
``("next","observation","image",c)`` is ``frames[1:]``, both seen as ``[T,H,W,3]`` (the key's layout,
torchrl's) through a permuted view of one memmap, no copy. The writer takes ``[T,H,W,3]``.
Loading maps every file copy-on-write (``torch.from_file(shared=False)``) from the manifest,
so reading never changes the dataset and never unpickles anything.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import logging
import os
from pathlib import Path

import torch
from tensordict import MemoryMappedTensor, TensorDict, TensorDictBase
from tqdm.auto import tqdm

from mvp_tr.core import keys as K
from mvp_tr.core.checkpoint import atomic_write_text

from mvp_tr.data.storage import FORMAT, LOCK, MANIFEST, META, EpisodeRejected, check_episode_dir, key_from_str, map_tensor, meta_counts, published_episodes, quarantine, read_json, episode_name

from .writer import EpisodeWriter, require_episode_space

__all__ = ["EpisodeDataset", "collect_demos", "check_demos"]

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- reader
class EpisodeDataset:
    """Read-only view of a dataset folder written by :class:`EpisodeWriter`.

    Every complete episode is checked against its manifest at open: file list, sizes and, with
    ``verify=True`` (default), the sha256 of every file (~2 ms/MB here: 20 demos of 50 steps of
    224² wrist frames take ~0.3 s); dtypes and shapes must fit the episode length. A failing episode is moved to ``root/quarantine/`` with a log line and
    the others load. Tensors are copy-on-write memmaps: in-place edits never reach the disk.

    Args:
        root: dataset folder.
        verify: hash every file (True) or only check names and sizes (False).
        num_episodes: use only the first ``num_episodes`` episodes (by index).

    Attributes:
        root, meta (counts from disk), num_frames, fingerprint (sha256 over the manifests, so it
        covers every byte without re-hashing pixels), episode_fingerprints (one sha256 per
        episode manifest), episode_ids (on-disk indices).

    Example:
        >>> import tempfile
        >>> from mvp_tr.testing import FakeReachEnv, fake_expert
        >>> env, root = FakeReachEnv(image_size=8), tempfile.mkdtemp()
        >>> with EpisodeWriter(root) as w:
        ...     _ = [w.add(env.rollout(10, fake_expert(env), break_when_any_done=True)) for _ in range(2)]
        >>> ds = EpisodeDataset(root)
        >>> len(ds), ds.frames()["episode"].unique().tolist()
        (2, [0, 1])
    """

    def __init__(self, root: str | os.PathLike, *, verify: bool = True, num_episodes: int | None = None):
        self.root = Path(root)
        if not (self.root / META).is_file():
            raise ValueError(f"{self.root} holds no episode dataset (no {META}); record one with "
                             "`python -m recipes.collect task=<task> demos=<n>` or pass the right folder")
        meta = read_json(self.root / META)
        if meta.get("format") != FORMAT:
            raise ValueError(f"{self.root / META} has format {meta.get('format')!r}, expected {FORMAT!r}")
        self._manifests: list[tuple[int, dict, bytes]] = []
        quarantined = False
        for index, ep_dir in published_episodes(self.root).items():
            try:
                raw = (ep_dir / MANIFEST).read_bytes()
                manifest = json.loads(raw)
                why = check_episode_dir(ep_dir, manifest, verify)
            except (OSError, ValueError, KeyError, TypeError) as e:
                why = f"unreadable manifest or files ({type(e).__name__}: {e})"
            if why is not None:
                quarantine(self.root, ep_dir, why)
                quarantined = True
                continue
            self._manifests.append((index, manifest, raw))
        lengths = {i: int(m["length"]) for i, m, _ in self._manifests}
        counts = meta_counts(lengths)
        if any(meta.get(k) != v for k, v in counts.items()):
            stale = {k: meta.get(k) for k in counts}
            meta.update(counts)
            if self._rewrite_meta(meta) and not quarantined:     # no writer is mid-episode
                log.warning("%s said %s but the folder holds %s; rewrote it", self.root / META, stale, counts)
        if num_episodes is not None:
            if not isinstance(num_episodes, int) or num_episodes < 0:
                raise ValueError(f"num_episodes must be a non-negative int, got {num_episodes!r}")
            if num_episodes > len(self._manifests):
                raise ValueError(f"{self.root} holds {len(self._manifests)} episodes, {num_episodes} asked for; "
                                 "collect more with collect_demos or recipes.collect demos=<n>")
            self._manifests = self._manifests[:num_episodes]
        self.meta = {**meta, **meta_counts({i: int(m["length"]) for i, m, _ in self._manifests})}
        self.episode_ids = [i for i, _, _ in self._manifests]
        self.lengths = [int(m["length"]) for _, m, _ in self._manifests]
        self.num_frames = int(sum(self.lengths))
        # one episode's fingerprint covers its bytes (its manifest hashes every file), whatever else
        # the folder holds: the feature cache keys its per-episode entries by it
        self.episode_fingerprints = [hashlib.sha256(raw).hexdigest() for _, _, raw in self._manifests]
        h = hashlib.sha256(FORMAT.encode())
        for fp in self.episode_fingerprints:
            h.update(bytes.fromhex(fp))
        self.fingerprint = h.hexdigest()
        self._cache: dict[int, tuple[TensorDict, TensorDict]] = {}

    def _rewrite_meta(self, meta: dict) -> bool:
        """Rewrite meta.json with disk counts unless a writer holds the folder (it will); True if done."""
        try:
            fd = os.open(self.root / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError:
            return False
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            atomic_write_text(json.dumps(meta, indent=1, sort_keys=True), self.root / META)
            return True
        except OSError:
            return False
        finally:
            os.close(fd)

    def __len__(self) -> int:
        return len(self._manifests)

    def __repr__(self) -> str:
        return f"EpisodeDataset({str(self.root)!r}, episodes={len(self)}, frames={self.num_frames})"

    def _load(self, i: int) -> tuple[TensorDict, TensorDict]:
        if not isinstance(i, int) or not -len(self) <= i < len(self):
            raise IndexError(f"episode {i!r} out of range for a dataset of {len(self)} episodes")
        i %= len(self)
        if i not in self._cache:
            index, manifest, _ = self._manifests[i]
            ep_dir = self.root / episode_name(index)
            T = int(manifest["length"])
            parts = {"data": TensorDict({}, [T]), "frames": TensorDict({}, [T + 1])}
            for rel, entry in manifest["files"].items():
                if "key" in entry:
                    parts[rel.split("/", 1)[0]].set(key_from_str(entry["key"]), map_tensor(ep_dir / rel, entry))
            self._cache[i] = (parts["data"], parts["frames"])
        return self._cache[i]

    @property
    def cameras(self) -> list[str]:
        """Camera names stored in the dataset."""
        return list(self.meta.get("cameras", []))

    def episode(self, i: int) -> TensorDict:
        """Episode ``i`` (position, 0..len-1) in TED layout ``[T]``, memmap-backed.

        Root and next images are the views ``frames[:-1]`` and ``frames[1:]`` of one memmap, uint8
        ``[T,H,W,3]`` (the env's layout; stored ``[T+1,3,H,W]``).
        """
        data, frames = self._load(i)
        out = data.copy()                                        # shallow: new structure, same memmaps
        for key, f in frames.items(True, True):                  # f: [T+1,3,H,W] on disk
            hwc = MemoryMappedTensor(f.permute(0, 2, 3, 1))      # [T+1,H,W,3]: a view, still memmap-backed
            hwc.filename = getattr(f, "filename", None)
            out.set(key, hwc[:-1])
            out.set(K.next_key(key), hwc[1:])
        return out

    def images(self, i: int, camera: str = K.DEFAULT_CAMERA) -> torch.Tensor:
        """All ``T+1`` frames of camera ``camera`` in episode ``i``: uint8 ``[T+1,3,H,W]`` memmap, as stored
        (channels first, the encoders' input; :meth:`episode` shows them ``[T,H,W,3]``)."""
        _, frames = self._load(i)
        key = K.image_key(camera)
        if key not in frames.keys(True, True):
            raise KeyError(f"camera {camera!r} is not in {self.root} (cameras: {self.cameras})")
        return frames[key]

    def _default_keys(self) -> list:
        data, _ = self._load(0)
        return list(data.keys(True, True))

    def frames(self, keys=None) -> TensorDict:
        """All steps of all episodes concatenated: a TensorDict ``[N]`` with ``"episode"`` and ``"step"``.

        Args:
            keys: keys to include. ``None`` means every non-image key (state, action, done, ...),
                which is small and is gathered into memory. Image keys are included only when
                listed here; they are then copied (N x H x W x 3 bytes): for pixel training on
                large datasets prefer :meth:`gather` on sampled indices.
        """
        if len(self) == 0:
            raise ValueError(f"{self.root} holds no complete episodes")
        keys = self._default_keys() if keys is None else list(keys)
        parts = []
        for pos in range(len(self)):
            td = self.episode(pos).select(*keys)
            T = td.batch_size[0]
            td.set(K.EPISODE, torch.full((T,), pos, dtype=torch.int64))
            td.set(K.STEP, torch.arange(T, dtype=torch.int64))
            parts.append(td)
        return torch.cat(parts)

    def gather(self, index: torch.Tensor, keys=None) -> TensorDict:
        """Frames at flat indices ``index`` (into ``frames()``) without touching any other frame.

        Args:
            index: int64 ``[B]`` in ``[0, num_frames)``.
            keys: as in :meth:`frames`, but image keys are cheap here (only B frames are read).
        """
        index = torch.as_tensor(index, dtype=torch.int64).reshape(-1)
        if index.numel() == 0:
            raise ValueError("gather needs at least one frame index")
        if index.min() < 0 or index.max() >= self.num_frames:
            raise IndexError(f"frame indices must lie in [0, {self.num_frames}), got [{index.min()}, {index.max()}]")
        starts = torch.tensor([0, *self.lengths], dtype=torch.int64).cumsum(0)   # [E+1]
        ep = torch.searchsorted(starts, index, right=True) - 1                   # [B]
        keys = self._default_keys() if keys is None else list(keys)
        parts, order = [], []
        for pos in ep.unique().tolist():
            sel = (ep == pos).nonzero().squeeze(-1)
            td = self.episode(pos).select(*keys)[index[sel] - starts[pos]]
            td.set(K.EPISODE, torch.full((len(sel),), pos, dtype=torch.int64))
            td.set(K.STEP, index[sel] - starts[pos])
            parts.append(td)
            order.append(sel)
        out = torch.cat(parts)
        return out[torch.cat(order).argsort()]


# ----------------------------------------------------------------------------- collection
def check_demos(n) -> int:
    """Validate a number of demonstrations: a positive int, else one clear ValueError."""
    if isinstance(n, bool) or not isinstance(n, int) or n <= 0:
        raise ValueError(f"demos must be a positive number of episodes, got {n!r}: pass e.g. demos=20")
    return n


def _num_envs(env) -> int:
    """1 for an unbatched env, N for a batch ``[N]``; other batch shapes are refused."""
    shape = tuple(env.batch_size)
    if len(shape) > 1:
        raise ValueError(f"collect_demos needs an env with batch size [] or [N], got {list(shape)}")
    return shape[0] if shape else 1


def _round(env, policy, max_steps: int) -> list[TensorDictBase]:
    """One rollout of every copy of ``env`` from a reset: each copy's episode, cut at its first done."""
    with torch.no_grad():
        if not env.batch_size:
            return [env.rollout(max_steps, policy, break_when_any_done=True, auto_reset=True)]
        td = env.rollout(max_steps, policy, break_when_any_done=False, break_when_all_done=True,
                         auto_reset=True)  # [N, T]; a copy done early is reset and its later steps dropped
    done = td["next", K.DONE].reshape(td.shape[0], td.shape[1])  # [N, T]
    ends = [int(d.nonzero()[0]) + 1 if d.any() else td.shape[1] for d in done]
    return [td[i, :end].clone() for i, end in enumerate(ends)]


ATTEMPTS_PER_SEED = 1_000_000
ATTEMPT_SEEDS = f"seed*{ATTEMPTS_PER_SEED}+attempt"  # recorded in meta.json


def attempt_seed(seed: int, attempt: int) -> int:
    """The env seed of attempt ``attempt`` of a collection seeded with ``seed``.

    Seeds ``seed + attempt`` would make seed 1's demos seed 0's shifted by one episode (79 of 80
    shared); spacing the seeds keeps every seed's demos its own while seed 0 keeps 0, 1, 2, ...
    """
    if not 0 <= attempt < ATTEMPTS_PER_SEED:
        raise ValueError(f"attempt {attempt} is outside [0, {ATTEMPTS_PER_SEED}) for one seed")
    return seed * ATTEMPTS_PER_SEED + attempt


def _existing_meta(root) -> dict:
    path = Path(root) / "meta.json"
    try:
        return json.loads(path.read_text()) if path.exists() else {}
    except ValueError:
        return {}


def collect_demos(env, policy, root: str | os.PathLike, n: int, *, max_steps: int | None = None,
                  only_success: bool = True, progress: bool = True, max_attempts: int | None = None,
                  seed: int | None = None, meta: dict | None = None) -> EpisodeDataset:
    """Record expert episodes into ``root`` until it holds ``n`` complete (successful) episodes.

    Existing episodes are reused; a killed run resumes where it stopped. With ``seed``, attempt
    ``a`` (counted across runs in ``meta.json``) runs after ``env.set_seed(attempt_seed(seed, a))``
    (``seed * 1_000_000 + a``: two seeds never share an attempt, and seed 0's attempts are 0, 1, ...),
    so the dataset is the same whether it was collected in one go or in several interrupted runs.

    A batched env (batch size ``[N]``, e.g. ``tasks.make_env(name, num_envs=N, expert_actions=True)``
    with ``policy=copy_expert_action``) records N episodes per round: the round starting at
    attempt ``a`` runs after ``env.set_seed(attempt_seed(seed, a))`` (torchrl seeds the workers from it in turn)
    until every worker is done; each worker's episode ends at its first done step. Its dataset is
    reproducible for the same N (kept in ``meta.json`` as ``num_envs``), not equal to the serial one.

    Args:
        env: a torchrl env with the task keys (``tasks.make_env(...)``).
        policy: the expert for ``env.rollout`` (``tasks.expert(name)(env)``).
        root: dataset folder.
        n: number of episodes wanted (> 0).
        max_steps: rollout step limit; defaults to ``env.max_steps``.
        only_success: keep only episodes with ``("next","success")`` set at some step.
        progress: show a tqdm bar.
        max_attempts: rollouts allowed in this call; default ``3 * missing + 10``.
        seed: base seed for per-attempt env seeding (None: leave the env's RNG alone).
        meta: dataset metadata for :class:`EpisodeWriter` (``task``, ``cameras`` ...).

    Returns:
        ``EpisodeDataset(root, num_episodes=n)`` (the first n episodes).

    Example:
        >>> import tempfile
        >>> from mvp_tr.testing import FakeReachEnv, fake_expert
        >>> env = FakeReachEnv(image_size=8)
        >>> len(collect_demos(env, fake_expert(env), tempfile.mkdtemp(), 3, progress=False))
        3
    """
    n = check_demos(n)
    max_steps = max_steps if max_steps is not None else getattr(env, "max_steps", None)
    if not isinstance(max_steps, int) or max_steps <= 0:
        raise ValueError(f"max_steps must be a positive int (the env has no max_steps), got {max_steps!r}")
    require_episode_space(env, root, n - len(published_episodes(Path(root))), max_steps)   # NoSpace before any rollout
    if max_attempts is not None and (isinstance(max_attempts, bool) or not isinstance(max_attempts, int)
                                     or max_attempts <= 0):
        raise ValueError(f"max_attempts must be a positive int or None, got {max_attempts!r}")
    num_envs = _num_envs(env)
    meta = {"only_success": only_success, "max_steps": max_steps, **(meta or {})}
    if num_envs > 1:
        meta["num_envs"] = num_envs
    if seed is not None:
        meta["seed"] = seed
        meta["attempt_seeds"] = ATTEMPT_SEEDS
        stored = _existing_meta(root)
        if stored.get("seed") not in (None, 0) and stored.get("num_episodes") and "attempt_seeds" not in stored:
            raise ValueError(f"{root} was collected with per-attempt seeds seed + attempt, so seed {stored['seed']} "
                             "shares its episodes with the neighbouring seeds: delete the folder and run again")
    # wait=True: a second job on the folder waits for the first, then reuses its episodes
    with EpisodeWriter(root, meta=meta, wait=True) as writer:
        missing = n - len(writer)
        budget = max_attempts if max_attempts is not None else 3 * missing + 10
        attempt = int(writer.meta.get("attempts", 0))
        tries = rejected = 0
        with tqdm(total=n, initial=min(len(writer), n), disable=not progress, unit="ep",
                  desc=f"demos {Path(root).name}") as bar:
            while len(writer) < n:
                if tries >= budget:
                    raise RuntimeError(
                        f"only {len(writer)} of {n} demos in {root} after {tries} rollouts ({rejected} "
                        "unsuccessful or rejected): check the expert/task or raise max_attempts")
                if seed is not None:
                    env.set_seed(attempt_seed(seed, attempt))
                for td in _round(env, policy, max_steps):
                    if len(writer) >= n:
                        break
                    tries += 1
                    attempt += 1
                    ok = True
                    if only_success:
                        if K.NEXT_SUCCESS not in td.keys(True, True):
                            raise ValueError("only_success=True needs ('next', 'success') in the rollout; "
                                             "the env does not write it (pass only_success=False)")
                        ok = bool(td[K.NEXT_SUCCESS].any())
                    if ok:
                        try:
                            writer.add(td)
                            bar.update(1)
                        except EpisodeRejected as e:
                            log.warning("attempt %d: %s", attempt - 1, e.reason)
                            ok = False
                    rejected += not ok
                writer.update_meta(attempts=attempt)
                bar.set_postfix(rollouts=tries, kept=f"{(tries - rejected) / tries:.0%}")
    return EpisodeDataset(root, num_episodes=n)
