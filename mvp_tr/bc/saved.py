"""A trained policy on disk: ``model.safetensors`` (its weights) + ``config.json`` (the controller's
architecture, its camera, end to end or not, the weights' sha256 and the run's meta), the
``save_pretrained`` layout any tool can read; loading it back, and an old single-file ``policy.pt``
for one release."""

from __future__ import annotations

from pathlib import Path

from tensordict.nn import TensorDictModuleBase
from torch import nn

from mvp_tr.core import keys
from mvp_tr.core.checkpoint import (CheckpointError, atomic_write_text, load_state_dict_file, safe_load,
                                    save_state_dict_file, sha256_file, strict_load)
from mvp_tr.config import ControllerConfig
from mvp_tr.policy import controller_of, make_policy

POLICY_WEIGHTS, POLICY_CONFIG, LEGACY_POLICY = "model.safetensors", "config.json", "policy.pt"

__all__ = ['save_policy', 'load_policy', 'load_policy_weights', 'read_policy_config', 'policy_path', 'policy_sha256', 'checkpoint_meta']


def save_policy(folder: str | Path, policy: TensorDictModuleBase, **meta) -> Path:
    """Write a policy as ``folder/model.safetensors`` (its weights) and ``folder/config.json`` (the controller's
    architecture, its camera, whether it was trained end to end, the weights file's sha256 and ``meta``), each
    atomically, the config last: a folder is a policy once its config names the weights it holds (the
    ``save_pretrained`` layout, which any tool can read without this package). Returns the folder.

    Example:
        >>> import tempfile
        >>> from mvp_tr.policy import ControllerConfig, make_policy
        >>> folder = save_policy(tempfile.mkdtemp(), make_policy(ControllerConfig(feature_dim=4)), task="reach_block")
        >>> sorted(p.name for p in folder.iterdir()), read_policy_config(folder)["meta"]
        (['config.json', 'model.safetensors'], {'task': 'reach_block'})
    """
    import json

    folder = Path(folder)
    if folder.suffix == ".pt":
        raise ValueError(f"save_policy takes the policy's folder, not a file ({folder}): policies are "
                         f"{POLICY_WEIGHTS} + {POLICY_CONFIG} (use {folder.parent})")
    folder.mkdir(parents=True, exist_ok=True)
    ctrl = controller_of(policy)
    camera = policy.in_keys[0][-1] if isinstance(policy.in_keys[0], tuple) else keys.DEFAULT_CAMERA
    weights = save_state_dict_file(policy.state_dict(), folder / POLICY_WEIGHTS, key=None,
                                   metadata={"format": "pt", "mvp_tr": "policy"})
    config = {"controller": ctrl.cfg.to_dict(), "camera": camera,
              "end_to_end": keys.image_key(camera) in policy.in_keys, "weights": POLICY_WEIGHTS,
              "weights_sha256": sha256_file(weights), "meta": meta}
    atomic_write_text(json.dumps(config, indent=1, default=_plain) + "\n", folder / POLICY_CONFIG)
    return folder


def _plain(value):
    """JSON for the numbers and sequences that meta carries (numpy scalars, tuples, paths)."""
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, (Path, tuple, set)):
        return str(value) if isinstance(value, Path) else list(value)
    raise TypeError(f"policy meta holds a {type(value).__name__} ({value!r}), which is not plain data")


def policy_path(path: str | Path) -> Path:
    """The policy a path names: its folder (``config.json`` + ``model.safetensors``, or either file in it) or
    an old ``policy.pt``; CheckpointError when it is neither."""
    path = Path(path)
    if path.name in (POLICY_CONFIG, POLICY_WEIGHTS):
        path = path.parent
    if path.is_dir() and (path / POLICY_CONFIG).is_file():
        return path
    if path.is_dir() and (path / LEGACY_POLICY).is_file():
        return path / LEGACY_POLICY
    if path.is_file() and path.suffix == ".pt":
        return path
    raise CheckpointError(f"{path} is not a mvp_tr policy (a folder with {POLICY_CONFIG} and {POLICY_WEIGHTS}, "
                          "written by mvp_tr.bc.saved.save_policy)")


def policy_sha256(path: str | Path) -> str:
    """A policy's identity: the sha256 of its ``config.json`` (which records its weights' sha256), or of an old
    ``policy.pt``."""
    path = policy_path(path)
    return sha256_file(path / POLICY_CONFIG if path.is_dir() else path)


def _read(path: str | Path, *, weights: bool = True) -> dict:
    """``{"controller", "camera", "end_to_end", "meta"[, "state_dict"]}`` of a policy folder (or an old policy.pt,
    read with a warning for one release)."""
    import json
    import logging

    path = policy_path(path)
    if path.suffix == ".pt":
        logging.getLogger(__name__).warning(
            "%s is an old single-file policy (a torch pickle): it is read for this release only; re-save it with "
            "mvp_tr.bc.saved.save_policy(<folder>, load_policy(...), **meta) as %s + %s", path, POLICY_WEIGHTS, POLICY_CONFIG)
        ck = safe_load(path)
        if not isinstance(ck, dict) or "controller" not in ck or "state_dict" not in ck:
            raise CheckpointError(f"{path} is not a mvp_tr policy checkpoint (expected keys 'controller', "
                                  "'state_dict'; write it with mvp_tr.bc.saved.save_policy)")
        return ck
    try:
        ck = json.loads((path / POLICY_CONFIG).read_text())
    except (OSError, ValueError) as e:
        raise CheckpointError(f"cannot read {path / POLICY_CONFIG}: {e}") from None
    if not isinstance(ck, dict) or "controller" not in ck:
        raise CheckpointError(f"{path / POLICY_CONFIG} is not a mvp_tr policy config (no 'controller')")
    if weights:
        file = path / ck.get("weights", POLICY_WEIGHTS)
        if not file.is_file():
            raise CheckpointError(f"{path} has a {POLICY_CONFIG} but no {file.name}: an interrupted copy; copy the "
                                  "folder again")
        actual = sha256_file(file)
        if ck.get("weights_sha256") not in (None, actual):
            raise CheckpointError(f"{file} is not the weights {POLICY_CONFIG} was written with (sha256 {actual[:12]}…, "
                                  f"expected {ck['weights_sha256'][:12]}…): the folder mixes two saves; re-save it")
        ck["state_dict"] = load_state_dict_file(file)
    return ck


def read_policy_config(path: str | Path) -> dict:
    """A policy's ``controller``, ``camera``, ``end_to_end`` and ``meta``, without reading its weights."""
    return _read(path, weights=False)


def _saved_controller(ck: dict) -> dict:
    """The checkpoint's controller config; policies saved before ``normalize_features`` existed had it off."""
    return {"normalize_features": False, **ck["controller"]}


def load_policy_weights(policy: TensorDictModuleBase, path: str | Path) -> TensorDictModuleBase:
    """Load a saved policy's weights into an existing policy; a different architecture raises CheckpointError."""
    ck = _read(path)
    want = controller_of(policy).cfg.to_dict()
    saved = _saved_controller(ck)
    diff = {k: (saved.get(k), v) for k, v in want.items() if saved.get(k) != v}
    if diff:
        raise CheckpointError(f"policy {path} has another architecture: "
                              + ", ".join(f"{k}={a} (expected {b})" for k, (a, b) in diff.items()))
    strict_load(policy, ck["state_dict"], source=f"policy {path}")
    return policy


def load_policy(path: str | Path, *, encoder: nn.Module | None = None) -> TensorDictModuleBase:
    """Rebuild a policy from :func:`save_policy` output, its folder (pass the encoder for end-to-end ones)."""
    ck = _read(path)
    if ck.get("end_to_end") and encoder is None:
        raise ValueError(f"{path} was trained end to end on pixels: pass the encoder "
                         f"({ck['meta'].get('encoder', 'see its meta')}) to load_policy(..., encoder=...)")
    cfg = ControllerConfig(**_saved_controller(ck))
    policy = make_policy(cfg, camera=ck["camera"], encoder=encoder if ck.get("end_to_end") else None)
    strict_load(policy, ck["state_dict"], source=f"policy {path}")
    return policy.eval()


def checkpoint_meta(path: str | Path) -> dict:
    """The plain ``meta`` stored with a policy."""
    return dict(read_policy_config(path).get("meta", {}))
