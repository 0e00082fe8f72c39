"""``python -m encoders list [--family F]``: the registered encoders as a table.

Columns: name, family, parameters (counted on the meta device, nothing is allocated), embed_dim,
input size, licence, whether the published weights are present in the local cache, aliases.
"""

from __future__ import annotations

import argparse
import sys

import torch

from . import get_cfg, list_aliases, list_encoders
from .registry import get_entry
from .weights import published_cache_path


def count_parameters(name: str) -> int:
    """Parameter count of an entry's backbone, built on the meta device (no memory, no init cost)."""
    entry = get_entry(name)
    try:
        with torch.device("meta"):
            m = entry.build(entry.cfg, entry.cfg.feature)
    except (RuntimeError, NotImplementedError, TypeError):  # a builder that cannot run on meta
        m = entry.build(entry.cfg, entry.cfg.feature)
    return sum(p.numel() for p in m.parameters())


def table(family: str | None = None) -> list[list[str]]:
    """Rows of the ``list`` table (header first)."""
    aliases: dict[str, list[str]] = {}
    for a, n in list_aliases().items():
        aliases.setdefault(n, []).append(a)
    rows = [["name", "family", "params", "embed_dim", "input", "licence", "published", "aliases"]]
    for n in list_encoders(family):
        c = get_cfg(n)
        if not c.has_published:
            local = "n/a"
        else:
            local = "present" if published_cache_path(c).exists() else "missing"
        rows.append([n, c.family, f"{count_parameters(n) / 1e6:.1f}M", str(c.embed_dim), str(c.input_size), c.licence,
                     local, ",".join(aliases.get(n, []))])
    return rows


def main(argv: list[str] | None = None) -> int:
    """CLI entry point.

    Example:
        >>> main(["list", "--family", "scratch"])  # doctest: +SKIP
    """
    p = argparse.ArgumentParser(prog="python -m encoders", description="encoder registry")
    sub = p.add_subparsers(dest="cmd", required=True)
    ls = sub.add_parser("list", help="print the registered encoders")
    ls.add_argument("--family", default=None)
    args = p.parse_args(argv)
    if args.cmd == "list":
        try:
            rows = table(args.family)
        except ValueError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
        for i, r in enumerate(rows):
            print("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip())
            if i == 0:
                print("  ".join("-" * w for w in widths))
    return 0


if __name__ == "__main__":
    sys.exit(main())
