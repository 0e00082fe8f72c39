"""Runs pooled over seeds: the ``results.json`` of any set of runs, grouped and compared seed by seed.

:func:`load_results` reads (and checks) every ``results.json`` under the given paths;
:func:`aggregate` groups the runs that differ only in their seed, and within a group each encoder
gets the pooled rate over seeds x variations with a seed-level interval, per-seed rates, and a paired
comparison with the group's best encoder, seed by seed (:mod:`mvp_tr.stats`: the seed is the unit
that was trained).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from mvp_tr.core.errors import UserError
from mvp_tr.results.document import config_hash, is_bound, is_random_weights, read_results
from mvp_tr.stats import cluster_bootstrap, paired_difference

__all__ = ['load_results', 'Group', 'aggregate', 'group_key', 'ROOM_POINTS', 'SATURATED', 'FLOORED']

#: what a task needs to rank encoders: the bound leads the random-weight ViT by at least this much
#: success, and neither every visual model is at or above :data:`SATURATED` nor every one at or below
#: :data:`FLOORED` (:meth:`Group.room`)
ROOM_POINTS, SATURATED, FLOORED = 0.30, 0.95, 0.15


def load_results(paths: str | Path | Iterable[str | Path]) -> list[dict]:
    """Every ``results.json`` under the given folders (recursively) or files, each with ``"_path"``,
    checked by :func:`mvp_tr.results.document.read_results`.

    Raises:
        UserError: a path that does not exist, no ``results.json`` at all, a damaged one, an offline run.
    """
    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    files: list[Path] = []
    for p in map(Path, paths):
        if not p.exists():
            raise UserError(f"{p} does not exist; give a folder of runs (e.g. multirun/compare/...) or results.json files")
        files += sorted(p.rglob("results.json")) if p.is_dir() else [p]
    out = []
    for f in files:
        doc = read_results(f)
        if str(doc.get("evaluation", "")).startswith("offline"):
            raise UserError(f"{f} is an offline comparison (recipes.compare dataset=): its action errors do not pool "
                            "with success rates; its own report.md is the result")
        doc["_path"] = str(f)
        out.append(doc)
    if not out:
        raise UserError(f"no results.json under {', '.join(map(str, paths))}; run a recipe first "
                        "(python -m recipes.compare ... hydra.run.dir=<folder>)")
    return out


def _without_seed(config: Mapping) -> dict:
    """The config with every seed removed: cells equal up to their seed pool together."""
    drop = {"seed", "seeds"}
    return {k: (_without_seed(v) if isinstance(v, Mapping) else v) for k, v in config.items() if k not in drop}


def group_key(doc: Mapping) -> tuple:
    """(task, split, variations, demos, condition hash): what must agree for seeds to pool."""
    if "config" not in doc:  # a run from before configs were recorded: it cannot be pooled safely
        return (doc["task"], doc.get("split", "test"), int(doc["variations"]), int(doc["demos"]),
                "unrecorded-" + config_hash({"path": doc.get("_path")}))
    condition = config_hash(_without_seed({**dict(doc["config"]), "camera": doc.get("camera"),
                                           "image_size": doc.get("image_size")}))
    return (doc["task"], doc.get("split", "test"), int(doc["variations"]), int(doc["demos"]), condition)


@dataclass
class Group:
    """Runs that differ only in their seed, pooled per encoder."""

    task: str
    split: str
    variations: int
    demos: int
    condition: str
    config: dict
    name: str | None = None  # the study's name of the condition (recipes.ablate's `studies:` entry), where recorded
    seeds: list[int] = field(default_factory=list)
    outcomes: dict[str, dict[int, list[bool]]] = field(default_factory=dict)  # alias -> seed -> successes
    encoders: dict[str, dict] = field(default_factory=dict)  # alias -> name / weights of the first run
    paths: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    scale: dict[str, dict] = field(default_factory=dict)  # alias -> {model, data, ranks}: a recipes.scale grid
    #: held-out evaluation sets (results.json's ``eval_sets``): name -> alias -> seed -> successes
    sets: dict[str, dict[str, dict[int, list[bool]]]] = field(default_factory=dict)
    _pooled: dict[str, dict] = field(default_factory=dict, repr=False, compare=False)

    def aliases(self) -> list[str]:
        """Encoders evaluated at every seed of the group (only those are pooled and compared)."""
        return [a for a, per in self.outcomes.items() if set(per) == set(self.seeds)]

    def pooled(self, alias: str) -> dict:
        """Pooled rate and interval of one encoder (computed once: the report asks many times)."""
        if alias not in self._pooled:
            self._pooled[alias] = cluster_bootstrap([self.outcomes[alias][s] for s in self.seeds])
        return self._pooled[alias]

    def visual(self) -> list[str]:
        """The aliases of the visual models: every one but the privileged-state bound (``oracle_state``)."""
        return [a for a in self.aliases() if not is_bound(self.encoders.get(a, {}))]

    def bounds(self) -> list[str]:
        """The aliases of the privileged-state bound (``oracle_state``), the pipeline's upper bound."""
        return [a for a in self.aliases() if a not in self.visual()]

    def best(self) -> str:
        """The best visual model (the bound is no contender), or the best alias when all are bounds."""
        return max(self.visual() or self.aliases(), key=lambda a: self.pooled(a)["success_rate"])

    def compare(self, a: str, b: str) -> dict:
        return paired_difference([self.outcomes[a][s] for s in self.seeds], [self.outcomes[b][s] for s in self.seeds])

    def random_weights(self) -> list[str]:
        """The visual models with random, untrained weights (``mae_sim_random``; not ``scratch_*``,
        which BC trains end to end)."""
        return [a for a in self.visual() if is_random_weights(self.encoders.get(a, {}))]

    def room(self) -> dict:
        """Whether this task, at this condition, leaves a representation room to matter.

        Returns ``{"verdict", "why", "span", "bound", "random", "gap"}``: ``verdict`` is ``"can rank"``,
        ``"saturated"`` (every visual model at or above :data:`SATURATED`), ``"floored"`` (every one at
        or below :data:`FLOORED`), ``"little room"`` (the bound leads the best random-weight model by
        less than :data:`ROOM_POINTS`: the conservative choice when several are run) or ``"unknown"``
        (no bound or no random-weight model was run); ``span`` the visual models' lowest and highest
        pooled rate; ``gap`` the paired difference bound − random (:mod:`mvp_tr.stats`), or None.
        """
        rates = [self.pooled(a)["success_rate"] for a in self.visual()]
        span = (min(rates), max(rates)) if rates else None
        bound = max(self.bounds(), key=lambda a: self.pooled(a)["success_rate"], default=None)
        random = max(self.random_weights(), key=lambda a: self.pooled(a)["success_rate"], default=None)
        gap = self.compare(bound, random) if bound and random else None
        if span and span[0] >= SATURATED:
            verdict, why = "saturated", f"every visual model at or above {100 * SATURATED:.0f}%"
        elif span and span[1] <= FLOORED:
            verdict, why = "floored", f"every visual model at or below {100 * FLOORED:.0f}%"
        elif gap is None:
            verdict, why = "unknown", "needs oracle_state and a random-weight ViT in the same runs"
        elif gap["difference"] < ROOM_POINTS:
            verdict, why = "little room", (f"{bound} leads {random} by {100 * gap['difference']:.1f} points, "
                                           f"under {100 * ROOM_POINTS:.0f}")
        else:
            verdict, why = "can rank", f"{bound} leads {random} by {100 * gap['difference']:.1f} points"
        return {"verdict": verdict, "why": why, "span": span, "bound": bound, "random": random, "gap": gap}


def aggregate(results: Sequence[Mapping]) -> list[Group]:
    """Pool ``results.json`` documents into :class:`Group` s, sorted by task, split, condition, demos.

    Two runs of the same group and seed: the later file (by name order of its folder) wins and a
    note says so. An encoder missing at some seed of its group is left out of that group's pooling
    (noted).
    """
    groups: dict[tuple, Group] = {}
    by_seed: dict[tuple, dict[int, Mapping]] = {}
    for doc in results:
        key = group_key(doc)
        g = groups.get(key)
        if g is None:
            g = groups[key] = Group(task=key[0], split=key[1], variations=key[2], demos=key[3], condition=key[4],
                                    config=_without_seed({**dict(doc.get("config") or {}), "camera": doc.get("camera"),
                                                          "image_size": doc.get("image_size")}),
                                    name=doc.get("condition"))
        if "config" not in doc:
            g.notes.append(f"{doc['_path']} records no config (an older run): reported alone, not pooled")
        seed = int(doc.get("seed", 0))
        runs = by_seed.setdefault(key, {})
        if seed in runs:  # the later run replaces the earlier one entirely (paths and outcomes)
            g.notes.append(f"seed {seed} appears twice; {doc['_path']} replaces {runs[seed]['_path']}")
        runs[seed] = doc
    for key, g in groups.items():
        for seed, doc in by_seed[key].items():
            g.seeds.append(seed)
            g.paths.append(doc["_path"])
            g.scale.update(doc.get("scale") or {})
            for alias, e in doc["encoders"].items():
                g.outcomes.setdefault(alias, {})[seed] = [bool(x) for x in e["successes"]]
                g.encoders.setdefault(alias, {k: e.get(k) for k in ("name", "weights", "family", "params_m", "trainable")})
            for name, es in (doc.get("eval_sets") or {}).items():
                for alias, e in es.get("encoders", {}).items():
                    g.sets.setdefault(name, {}).setdefault(alias, {})[seed] = [bool(x) for x in e["successes"]]
    for g in groups.values():
        g.seeds.sort()
        for alias, per in g.outcomes.items():
            if set(per) != set(g.seeds):
                g.notes.append(f"{alias} ran at seeds {sorted(per)} only, not pooled")
    return sorted(groups.values(), key=lambda g: (g.task, g.split, g.condition, g.demos))
