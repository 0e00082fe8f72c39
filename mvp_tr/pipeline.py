"""The compare pipeline: demos -> (cached features | pixels) -> BC -> fixed-variation protocol -> report.

``recipes/compare.py`` only wires its Hydra config to :func:`run_compare`; every loop lives here
or one layer further down (``mvp_tr.data``, ``mvp_tr.bc``, ``mvp_tr.evaluate``).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from mvp_tr.core import keys
from mvp_tr.bc import BCConfig, train_bc
from mvp_tr.evaluate import Contender, evaluate_protocol
from mvp_tr.policy import ControllerConfig, make_policy
from mvp_tr.report import build_results, plot_success, write_report, write_results

__all__ = ["EncoderChoice", "resolve_encoders", "build_encoder", "prepare_demos", "train_contender", "run_compare"]


@dataclass
class EncoderChoice:
    """One entry of ``encoders=[...]``: the alias shown in reports, a registry name and weights."""

    alias: str
    name: str
    weights: str = "published"
    options: dict = field(default_factory=dict)


def resolve_encoders(spec: Sequence[str] | str, defs: Mapping[str, Mapping] | None = None) -> list[EncoderChoice]:
    """Turn ``encoders=[...]`` into choices.

    Each item is an alias defined in ``defs`` (the config's ``encoder_defs``), or a registry
    name, optionally with weights after a colon: ``mae_vit_small:random``,
    ``mae_vit_tiny:/path/encoder.pth``. Registry names default to ``published`` weights,
    ``scratch*`` to ``random``.
    """
    if isinstance(spec, str) or not isinstance(spec, Sequence):
        raise ValueError(f"encoders must be a list such as 'encoders=[mae,scratch]' (quote it in the shell), "
                         f"got {spec!r}")
    if len(spec) == 0:
        raise ValueError("encoders is empty: name at least one, e.g. 'encoders=[mae]'")
    defs = defs or {}
    out, seen = [], set()
    for item in spec:
        item = str(item)
        if item in seen:
            raise ValueError(f"encoder {item!r} is listed twice in encoders")
        seen.add(item)
        if item in defs:
            d = dict(defs[item])
            if "name" not in d:
                raise ValueError(f"encoder_defs.{item} needs a 'name' (a registry name)")
            out.append(EncoderChoice(alias=item, name=d.pop("name"), weights=str(d.pop("weights", "published")),
                                     options=d))
            continue
        name, _, weights = item.partition(":")
        out.append(EncoderChoice(alias=item, name=name,
                                 weights=weights or ("random" if name.startswith("scratch") else "published")))
    return out


def build_encoder(choice: EncoderChoice, *, progress: bool = True):
    """``create_encoder`` for a choice; ``weights: embedded`` is the project's own sim-pretrained MAE."""
    from encoders import create_encoder

    weights = choice.weights
    if weights == "embedded":
        from mvp_tr.mae import embedded_encoder_path

        weights = str(embedded_encoder_path(progress=progress))
    return create_encoder(choice.name, weights=weights, **choice.options)


def prepare_demos(task: str, demos: int, *, camera: str, image_size: int, seed: int,
                  data_root: str | None = None, progress: bool = True, env_cfg: Mapping | None = None):
    """Collect (or reuse) ``demos`` successful expert episodes; returns the ``EpisodeDataset``.

    Demos live under ``<data_root>/demos`` (default: the user cache), keyed by task, camera,
    image size and seed, so every compare run with the same settings reuses them.
    """
    from mvp_tr.data import collect_task_demos

    return collect_task_demos(task, demos, cameras=(camera,), image_size=image_size, seed=seed,
                              data_root=data_root, progress=progress, env_cfg=env_cfg)


def train_contender(choice: EncoderChoice, dataset, *, camera: str, controller: Mapping, bc: Mapping,
                    bc_end_to_end: Mapping, out_dir: Path, cache_root: str | None = None,
                    progress: bool = True) -> tuple[Contender, dict]:
    """Build the encoder, train a BC policy on top (cached features or pixels), return it for evaluation."""
    from encoders import EncoderTransform
    from mvp_tr.data import cached_features

    t0 = time.perf_counter()
    encoder = build_encoder(choice, progress=progress)
    ccfg = ControllerConfig(feature_dim=encoder.embed_dim, **dict(controller))
    info = {"name": encoder.name, "weights": encoder.weights_description, "weights_id": encoder.weights_id,
            "trainable": bool(encoder.trainable)}
    bcfg = BCConfig(**dict(bc_end_to_end if encoder.trainable else bc))
    # the controller's init depends on the seed alone, not on what ran before in the process (another
    # contender, a weights file read, a cache hit), so reruns and reorderings train the same policies
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(bcfg.seed)
        policy = make_policy(ccfg, camera=camera, encoder=encoder if encoder.trainable else None)
    if encoder.trainable:  # scratch / finetune: end to end on pixels
        data = dataset.frames(keys=[keys.image_key(camera), keys.STATE, keys.ACTION])
    else:                  # frozen: features computed once, cached on disk
        data = cached_features(dataset, encoder, camera=camera, cache_root=cache_root, progress=progress)
    t1 = time.perf_counter()
    result = train_bc(policy, data, bcfg, out_dir=out_dir, progress=progress,
                      meta={"encoder": encoder.name, "weights_id": encoder.weights_id})
    # frozen encoders run as a transform on the eval env; end-to-end policies read the image themselves
    contender = Contender(policy) if encoder.trainable else Contender(
        policy, EncoderTransform(encoder, in_keys=[keys.image_key(camera)], out_keys=[keys.feature_key(camera)]))
    info.update(bc_first_loss=result.first_loss, bc_final_loss=result.final_loss,
                features_s=round(t1 - t0, 2), bc_s=round(result.seconds, 2))
    return contender, info


def _check_names(choices: Sequence[EncoderChoice]) -> None:
    from encoders import list_encoders, resolve_name

    for c in choices:
        try:
            resolve_name(c.name)
        except (KeyError, ValueError):
            raise ValueError(f"unknown encoder {c.name!r} (from encoders entry {c.alias!r}); "
                             f"registered: {list_encoders()}") from None


def run_compare(*, task: str, encoders: Sequence[str], demos: int, variations: int, seed: int, camera: str,
                image_size: int, run_dir: str | Path, encoder_defs: Mapping | None = None,
                controller: Mapping | None = None, bc: Mapping | None = None, bc_end_to_end: Mapping | None = None,
                data_root: str | None = None, progress: bool = True, env_cfg: Mapping | None = None) -> dict:
    """Collect or reuse demos, train one policy per encoder, evaluate all under the protocol, report.

    Writes ``results.json``, ``report.md``, ``success.png`` and one ``policies/<alias>/policy.pt``
    per model into ``run_dir``; returns the results dict. ``env_cfg`` holds extra
    ``tasks.make_env`` options (``robot="menagerie"``, ``menagerie_path=...``).
    """
    import tasks

    if task not in tasks.list_tasks():
        raise ValueError(f"unknown task {task!r}; available: {tasks.list_tasks()}")
    if camera not in keys.CAMERAS:
        raise ValueError(f"unknown camera {camera!r}; available: {list(keys.CAMERAS)}")
    choices = resolve_encoders(encoders, encoder_defs)
    _check_names(choices)  # fail on a typo before spending minutes on demos
    if isinstance(demos, bool) or not isinstance(demos, int) or demos < 1:
        raise ValueError(f"demos must be a positive integer, got {demos!r}")
    if isinstance(variations, bool) or not isinstance(variations, int) or not 1 <= variations <= keys.NUM_VARIATIONS:
        raise ValueError(f"variations must be an integer in [1, {keys.NUM_VARIATIONS}], got {variations!r}")
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    timings, t0 = {}, time.perf_counter()
    from mvp_tr.data import env_options

    env_cfg = env_options(env_cfg)
    dataset = prepare_demos(task, demos, camera=camera, image_size=image_size, seed=seed,
                            data_root=data_root, progress=progress, env_cfg=env_cfg)
    timings["demos_s"] = round(time.perf_counter() - t0, 1)
    cache_root = str(Path(data_root) / "features") if data_root else None
    controller = dict(controller or {})
    if controller.get("hidden") is None:  # the task's own width (PickSink: [512, 256, 128])
        controller["hidden"] = list(tasks.task_class(task).controller_hidden)
    contenders, infos = {}, {}
    for c in choices:
        contenders[c.alias], infos[c.alias] = train_contender(
            c, dataset, camera=camera, controller=controller, bc=bc or {}, bc_end_to_end=bc_end_to_end or {},
            out_dir=run_dir / "policies" / c.alias, cache_root=cache_root, progress=progress)
    timings["train_s"] = round(time.perf_counter() - t0 - timings["demos_s"], 1)
    env = tasks.make_env(task, cameras=(camera,), image_size=image_size, seed=seed, **env_cfg)
    try:
        trials = evaluate_protocol(env, contenders, variations=variations, seed=seed, progress=progress)
    finally:
        env.close()
    timings["evaluate_s"] = round(time.perf_counter() - t0 - timings["demos_s"] - timings["train_s"], 1)
    timings["total_s"] = round(time.perf_counter() - t0, 1)
    results = build_results(task=task, demos=demos, seed=seed,
                            outcomes={a: [t.success for t in ts] for a, ts in trials.items()},
                            encoders=infos, extra={"camera": camera, "image_size": image_size,
                                                   "timings": timings})
    for alias, ts in trials.items():
        results["encoders"][alias]["steps"] = [t.steps for t in ts]
    write_results(results, run_dir)
    write_report(results, run_dir)
    plot_success(results, run_dir)
    return results
