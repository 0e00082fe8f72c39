"""The sim MAE as the project ships it: built once by the project's own command, recorded, installed.

Building the sim default (:func:`mvp_tr.mae.sim.mae_sim_path`) takes 5-40 minutes on a
2-core CPU, most of a first run. So the package carries one build of it, ``shipped/`` beside this
file: the encoder's ``.safetensors`` export (its weights and, in its header, the export's ``meta``)
and ``mae_sim.json``, the record of that build (its configuration hash, the sha256 of the file,
the command, the date and the machine it ran on).

:func:`install_shipped` puts it into the cache where a build would have written it, when it is the
build of exactly the sim configuration asked for (the cache file's name carries that
configuration's hash, so a changed default never picks up a stale file) and its sha256 matches the
record; otherwise nothing happens and the caller builds. ``MVP_TR_BUILD_MAE_SIM=1`` skips the
shipped file (build here, e.g. to check the recipe on your machine).

Rebuild and re-record it (one command; it runs the full schedule, renders the frames, and writes
``shipped/`` in the source tree)::

    python -m mvp_tr.mae.shipped --rebuild

A rebuild on another CPU gives other bits (float reductions differ between instruction sets), so
the record names the machine; the cache file name and the encoder's ``weights_id`` (its sha256)
say which build a result used.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
from pathlib import Path

from mvp_tr.mae.sim import SHIPPED_DIR, SHIPPED_RECORD, SHIPPED_WEIGHTS, shipped_tag, shipped_record

__all__ = ["rebuild", "ship"]


def rebuild(out_dir: str | os.PathLike = SHIPPED_DIR, *, progress: bool = True) -> dict:
    """Build the sim default here (its full schedule, ignoring any shipped or cached file)
    and write it with its record into ``out_dir``; returns the record."""
    from mvp_tr.core.paths import cache_dir
    from mvp_tr.mae.sim import mae_sim_file, mae_sim_path

    dest = mae_sim_file()
    for p in (dest, dest.with_suffix(".safetensors")):
        p.unlink(missing_ok=True)
    run = cache_dir("pretrained") / f"run_{dest.stem}"
    if run.exists():
        shutil.rmtree(run)  # a fresh schedule, not a resume of an older one
    os.environ["MVP_TR_BUILD_MAE_SIM"] = "1"
    try:
        path = mae_sim_path(progress=progress)
    finally:
        os.environ.pop("MVP_TR_BUILD_MAE_SIM", None)
    return ship(path, out_dir)


def ship(built: str | os.PathLike, out_dir: str | os.PathLike = SHIPPED_DIR) -> dict:
    """Copy a finished build of the sim default (its cache ``.pth``; the ``.safetensors`` twin
    is what is shipped) into ``out_dir`` with its record; returns the record.

    Raises:
        ValueError: ``built`` is not a finished build of today's sim default.
    """
    import datetime

    import torch

    from mvp_tr.core.checkpoint import sha256_file
    from mvp_tr.core.runtime import usable_cpus
    from mvp_tr.mae.sim import mae_sim_file, mae_sim_info

    built = Path(built)
    if built.name != mae_sim_file().name or not mae_sim_info(built)["finished"]:
        raise ValueError(f"{built} is not a finished build of the sim default ({mae_sim_file().name})")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(built.with_suffix(".safetensors"), out / SHIPPED_WEIGHTS)
    rec = {"config_tag": shipped_tag(built), "cache_name": built.name, "sha256": sha256_file(out / SHIPPED_WEIGHTS),
           "command": "python -m mvp_tr.mae.shipped --rebuild",
           "date": datetime.date.today().isoformat(), "machine": _cpu_model(), "cpus": usable_cpus(),
           "python": platform.python_version(), "torch": torch.__version__}
    (out / SHIPPED_RECORD).write_text(json.dumps(rec, indent=2) + "\n")
    return rec


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.partition(":")[2].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(prog="python -m mvp_tr.mae.shipped",
                                 description="Show, or rebuild and re-record, the sim MAE the package ships.")
    ap.add_argument("--rebuild", action="store_true", help="build the sim default here and write shipped/")
    ap.add_argument("--out", default=str(SHIPPED_DIR), help="where to write it (default: the package's shipped/)")
    args = ap.parse_args()
    print(json.dumps(rebuild(args.out) if args.rebuild else shipped_record(), indent=2))
