"""The compare pipeline: demos -> (cached features | pixels) -> BC -> fixed-variation protocol -> report.

``recipes/compare.py`` only wires its Hydra config to :func:`run_compare`; every loop lives here
or one layer further down (``mvp_tr.data``, ``mvp_tr.bc.train``, ``mvp_tr.evaluate``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import torch

from mvp_tr.core import keys
from mvp_tr.core.checkpoint import atomic_write_text
from mvp_tr.core.errors import UserError
from mvp_tr.core.runtime import resolve_device
from mvp_tr.config import BCConfig, ControllerConfig
from mvp_tr.bc.train import refuse_evaluation_frames, train_bc
from mvp_tr.evaluate import Contender, evaluate_protocol
from mvp_tr.policy import attach_final_norm, make_policy
from mvp_tr.study.contenders import EncoderChoice, check_oracle, preflight, resolve_encoders
from mvp_tr.core.keys import ORACLE
from mvp_tr.results.document import build_results, hashed_arguments, write_results
from mvp_tr.reports.run import plot_success, write_report
from mvp_tr.results.folder import claim, finished, swap_in
from mvp_tr.stats import success_summary
from mvp_tr.study.inputs import check_count, check_env_inputs, check_sections, resolve_eval_sets

__all__ = ["build_encoder", "prepare_demos", "train_contender", "check_compare", "compare_hash", "run_compare", "compare"]

def build_encoder(choice: EncoderChoice, *, progress: bool = True, device="cpu"):
    """``create_encoder`` for a choice, on ``device``; ``weights: sim`` is the project's own
    sim-pretrained MAE."""
    from encoders import create_encoder

    weights = choice.weights
    if weights == "sim":
        from mvp_tr.mae.sim import mae_sim_path

        weights = str(mae_sim_path(progress=progress))
    return create_encoder(choice.name, weights=weights, device=device, **choice.options)


def _provenance(choice: EncoderChoice, encoder) -> dict:
    """Which file a contender's weights came from (results.json), and for the sim MAE whether
    its pre-training ran its whole schedule."""
    if choice.weights == "random":
        return {"weights_file": None}
    if choice.weights == "published":
        from encoders.weights import published_provenance

        return published_provenance(encoder.cfg)  # its cache path and, from the Hub, the commit
    if choice.weights == "sim":
        from mvp_tr.mae.sim import mae_sim_info

        info = mae_sim_info()
        return {"weights_file": info["file"], "pretraining": {k: info[k] for k in
                                                              ("frames", "epochs", "schedule_epochs", "finished")}}
    return {"weights_file": str(Path(choice.weights).expanduser())}


def prepare_demos(task: str, demos: int, *, camera: str, image_size: int, seed: int,
                  data_root: str | None = None, progress: bool = True, env_cfg: Mapping | None = None,
                  num_envs: int | None = None, ray: Mapping | None = None):
    """Collect (or reuse) ``demos`` successful expert episodes; returns the ``EpisodeDataset``.

    Demos live under ``<data_root>/demos`` (default: the user cache), keyed by task, camera,
    image size and seed (and ``num_envs`` when > 1: N workers give other, equally valid demos;
    ``ray={"workers": N, "address": ...}``: N Ray workers, folder suffix ``-rayN``), so every
    compare run with the same settings reuses them.
    """
    from mvp_tr.data import collect_task_demos
    from mvp_tr.data.demos import demo_dir, env_options

    if (ray or {}).get("workers"):
        import functools

        import tasks
        from mvp_tr.data import EpisodeDataset
        from mvp_tr.study.parallel import ray_collect_demos, task_env

        n = ray["workers"]
        opts = env_options(env_cfg, task)
        root = demo_dir(task, [camera], image_size, seed, data_root, opts)
        root = root.with_name(f"{root.name}-ray{n}")
        if (root / "meta.json").exists():
            try:
                ds = EpisodeDataset(root)  # verified: a mismatch is quarantined and re-collected
            except ValueError:
                ds = None
            if ds is not None and (ds.meta.get("seed"), ds.meta.get("ray_workers")) != (seed, n):
                raise UserError(f"{root} holds demos of seed {ds.meta.get('seed')} on {ds.meta.get('ray_workers')} "
                                f"Ray workers, not seed {seed} on {n}: move it away or pass another data_root")
            if ds is not None and len(ds) >= demos:
                return EpisodeDataset(root, num_episodes=demos, verify=False)
        make = functools.partial(task_env, task, (camera,), image_size, opts, None, True)
        return ray_collect_demos(make, root, demos, num_workers=n, seed=seed, address=ray.get("address"),
                                 max_steps=tasks.task_class(task).default_max_steps, progress=progress,
                                 meta={"task": task, "cameras": [camera], "image_size": image_size,
                                       "source": "scripted expert"})

    return collect_task_demos(task, demos, cameras=(camera,), image_size=image_size, seed=seed,
                              data_root=data_root, progress=progress, env_cfg=env_cfg, num_envs=num_envs)


def train_contender(choice: EncoderChoice, dataset, *, camera: str, controller: Mapping, bc: Mapping,
                    bc_end_to_end: Mapping, out_dir: Path, cache_root: str | None = None,
                    progress: bool = True, device="cpu", augment: Mapping | None = None,
                    logger=None) -> tuple[Contender, dict]:
    """Build the encoder, train a BC policy on top (cached features or pixels), return it for evaluation.
    ``logger``: a torchrl logger for the BC curves (``bc/<alias>/loss``, ``bc/<alias>/lr``), or None.

    Encoder, feature caching, BC and the returned policy are on ``device``; the env stays on the CPU.
    ``augment``: the ``augment`` section (:class:`mvp_tr.config.AugmentConfig` fields): BC
    augmentation, through K cached copies for a frozen encoder and per batch end to end.

    Raises:
        UserError: ``dataset`` holds frames recorded at an evaluation variation (test or val),
            checked before the encoder is built.
    """
    from encoders import EncoderTransform
    from mvp_tr.data import cached_features
    from mvp_tr.config import AugmentConfig

    frames = dataset.frames()  # every non-image key: cheap
    refuse_evaluation_frames(frames, source=f"dataset {dataset.root}")
    aug = AugmentConfig(**dict(augment or {}))
    if choice.name == ORACLE:
        return _train_oracle(frames, dataset, camera=camera, controller=controller, bc=bc, out_dir=out_dir,
                             progress=progress, device=device, augment=augment, aug=aug,
                             log=dict(logger=logger, log_prefix=f"bc/{choice.alias}"))
    t0 = time.perf_counter()
    encoder = build_encoder(choice, progress=progress, device=device)  # the sim MAE: pre-trained on first use
    t_built = time.perf_counter()
    ccfg = ControllerConfig(feature_dim=encoder.embed_dim, **dict(controller))
    info = {"name": encoder.name, "family": encoder.cfg.family, "params_m": round(encoder.num_parameters() / 1e6, 1),
            "weights": encoder.weights_description, "weights_id": encoder.weights_id,
            "trainable": bool(encoder.trainable), **_provenance(choice, encoder)}
    if "pretraining" in info:  # the report's weights column says which sim MAE this was
        pt = info["pretraining"]
        state = "full schedule" if pt["finished"] else "UNFINISHED"
        info["weights"] = (f"sim MAE, {state} ({pt['epochs']:g} of {pt['schedule_epochs']} epochs): "
                           f"{info['weights']}")
    bcfg = BCConfig(**dict(bc_end_to_end if encoder.trainable else bc))
    # the controller's init depends on the seed alone, not on what ran before in the process (another
    # contender, a weights file read, a cache hit), so reruns and reorderings train the same policies
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(bcfg.seed)
        policy = make_policy(ccfg, camera=camera, encoder=encoder if encoder.trainable else None).to(device)
    if not encoder.trainable:  # controller.mvp_exact: the frozen encoder's final LayerNorm trains with it (MVP)
        attach_final_norm(policy, encoder)
    if encoder.trainable:  # scratch / finetune: end to end on pixels
        data = dataset.frames(keys=[keys.image_key(camera), keys.STATE, keys.ACTION])
    else:                  # frozen: features computed once, cached on disk
        data = cached_features(dataset, encoder, camera=camera, cache_root=cache_root, progress=progress, augment=aug)
    t1 = time.perf_counter()
    result = train_bc(policy, data, bcfg, out_dir=out_dir, progress=progress, source=f"dataset {dataset.root}",
                      meta={"encoder": encoder.name, "weights_id": encoder.weights_id, "feature": encoder.feature,
                            "augment": dict(augment or {}), **_deploy_meta(dataset, camera)},
                      augment=aug, logger=logger, log_prefix=f"bc/{choice.alias}")
    # frozen encoders run as a transform on the eval env; end-to-end policies read the image themselves
    contender = Contender(policy) if encoder.trainable else Contender(
        policy, EncoderTransform(encoder, in_keys=[keys.image_key(camera)], out_keys=[keys.feature_key(camera)]))
    info.update(bc_first_loss=result.first_loss, bc_final_loss=result.final_loss,
                encoder_s=round(t_built - t0, 2), features_s=round(t1 - t_built, 2), bc_s=round(result.seconds, 2))
    return contender, info


def _train_oracle(frame, dataset, *, camera: str, controller: Mapping, bc: Mapping, out_dir: Path,
                  progress: bool, device, augment: Mapping | None, aug, log: Mapping | None = None) -> tuple[Contender, dict]:
    """``oracle_state``: the frozen-feature controller and BC (``bc``, feature standardisation
    included) on the episodes' privileged state (``frame``: the dataset's non-image keys) instead of
    an image feature; no transform at evaluation (the env emits the key)."""
    if keys.PRIVILEGED not in frame.keys(True):
        raise UserError(f"oracle_state: the demos at {dataset.root} hold no privileged state "
                        f"({'/'.join(keys.PRIVILEGED)}): they were recorded before it was, or by a robot; "
                        "remove that folder to collect them again")
    dim = int(frame.get(keys.PRIVILEGED).shape[-1])
    ccfg = ControllerConfig(feature_dim=dim, **dict(controller))
    bcfg = BCConfig(**dict(bc))
    with torch.random.fork_rng(devices=[]):  # the controller's init depends on the seed alone
        torch.manual_seed(bcfg.seed)
        policy = make_policy(ccfg, camera=camera, feature_in=keys.PRIVILEGED).to(device)
    data = frame.select(keys.PRIVILEGED, keys.STATE, keys.ACTION, keys.EPISODE, keys.STEP, strict=False)
    result = train_bc(policy, data, bcfg, out_dir=out_dir, progress=progress, source=f"dataset {dataset.root}",
                      meta={"encoder": ORACLE, "weights_id": None, "augment": dict(augment or {}),
                            **_deploy_meta(dataset, camera)}, augment=aug, **(log or {}))
    info = {"name": ORACLE, "family": "oracle", "params_m": 0.0, "weights": f"none: privileged state [{dim}] + proprio",
            "weights_id": None, "trainable": False, "weights_file": None, "feature_dim": dim,
            "bc_first_loss": result.first_loss, "bc_final_loss": result.final_loss, "encoder_s": 0.0,
            "features_s": 0.0, "bc_s": round(result.seconds, 2)}
    return Contender(policy), info


def _deploy_meta(dataset, camera: str) -> dict:
    """What ``mvp_tr.deploy.policies`` checks a policy against before a robot moves: its task, embodiment, camera, image size."""
    import tasks

    task = dataset.meta.get("task")
    robot = dataset.meta.get("robot")
    if robot is None and task is not None:
        try:
            robot = tasks.task_class(task).embodiment
        except (KeyError, ValueError, ImportError):  # a dataset of a task this install does not have
            robot = None
    return {"task": task, "robot": robot, "camera": camera, "image_size": dataset.meta.get("image_size")}


def _recorded_augment(augment: Mapping) -> dict:
    """What of ``augment`` a result depends on: ``copies`` only where pixels are augmented."""
    pixels = any(augment.get(k) for k in ("color_jitter", "shift", "blur", "grayscale"))
    return {k: v for k, v in augment.items() if pixels or k != "copies"}


def _augments(augment: Mapping | None) -> bool:
    """Whether an ``augment`` section turns anything on (``copies`` alone changes nothing)."""
    return any(v for k, v in dict(augment or {}).items() if k not in ("copies", "seed"))


def compare_hash(kwargs: Mapping) -> str:
    """The hash of :func:`run_compare` arguments that decide its result (not ``run_dir``,
    ``progress``, ``echo``, ``extra``, ``resume``, ``overwrite`` or Ray's address): a study's cell and a resumed
    run use it (:func:`mvp_tr.results.document.run_hash`)."""
    from mvp_tr.results.document import run_hash

    return run_hash(kwargs)


def check_compare(*, task: str, encoders: Sequence[str], demos: int, variations: int | None, seed: int, camera: str,
                  image_size: int, encoder_defs: Mapping | None = None, controller: Mapping | None = None,
                  bc: Mapping | None = None, bc_end_to_end: Mapping | None = None, env_cfg: Mapping | None = None,
                  split: str = "test", collect_envs: int | None = None, eval_envs: int | None = None,
                  device: str = "auto", augment: Mapping | None = None, ray: Mapping | None = None,
                  eval_sets: Mapping | None = None, logger: Mapping | None = None,
                  echo: Callable[[str], None] = print):
    """Every check :func:`run_compare` makes before any work (inputs, the evaluation sets
    (:func:`resolve_eval_sets`), then each contender's weights: :func:`preflight`, notes to
    ``echo``); a study calls it once before its first cell.

    Returns:
        ``(env_cfg, variations, controller, choices, device)``: the checked env options, the
        variation count (``None`` resolved to the split's), the controller section with the task's
        width, the resolved :class:`EncoderChoice` list, the torch device (``auto`` resolved).

    Raises:
        UserError: the first bad input, or every missing weight file in one message.
    """
    import tasks

    from mvp_tr.results.log import check_logger

    env_cfg = check_env_inputs(task, cameras=[camera], image_size=image_size, seed=seed, env_cfg=env_cfg)
    check_count("demos", demos, example="demos=20")
    check_logger(logger, batched_or_remote=bool((ray or {}).get("workers")) or (eval_envs or 1) > 1)
    for name, value in (("collect_envs", collect_envs), ("eval_envs", eval_envs)):
        if value is not None:
            check_count(name, value, example=f"{name}=2 (simulator processes) or {name}=null (one env, in this process)")
    ray = dict(ray or {})
    if set(ray) - {"workers", "address"}:
        raise UserError(f"ray has unknown option(s) {sorted(set(ray) - {'workers', 'address'})}; valid: address, workers")
    if ray.get("workers") is not None:
        check_count("ray.workers", ray["workers"], example="ray.workers=4 (Ray workers) or ray.workers=null")
        if collect_envs is not None or eval_envs is not None:
            raise UserError("ray.workers runs demos and evaluation on Ray workers: leave collect_envs and eval_envs null")
        try:
            import ray as _ray  # noqa: F401
        except ImportError:
            raise UserError("ray.workers needs Ray: pip install -e '.[ray]' -c constraints.txt") from None
    if split not in keys.SPLITS:
        raise UserError(f"split must be one of {list(keys.SPLITS)} (test: the reported variations, val: where "
                        f"defaults are chosen), got {split!r}")
    n_split = keys.num_variations(split)
    variations = n_split if variations is None else variations
    check_count("variations", variations, high=n_split,
                example=f"variations={n_split} (the {split} split has {n_split}) or variations=null")
    controller = dict(controller or {})
    if controller.get("hidden") is None:  # the task's own width (PickSink: [512, 256, 128])
        controller["hidden"] = list(tasks.task_class(task).controller_hidden)
    for dim in ("state_dim", "action_dim"):  # the task's sizes; the xArm7's 8 is the default, so its configs stay as they were
        if controller.get(dim) is None and getattr(tasks.task_class(task), dim) != getattr(ControllerConfig, dim):
            controller[dim] = getattr(tasks.task_class(task), dim)
    check_sections(controller=controller, bc=bc, bc_end_to_end=bc_end_to_end, augment=augment)
    resolve_eval_sets(task, eval_sets, env_cfg=env_cfg, camera=camera, image_size=image_size, seed=seed)
    device = resolve_device(device)
    choices = resolve_encoders(encoders, encoder_defs)
    check_oracle(task, choices)
    for note in preflight(choices):
        echo(f"[preflight] {note}")
    return env_cfg, variations, controller, choices, device


def run_compare(*, task: str, encoders: Sequence[str], demos: int, variations: int | None, seed: int, camera: str,
                image_size: int, run_dir: str | Path, encoder_defs: Mapping | None = None,
                controller: Mapping | None = None, bc: Mapping | None = None, bc_end_to_end: Mapping | None = None,
                data_root: str | None = None, progress: bool = True, env_cfg: Mapping | None = None,
                split: str = "test", collect_envs: int | None = None, eval_envs: int | None = None,
                device: str = "auto", augment: Mapping | None = None, ray: Mapping | None = None,
                echo: Callable[[str], None] = print, extra: Mapping | None = None, resume: bool = False,
                eval_sets: Mapping | None = None, overwrite: bool = False, logger: Mapping | None = None) -> dict:
    """Collect or reuse demos, train one policy per encoder, evaluate all under the protocol, report.

    ``split="val"`` evaluates on the validation split (9 positions off the test grid, where defaults
    are chosen; results.json records the split, report.md says so in a banner) instead of the 16
    test variations; ``variations=None`` runs all of the split's.

    Every input is checked first, and every contender's weights by :func:`preflight` (whose notes
    go to ``echo``), so a mistake or a missing file fails in seconds, before any demo, pre-training
    or training. Writes ``results.json``, ``report.md``, ``success.png`` and one
    ``policies/<alias>/`` (``model.safetensors`` + ``config.json``) per model into ``run_dir``; returns the results dict.
    ``env_cfg`` holds extra ``tasks.make_env`` options (``robot="menagerie"``, ``menagerie_path=...``).
    ``ray``: ``{"workers": N, "address": None | "auto" | "<host>:<port>"}``: demos and evaluation
    rollouts on N Ray workers (:mod:`mvp_tr.study.parallel`; the same trials; another dataset).
    ``collect_envs`` / ``eval_envs``: ``None`` for one env in this process, N for N simulator worker
    processes (``tasks.make_env(num_envs=N)``) for demo collection / evaluation. The evaluation's
    trials are the same either way; N-worker demos are another dataset (its folder says so).
    ``device``: ``auto`` (CUDA if visible), ``cpu``, ``cuda[:k]``: where encoders, feature caching,
    BC and the policies run (the simulator stays on the CPU; precision follows the device).
    ``eval_sets``: held-out evaluation conditions run after the task's own variations, every model
    on each (:func:`resolve_eval_sets`; ``None``: the task's own, e.g. allegro_reach's unseen objects;
    ``{}``: none); results.json's ``eval_sets`` and a report section give them apart.
    ``logger``: ``{"backend": "csv" | "tensorboard" | "wandb" | "mlflow" | "none", "video": bool}`` (default csv,
    no video): BC loss and learning rate per epoch, success per contender and variation, and with ``video``
    every evaluation rollout, under ``run_dir/logs/compare`` (:mod:`mvp_tr.results.log`); not part of the result.
    ``results.json`` records the run's ``config`` (what a study pools over seeds by), ``extra``,
    ``config_hash`` (:func:`compare_hash` of these arguments) and ``arguments`` (what was hashed);
    with ``resume=True`` a ``run_dir`` whose ``results.json`` has the same hash is not recomputed:
    its results are returned. A ``run_dir`` holding another config's outputs is refused after the
    checks, before any work, unless ``overwrite=True``: then they are replaced whole when this run
    is done (:mod:`mvp_tr.results.folder`).

    Raises:
        UserError: a bad input or missing weights (one message listing every missing file), or a
            ``run_dir`` of another config without ``overwrite``.
    """
    arguments = dict(locals())
    run_hash = compare_hash(arguments)  # every argument that decides the result, from the signature
    previous = finished(run_dir, run_hash) if resume else None
    if previous is not None:
        echo(f"[compare] {run_dir} already holds the results of this config: not recomputed")
        return previous
    env_cfg, variations, controller, choices, dev = check_compare(
        task=task, encoders=encoders, demos=demos, variations=variations, seed=seed, camera=camera,
        image_size=image_size, encoder_defs=encoder_defs, controller=controller, bc=bc, bc_end_to_end=bc_end_to_end,
        env_cfg=env_cfg, split=split, collect_envs=collect_envs, eval_envs=eval_envs, device=device, augment=augment,
        ray=ray, eval_sets=eval_sets, logger=logger, echo=echo)
    sets = resolve_eval_sets(task, eval_sets, env_cfg=env_cfg, camera=camera, image_size=image_size, seed=seed)
    n_split = keys.num_variations(split)
    log_cfg = {"backend": "csv", "video": False, **dict(logger or {})}
    import tasks

    from mvp_tr.results.log import close_logger, log_trials, make_logger, trial_videos

    run_dir = Path(run_dir)
    out = claim(run_dir, arguments, overwrite=overwrite)  # run_dir, or where its replacement is built
    run_log = make_logger(log_cfg["backend"], out / "logs", "compare", video=bool(log_cfg["video"]))
    timings, t0 = {}, time.perf_counter()
    dataset = prepare_demos(task, demos, camera=camera, image_size=image_size, seed=seed,
                            data_root=data_root, progress=progress, env_cfg=env_cfg, num_envs=collect_envs, ray=ray)
    timings["demos_s"] = round(time.perf_counter() - t0, 1)
    cache_root = str(Path(data_root) / "features") if data_root else None
    contenders, infos = {}, {}
    for c in choices:
        contenders[c.alias], infos[c.alias] = train_contender(
            c, dataset, camera=camera, controller=controller, bc=bc or {}, bc_end_to_end=bc_end_to_end or {},
            out_dir=out / "policies" / c.alias, cache_root=cache_root, progress=progress, device=dev,
            augment=augment, logger=run_log)
    timings["train_s"] = round(time.perf_counter() - t0 - timings["demos_s"], 1)
    def evaluate(options: Mapping, after_trial=None) -> dict:
        """Every contender on the split's variations of the env with these options (``after_trial``: videos)."""
        if (ray or {}).get("workers"):  # rollouts on Ray workers (other machines); the same trials
            import functools

            from mvp_tr.study.parallel import ray_evaluate, task_env

            return ray_evaluate(functools.partial(task_env, task, (camera,), image_size, dict(options)), contenders,
                                variations=variations, split=split, seed=seed, num_workers=ray["workers"],
                                max_steps=tasks.task_class(task).default_max_steps, progress=progress,
                                address=ray.get("address"))
        env = tasks.make_env(task, cameras=(camera,), image_size=image_size, seed=seed, num_envs=eval_envs, **options)
        try:
            return evaluate_protocol(env, contenders, variations=variations, seed=seed, progress=progress, split=split,
                                     after_trial=after_trial)
        finally:
            env.close()

    videos = trial_videos(run_log, keys.image_key(camera)) if log_cfg["video"] and run_log is not None else None
    trials = evaluate(env_cfg, after_trial=videos)  # videos of the task's own variations only
    log_trials(run_log, trials)
    close_logger(run_log)
    set_outcomes = {}
    for name, blocks in sets.items():
        outcomes = {alias: [] for alias in contenders}
        for block in blocks:
            for alias, ts in evaluate({**env_cfg, **block}).items():
                outcomes[alias] += [t.success for t in ts]
        set_outcomes[name] = {"env": blocks, "outcomes": outcomes}
    timings["evaluate_s"] = round(time.perf_counter() - t0 - timings["demos_s"] - timings["train_s"], 1)
    timings["total_s"] = round(time.perf_counter() - t0, 1)
    # what the result depends on besides task / demos / seed / split: a study pools seeds by it
    config = {"encoders": list(encoders), "controller": controller, "bc": dict(bc or {}),
              "bc_end_to_end": dict(bc_end_to_end or {}), "env_cfg": dict(env_cfg), "device": str(dev),
              **({"augment": _recorded_augment(augment)} if _augments(augment) else {}),  # off: as before it existed
              "collect_envs": None if collect_envs in (None, 1) else collect_envs,  # another dataset; eval_envs is not
              **({"ray_demos": ray["workers"]} if (ray or {}).get("workers") else {}),  # so is a Ray-collected one
              "encoder_defs": {c.alias: dict((encoder_defs or {}).get(c.alias) or {}) for c in choices}}
    notes = {f"{a} weights file": i["weights_file"] or "none (random init)" for a, i in infos.items()}
    results = build_results(task=task, demos=demos, seed=seed,
                            outcomes={a: [t.success for t in ts] for a, ts in trials.items()}, encoders=infos,
                            extra={**dict(extra or {}), "split": split, "camera": camera, "image_size": image_size,
                                   "device": str(dev), "eval_envs": eval_envs, "collect_envs": collect_envs,
                                   "config": config, "config_hash": run_hash,
                                   "arguments": hashed_arguments(arguments), "timings": timings, "notes": notes})
    for alias, ts in trials.items():
        results["encoders"][alias]["steps"] = [t.steps for t in ts]
    if set_outcomes:
        results["eval_sets"] = {name: {"env": s["env"], "encoders": {a: success_summary(o) for a, o in s["outcomes"].items()}}
                                for name, s in set_outcomes.items()}
    write_results(results, out)
    report = write_report(results, out)
    if split == "val":  # nobody may mistake these for test numbers
        title, _, rest = report.read_text().partition("\n")
        lo = keys.variation_id(0, "val")
        banner = (f"> **VALIDATION SPLIT** ({n_split} fixed positions off the test grid, variation ids "
                  f"{lo}-{lo + n_split - 1}): these numbers are for choosing defaults and hyper-parameters. "
                  "They are **not test results**; report the 16 test variations (`split=test`).")
        atomic_write_text(f"{title}\n\n{banner}\n{rest}", report)
    plot_success(results, out)
    swap_in(out, run_dir)
    return results


def compare(task: str, encoders: Sequence[str], *, run_dir: str | Path, demos: int = 80, seed: int = 0,
            variations: int | None = None, camera: str = "wrist", image_size: int = 224, **options) -> dict:
    """Compare encoders on one task under the paper's protocol: what ``recipes.compare`` (``mvp-compare``)
    runs, as a function (:func:`run_compare` with the recipe's defaults for the main choices).

    Args:
        task: task name (``tasks.list_tasks()``).
        encoders: aliases of ``encoder_defs``, registry names or aliases (``mae``, ``clip``,
            ``scratch_convnet``, ``mae_vit_tiny:random`` ...) and ``oracle_state``
            (:func:`resolve_encoders`).
        run_dir: where ``results.json``, ``report.md``, ``success.png`` and ``policies/<alias>/`` go.
        demos, seed, variations, camera, image_size: as in ``recipes/conf/compare.yaml`` (80 demos, seed 0,
            all 16 test variations, the wrist camera at 224 px).
        **options: the other arguments of :func:`run_compare`: ``encoder_defs`` (the recipe's
            ``mae_sim`` is ``{"mae_sim": {"name": "mae_vit_tiny_112", "weights": "sim"}}``), ``split``,
            ``device``, ``data_root``, ``progress``, ``resume``, ``overwrite``, ``env_cfg``, ``eval_sets``,
            ``collect_envs``, ``eval_envs``, ``ray``, ``augment``, and the ``controller`` / ``bc`` /
            ``bc_end_to_end`` sections, whose ``None`` means the library's defaults
            (:class:`mvp_tr.config.BCConfig`: MVP's 400 epochs with 40 of warm-up, as the recipe's ``bc``;
            for ``bc_end_to_end`` too, where the recipe's config trains 40).

    Returns:
        The ``results.json`` document.

    Raises:
        UserError: a bad input or missing weights, before any work (see :func:`run_compare`).

    Example:
        >>> import tempfile
        >>> compare("reach_block", ["oracle_state", "scratch_convnet"], run_dir=tempfile.mkdtemp(), demos=0)
        Traceback (most recent call last):
        mvp_tr.core.errors.UserError: demos must be a positive integer, got 0: pass e.g. demos=20
    """
    return run_compare(task=task, encoders=encoders, run_dir=run_dir, demos=demos, seed=seed, variations=variations,
                       camera=camera, image_size=image_size, **options)
