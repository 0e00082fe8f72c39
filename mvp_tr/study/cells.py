"""Studies as cells: many compare runs, resumable.

A study is a grid of cells; each cell is one :func:`mvp_tr.study.compare.run_compare` call (one task,
demo count and seed, every encoder evaluated at each variation in turn) that writes its own
``results.json``. :func:`run_cells` runs a grid resumably: a cell whose ``results.json`` carries
the same ``config_hash`` is not recomputed, a cell that raises is recorded and the others go on.
The cells are pooled by :func:`mvp_tr.results.groups.aggregate`.
"""

from __future__ import annotations

import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from mvp_tr.results.document import run_hash


__all__ = ['Cell', 'run_cells']


@dataclass
class Cell:
    """One run of a study: its folder and the full config that determines its result."""

    name: str
    run_dir: Path
    config: dict

    @property
    def hash(self) -> str:
        """:func:`run_hash` of the config: for a compare cell, what ``results.json`` records."""
        return run_hash(self.config)

    def is_done(self) -> bool:
        """True if ``run_dir/results.json`` exists and was made from this very config (a damaged
        one of this config: UserError, :func:`mvp_tr.results.folder.finished`)."""
        from mvp_tr.results.folder import finished

        return finished(self.run_dir, self.hash) is not None


def run_cells(cells: Sequence[Cell], run: Callable[[Cell], object], *,
              echo: Callable[[str], None] = print) -> dict[str, list]:
    """Run every cell not already done; a cell that raises is recorded, the others still run.

    ``run(cell)`` must write ``cell.run_dir/results.json`` with ``"config_hash": cell.hash``.
    ``KeyboardInterrupt`` stops the study (what finished stays finished; rerun to resume).

    Returns:
        ``{"done": [names], "skipped": [names already done], "failed": [(name, message)]}``.
    """
    out: dict[str, list] = {"done": [], "skipped": [], "failed": []}
    for i, cell in enumerate(cells, 1):
        if cell.is_done():
            echo(f"[study] {i}/{len(cells)} {cell.name}: done before (same config), skipped")
            out["skipped"].append(cell.name)
            continue
        echo(f"[study] {i}/{len(cells)} {cell.name}: running in {cell.run_dir}")
        t0 = time.perf_counter()
        try:
            run(cell)
        except Exception as e:  # noqa: BLE001  (one crashed cell must not stop the sweep)
            msg = f"{type(e).__name__}: {e}"
            Path(cell.run_dir).mkdir(parents=True, exist_ok=True)
            (Path(cell.run_dir) / "error.txt").write_text(traceback.format_exc())
            echo(f"[study] {cell.name} FAILED ({msg}); traceback in {Path(cell.run_dir) / 'error.txt'}")
            out["failed"].append((cell.name, msg))
            continue
        if not cell.is_done():
            out["failed"].append((cell.name, "finished without a results.json of its config"))
            continue
        echo(f"[study] {cell.name}: {time.perf_counter() - t0:.0f} s")
        out["done"].append(cell.name)
    if out["failed"]:
        echo(f"[study] {len(out['failed'])} of {len(cells)} cells failed:")
        for name, msg in out["failed"]:
            echo(f"  - {name}: {msg}")
    return out
