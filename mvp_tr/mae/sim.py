"""The project's own MAE (``mae_sim``): its schedule (:func:`mvp_tr.mae.config.mae_sim_config`), where it is
cached, whether a cached file finished it, and building it once (from the shipped build when the
package has one).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
from pathlib import Path

from mvp_tr.core import locks

__all__ = ["mae_sim_config_equal", "mae_sim_file", "mae_sim_info", "mae_sim_path", "SHIPPED_DIR", "shipped_record",
           "install_shipped"]


def _mae_sim_config():
    from mvp_tr.mae.config import mae_sim_config

    return mae_sim_config()


def mae_sim_file(cfg=None) -> Path:
    """Where the sim MAE is cached: ``<cache>/pretrained/mae_<arch>_sim<px>_<hash>.pth``.

    ``cfg``: another :class:`~mvp_tr.mae.engine.PretrainConfig` on rendered sim frames (a cell of
    ``recipes.scale preset=laptop``); default the sim default's. Equal configs share a file.

    Nothing is built. :func:`mae_sim_path` writes it only after a build ran its whole
    schedule (an unfinished file left by an older version is resumed to the end and replaced; see
    :func:`mae_sim_info`). The name carries a hash of the sim configuration, so a
    changed default names a new file.

    Example:
        >>> from mvp_tr.mae.sim import mae_sim_file
        >>> mae_sim_file().name  # doctest: +SKIP
        'mae_vit_tiny_sim112_3f2a9c1b0d.pth'
    """
    from mvp_tr.core.paths import cache_dir

    cfg = cfg if cfg is not None else _mae_sim_config()
    # progress/resume/logger never change the weights. time_limit_min does not change a finished
    # run either (the schedule is in epochs) but stays in the hash: caches made before builds always
    # ran to the end keep their name, so an unfinished one is found and resumed, not orphaned
    spec = {k: v for k, v in cfg.to_dict().items() if k not in ("progress", "resume", "logger")}
    spec["data"] = {k: v for k, v in spec["data"].items() if k != "num_workers"}
    blob = json.dumps(spec, sort_keys=True, default=str)
    tag = hashlib.sha256(blob.encode()).hexdigest()[:10]
    return cache_dir("pretrained") / f"mae_{cfg.model.arch}_sim{cfg.model.img_size}_{tag}.pth"


def mae_sim_config_equal(cfg) -> bool:
    """Whether pre-training config ``cfg`` makes the sim default's weights (the same cache file)."""
    return mae_sim_file(cfg) == mae_sim_file()


def _finished(epochs: float, steps: int, cfg) -> bool:
    return epochs >= cfg.epochs or (cfg.max_steps is not None and steps >= cfg.max_steps)


def mae_sim_info(path: str | os.PathLike | None = None, cfg=None) -> dict:
    """The sim default's schedule and what an export of it holds, from its ``.safetensors``
    header (no weights loaded, nothing built).

    Args:
        path: an export (default: :func:`mae_sim_file` of ``cfg``, the cached default).
        cfg: the schedule it is judged against (default: the sim default's).

    Returns:
        ``{"file", "arch", "img_size", "schedule_epochs", "exists", "finished", "description",
        "frames", "epochs", "steps"}``: ``arch`` is the registry family arch (``mae_vit_tiny``)
        at ``img_size`` px; ``exists`` is False (and the last four None) when the file or its
        ``.safetensors`` twin is missing or unreadable; ``finished`` says whether the export ran
        the schedule to its end.

    Example:
        >>> from mvp_tr.mae.sim import mae_sim_info
        >>> mae_sim_info()["finished"]  # doctest: +SKIP
        True
    """
    from safetensors import SafetensorError, safe_open

    cfg = cfg if cfg is not None else _mae_sim_config()
    path = Path(path) if path is not None else mae_sim_file(cfg)
    out = {"file": str(path), "arch": f"mae_{cfg.model.arch}", "img_size": cfg.model.img_size,
           "schedule_epochs": cfg.epochs, "exists": False, "finished": False, "description": None, "frames": None,
           "epochs": None, "steps": None}
    twin = path.with_suffix(".safetensors")
    if not path.exists() or not twin.exists():
        return out
    try:
        with safe_open(str(twin), framework="pt") as f:
            meta = json.loads((f.metadata() or {}).get("meta", "{}"))
        epochs, steps = float(meta["epochs"]), int(meta["steps"])
    except (SafetensorError, OSError, ValueError, KeyError, TypeError):
        return out
    return {**out, "exists": True, "finished": _finished(epochs, steps, cfg), "description": meta.get("description"),
            "frames": meta.get("frames"), "epochs": epochs, "steps": steps}


def mae_sim_path(progress: bool = True, cfg=None) -> Path:
    """The project's own MAE encoder (ViT-tiny/16, pre-trained on rendered sim frames), built once.

    On first use this installs the build the package ships (:mod:`mvp_tr.mae.shipped`: the same
    configuration, built once by ``python -m mvp_tr.mae.shipped --rebuild``, its sha256 checked),
    or, without one (``MVP_TR_BUILD_MAE_SIM=1``, another configuration), renders the sim frames and runs the sim default pre-training
    (``mvp_tr.mae.engine.mae_sim_config``) **to the end of its schedule** with a progress bar,
    then caches ``encoder.pth`` (+ ``.safetensors``) at :func:`mae_sim_file`. The
    configuration's ``time_limit_min`` is not applied here: a run cut short would make the default
    depend on how fast the machine was, so only a finished run is ever cached (a cached file that
    is not finished, left by an older version, is resumed to the end and replaced). An interrupted
    build resumes from its last checkpoint; concurrent callers wait on a file lock. The
    checkpoint's ``meta["description"]`` reads "pretrained here on N sim frames, E epochs";
    ``meta["img_size"]`` (112) and ``meta["pos_embed_shape"]`` (``[1, 50, 192]``) record its
    input size; ``encoders.create_encoder("mae_vit_tiny_112", weights=path)`` builds the ViT at
    the declared 112 px and resizes frames to it.

    Args:
        progress: show progress bars while building.
        cfg: another pre-training config on sim frames, built and cached the same way (default:
            the sim default's; ``recipes.scale preset=laptop`` passes its cells').

    Returns:
        Path of the cached ``encoder.pth``.

    Example:
        >>> from mvp_tr.mae.sim import mae_sim_path
        >>> path = mae_sim_path()  # doctest: +SKIP
        >>> path.name  # doctest: +SKIP
        'mae_vit_tiny_sim112_3f2a9c1b0d.pth'
    """
    import copy

    cfg = copy.deepcopy(cfg) if cfg is not None else _mae_sim_config()
    dest = mae_sim_file(cfg)
    if mae_sim_info(dest, cfg)["finished"]:
        return dest
    with locks.exclusive(dest.parent / f".{dest.stem}.lock", what=f"building the sim MAE {dest.name}"):
        if mae_sim_info(dest, cfg)["finished"]:
            return dest

        if install_shipped(dest) and mae_sim_info(dest, cfg)["finished"]:  # the package's own build
            rec = shipped_record()
            print(f"[mae_sim] the shipped build of this MAE ({rec['date']}, {rec['machine']}; sha256 "
                  f"{rec['sha256'][:12]}…) installed at {dest}; MVP_TR_BUILD_MAE_SIM=1 builds it here instead")
            return dest
        from mvp_tr.mae.engine import pretrain

        cfg.progress = progress
        cfg.time_limit_min = None  # the whole schedule, on any machine (see above)
        cfg.resume = "auto"        # an interrupted (or time-limited) build continues where it stopped
        # no DataLoader worker: spawned workers re-import the caller's __main__, which breaks scripts
        # without a main guard; crops are seeded per sample, so the result does not depend on it
        cfg.data.num_workers = 0
        run_dir = dest.parent / f"run_{dest.stem}"
        summary = pretrain(cfg, run_dir)
        if not _finished(summary["epochs"], summary["steps"], cfg):
            raise RuntimeError(f"the sim MAE build in {run_dir} stopped at {summary['epochs']} of {cfg.epochs} "
                               "epochs without an error; it was not cached")
        src = Path(summary["encoder"])
        for a, b in ((src.with_suffix(".safetensors"), dest.with_suffix(".safetensors")), (src, dest)):
            tmp = b.with_name(f".{b.name}.tmp")
            shutil.copyfile(a, tmp)
            os.replace(tmp, b)
    return dest


# ----------------------------------------------------------------------------- the shipped build
SHIPPED_DIR = Path(__file__).parent / "shipped"

SHIPPED_WEIGHTS = "mae_sim.safetensors"

SHIPPED_RECORD = "mae_sim.json"


def shipped_record() -> dict | None:
    """The record of the shipped build (``mae_sim.json``), or None when the package has none.

    Example:
        >>> rec = shipped_record()
        >>> rec is None or {"config_tag", "sha256", "command"} <= set(rec)
        True
    """
    path = SHIPPED_DIR / SHIPPED_RECORD
    if not path.is_file() or not (SHIPPED_DIR / SHIPPED_WEIGHTS).is_file():
        return None
    try:
        rec = json.loads(path.read_text())
    except ValueError:
        return None
    return rec if isinstance(rec, dict) else None


def shipped_tag(dest: Path) -> str:
    """The configuration hash in a cache file name ``mae_<arch>_sim<px>_<tag>.pth``."""
    return dest.stem.rpartition("_")[2]


def shipped_for(dest: str | os.PathLike) -> dict | None:
    """The shipped build's record when :func:`install_shipped` would use it for ``dest`` (a build of
    the configuration ``dest``'s name hashes, ``MVP_TR_BUILD_MAE_SIM`` unset), else None; the file's
    sha256 is checked only on installing."""
    rec = shipped_record()
    if rec is None or os.environ.get("MVP_TR_BUILD_MAE_SIM", "").strip() in ("1", "true", "yes"):
        return None
    return rec if rec.get("config_tag") == shipped_tag(Path(dest)) else None


def install_shipped(dest: str | os.PathLike) -> bool:
    """Install the shipped build at ``dest`` (the ``.pth`` and its ``.safetensors`` twin) when it is
    the build of the configuration ``dest``'s name hashes and its sha256 matches the record.

    Returns:
        True when installed; False (nothing written) when there is no shipped build, it is of
        another configuration, ``MVP_TR_BUILD_MAE_SIM=1`` is set, or the file fails its check
        (then the caller builds, as without it).
    """
    from mvp_tr.core.checkpoint import atomic_save, sha256_file

    dest = Path(dest)
    rec = shipped_for(dest)
    if rec is None:
        return False
    src = SHIPPED_DIR / SHIPPED_WEIGHTS
    if sha256_file(src) != rec.get("sha256"):
        print(f"[mae_sim] {src} does not match its recorded sha256: not used, building instead", file=sys.stderr)
        return False
    from safetensors import safe_open
    from safetensors.torch import load_file

    with safe_open(str(src), framework="pt") as f:
        meta = json.loads((f.metadata() or {}).get("meta", "{}"))
    dest.parent.mkdir(parents=True, exist_ok=True)
    twin = dest.with_suffix(".safetensors")
    tmp = twin.with_name(f".{twin.name}.tmp")
    shutil.copyfile(src, tmp)
    os.replace(tmp, twin)  # the twin first: a finished .pth always has it (as export_encoder writes them)
    atomic_save({"model": load_file(str(src)), "meta": meta}, dest)
    return True
