"""A run's ``results.json``: built, written, read back with every field checked, and the config hash
that says which config made it."""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from pathlib import Path

from mvp_tr.core.checkpoint import atomic_write_text
from mvp_tr.core.errors import UserError
from mvp_tr.stats import success_summary

__all__ = ['config_hash', 'hashed_arguments', 'run_hash', 'build_results', 'write_results', 'read_results', 'check_results', 'is_bound', 'is_random_weights']


def build_results(*, task: str, demos: int, seed: int, outcomes: Mapping[str, list[bool]],
                  encoders: Mapping[str, Mapping], extra: Mapping | None = None) -> dict:
    """The ``results.json`` document.

    Args:
        outcomes: alias -> per-variation success (the protocol's order).
        encoders: alias -> ``{"name", "weights", ...}`` describing each encoder honestly
            (``weights`` says "random init ..." for random weights, never "pretrained").
    """
    variations = {len(v) for v in outcomes.values()}
    if len(variations) != 1:
        raise ValueError(f"every model must be evaluated on the same variations, got lengths {variations}")
    out = {"task": task, "demos": int(demos), "variations": variations.pop(), "seed": int(seed), "encoders": {}}
    for alias, succ in outcomes.items():
        s = success_summary(succ)
        out["encoders"][alias] = {**dict(encoders[alias]), "success_rate": s["success_rate"],
                                  "ci95": s["ci95"], "successes": s["successes"]}
    if extra:
        out.update(extra)
    return out


def is_bound(encoder: Mapping) -> bool:
    """Whether a results.json encoder entry is the privileged-state bound (``oracle_state``), not a visual model."""
    return encoder.get("family") == "oracle"


def is_random_weights(encoder: Mapping) -> bool:
    """Whether a results.json encoder entry is a frozen model with random, untrained weights
    (``mae_sim_random``), not one BC trains end to end (``scratch_*``)."""
    return ("random init" in str(encoder.get("weights")) and encoder.get("family") != "scratch"
            and not encoder.get("trainable"))


def write_results(results: dict, run_dir: str | Path) -> Path:
    return atomic_write_text(json.dumps(results, indent=2), Path(run_dir) / "results.json")


def read_results(path: str | Path) -> dict:
    """A ``results.json``, read and checked (:func:`check_results`): what every reader of one uses
    (``recipes.report`` through :func:`mvp_tr.results.groups.load_results`, a resumed run, ``mvp_tr.deploy.policies``).

    Raises:
        UserError: the file is unreadable, not a results.json, or fails a check (one line naming
            the file, the encoder and the field).
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise UserError(f"{path} is not a readable results.json ({e})") from None
    check_results(doc, path)
    return doc


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_number(x) -> bool:
    return (_is_int(x) or isinstance(x, float)) and math.isfinite(x)


def _mean_mismatch(value, values: list) -> bool:
    return not _is_number(value) or not math.isclose(value, sum(values) / len(values), rel_tol=1e-9, abs_tol=1e-12)


def check_results(doc, path: str | Path) -> None:
    """Check a ``results.json`` document against itself, for each kind a run writes.

    Success runs (a compare run, a study cell, an operator evaluation): ``variations`` a positive
    integer; per encoder ``successes`` a list of ``variations`` booleans, ``steps`` (where recorded)
    as many step counts, ``success_rate`` (where recorded) their mean; per evaluation set
    (``eval_sets``) every encoder, with ``variations`` x its blocks booleans and their mean.
    Offline runs (``"evaluation": "offline: ..."``): per encoder ``per_episode_nmse`` /
    ``per_episode_mse`` one number per held-out episode, ``action_nmse`` / ``action_mse`` their means.
    Both: ``config_hash`` the hash of the recorded ``arguments`` (:func:`mvp_tr.results.document.config_hash`),
    which agree with ``task``, ``demos``, ``seed`` and the ``config`` sections recorded as given
    (encoders, controller, BC; runs from before ``arguments`` were recorded: not recomputed).

    Raises:
        UserError: the first failure, naming ``path``, the encoder and the field.
    """
    def fail(field: str, problem: str, alias: str | None = None):
        where = f"encoder {alias!r}, field {field!r}" if alias is not None else f"field {field!r}"
        raise UserError(f"{path}: {where}: {problem}; the file was edited or damaged: restore it, or remove it and "
                        "rerun the run that wrote it")

    if not isinstance(doc, dict) or "task" not in doc or not isinstance(doc.get("encoders"), dict) \
            or not doc["encoders"]:
        raise UserError(f"{path} is not a mvp_tr results.json (no task / encoders)")
    for key in ("demos", "seed"):
        if key in doc and not (_is_int(doc[key]) and doc[key] >= 0):
            fail(key, f"must be a non-negative integer, got {doc[key]!r}")
    for alias, e in doc["encoders"].items():
        if not isinstance(e, dict):
            fail("encoders", f"must be an object, got {e!r}", alias)
    if str(doc.get("evaluation", "")).startswith("offline"):
        held = (doc.get("split") or {}).get("heldout_episodes") if isinstance(doc.get("split"), dict) else None
        if not isinstance(held, list) or not held:
            fail("split.heldout_episodes", f"must be the list of held-out episode ids, got {held!r}")
        for alias, e in doc["encoders"].items():
            for errors, mean in (("per_episode_nmse", "action_nmse"), ("per_episode_mse", "action_mse")):
                values = e.get(errors)
                if not isinstance(values, list) or len(values) != len(held) or not all(map(_is_number, values)):
                    fail(errors, f"must be a list of {len(held)} numbers (one per held-out episode), got {values!r}",
                         alias)
                if _mean_mismatch(e.get(mean), values):
                    fail(mean, f"is {e.get(mean)!r} but the mean of {errors} is {sum(values) / len(values)!r}", alias)
    else:
        n = doc.get("variations")
        if not _is_int(n) or n < 1:
            fail("variations", f"must be a positive integer, got {n!r}")
        for alias, e in doc["encoders"].items():
            _check_outcomes(e, n, "", alias, fail)
            steps = e.get("steps", [0] * n)
            if not isinstance(steps, list) or len(steps) != n or not all(_is_int(s) and s >= 0 for s in steps):
                fail("steps", f"must be a list of {n} step counts (one per variation), got {steps!r}", alias)
        sets = doc.get("eval_sets") or {}
        if not isinstance(sets, dict):
            fail("eval_sets", f"must map each evaluation set's name to its env and encoders, got {sets!r}")
        for name, s in sets.items():
            blocks = s.get("env") if isinstance(s, dict) else None
            got = s.get("encoders") if isinstance(s, dict) else None
            if not isinstance(blocks, list) or not blocks or not isinstance(got, dict):
                fail(f"eval_sets.{name}", f"must hold env (a list of blocks) and encoders, got {s!r}")
            for alias in doc["encoders"]:
                if not isinstance(got.get(alias), dict):
                    fail(f"eval_sets.{name}.encoders", "is missing (every model runs on every evaluation set)", alias)
                _check_outcomes(got[alias], n * len(blocks), f"eval_sets.{name}.", alias, fail)
    _check_config_hash(doc, fail)


def _check_outcomes(e: Mapping, n: int, prefix: str, alias: str, fail) -> None:
    """``successes``: ``n`` booleans; ``success_rate`` (where recorded): their mean."""
    succ = e.get("successes")
    if not isinstance(succ, list) or len(succ) != n or not all(isinstance(s, bool) for s in succ):
        got = f"a list of {len(succ)}" if isinstance(succ, list) and len(succ) != n else repr(succ)
        fail(f"{prefix}successes", f"must be a list of {n} booleans (one per trial), got {got}", alias)
    if "success_rate" in e and _mean_mismatch(e["success_rate"], succ):
        fail(f"{prefix}success_rate", f"is {e['success_rate']!r} but the successes' mean is {sum(succ) / n!r}", alias)


# the config sections a run records as its arguments give them (the controller: with its defaults resolved)
_AS_GIVEN = ("encoders", "controller", "bc", "bc_end_to_end", "heldout", "split_seed")


def _check_config_hash(doc: Mapping, fail) -> None:
    """``config_hash`` recomputed from ``arguments``, which agree with the fields a report groups runs by."""

    if "config_hash" not in doc:  # an operator evaluation, or a run from before hashes were recorded
        return
    recorded, arguments = doc["config_hash"], doc.get("arguments")
    if not isinstance(recorded, str):
        fail("config_hash", f"must be a string, got {recorded!r}")
    if arguments is None:  # a run from before its arguments were recorded: nothing to recompute from
        return
    if not isinstance(arguments, dict) or config_hash(arguments) != recorded:
        fail("config_hash", f"is {recorded!r} but the recorded arguments hash to "
             f"{config_hash(arguments) if isinstance(arguments, dict) else arguments!r}")
    for key in ("task", "demos", "seed"):
        if arguments.get(key) is not None and arguments[key] != doc.get(key):
            fail(key, f"is {doc.get(key)!r} but the run's arguments (config_hash) have {arguments[key]!r}")
    config = doc.get("config") or {}
    if not isinstance(config, dict):
        fail("config", f"must be an object, got {config!r}")
    for key in _AS_GIVEN:
        given, have = arguments.get(key), config.get(key)
        if key not in config or given is None:
            continue
        if isinstance(given, dict):  # a section: the values the arguments set (the rest: resolved defaults)
            wrong = [k for k, v in given.items() if v is not None and (not isinstance(have, dict) or have.get(k) != v)]
        else:
            wrong = [] if have == given else [key]
        if wrong:
            fail(f"config.{key}", f"disagrees with the run's arguments (config_hash) on {wrong}")


# arguments of a compare run that never change its result (where it runs, how it reports)
_NOT_RESULT = {"run_dir", "progress", "echo", "extra", "resume", "overwrite", "ray", "logger"}

def config_hash(config: Mapping) -> str:
    """A short stable hash of a JSON-able config (key order does not matter)."""
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:16]


def hashed_arguments(config: Mapping) -> dict:
    """What :func:`run_hash` hashes of a compare run's arguments, as JSON (results.json's ``arguments``,
    so a reader recomputes ``config_hash``): every argument but those that never change the result;
    Ray's address is not a result, its worker count is (Ray-collected demos are another dataset)."""
    ray_workers = (config.get("ray") or {}).get("workers")
    kept = {**{k: v for k, v in config.items() if k not in _NOT_RESULT},
            **({"ray_workers": ray_workers} if ray_workers else {})}
    return json.loads(json.dumps(kept, sort_keys=True, default=str))


def run_hash(config: Mapping) -> str:
    """The hash of a compare run's arguments that decide its result (:func:`hashed_arguments`):
    ``Cell.hash`` and ``mvp_tr.study.compare.compare_hash`` (recorded in results.json) are both this."""
    return config_hash(hashed_arguments(config))
