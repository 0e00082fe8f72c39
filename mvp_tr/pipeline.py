"""The compare pipeline: demos -> (cached features | pixels) -> BC -> fixed-variation protocol -> report.

``recipes/compare.py`` only wires its Hydra config to :func:`run_compare`; every loop lives here
or one layer further down (``mvp_tr.data``, ``mvp_tr.bc``, ``mvp_tr.evaluate``).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from mvp_tr.core import keys
from mvp_tr.core.checkpoint import CheckpointError
from mvp_tr.core.errors import UserError
from mvp_tr.bc import BCConfig, train_bc
from mvp_tr.evaluate import Contender, evaluate_protocol
from mvp_tr.policy import ControllerConfig, make_policy
from mvp_tr.report import build_results, plot_success, write_report, write_results

__all__ = ["EncoderChoice", "resolve_encoders", "preflight", "check_env_inputs", "check_count", "build_encoder",
           "prepare_demos", "train_contender", "run_compare"]

ENCODER_OPTIONS = ("finetune", "seed", "precision", "feature")  # what an encoder_defs entry may add to create_encoder


@dataclass
class EncoderChoice:
    """One entry of ``encoders=[...]``: the alias shown in reports, a registry name and weights.

    ``weights`` is ``published``, ``random``, a file path, or ``embedded`` (the project's own
    MAE, pre-trained on sim frames on first use: :func:`mvp_tr.mae.embedded_encoder_path`).
    """

    alias: str
    name: str
    weights: str = "published"
    options: dict = field(default_factory=dict)


def resolve_encoders(spec: Sequence[str] | str, defs: Mapping[str, Mapping] | None = None) -> list[EncoderChoice]:
    """Turn ``encoders=[...]`` into choices.

    Each item is an alias defined in ``defs`` (the config's ``encoder_defs``), or a registry name
    or alias (``mae``, ``clip``, ``r3m`` ... mean what they mean to ``encoders.create_encoder``),
    optionally with weights after a colon: ``mae_vit_small:random``, ``mae_vit_tiny:/path/encoder.pth``.
    Registry names default to ``published`` weights, ``scratch*`` to ``random``.

    Raises:
        UserError: not a list, empty, an item listed twice, or a ``defs`` entry without ``name``.

    Example:
        >>> [(c.name, c.weights) for c in resolve_encoders(["clip", "mae_vit_tiny:random"])]
        [('clip', 'published'), ('mae_vit_tiny', 'random')]
    """
    if isinstance(spec, str) or not isinstance(spec, Sequence):
        raise UserError(f"encoders must be a list such as 'encoders=[mae_sim,scratch_convnet]' (quote it in the shell), "
                        f"got {spec!r}")
    if len(spec) == 0:
        raise UserError("encoders is empty: name at least one, e.g. 'encoders=[mae_sim]'")
    defs = defs or {}
    out, seen = [], set()
    for item in spec:
        item = str(item)
        if item in seen:
            raise UserError(f"encoder {item!r} is listed twice in encoders")
        seen.add(item)
        if item in defs:
            d = dict(defs[item] or {})
            if "name" not in d:
                raise UserError(f"encoder_defs.{item} needs a 'name' (a registry name, see python -m encoders list)")
            out.append(EncoderChoice(alias=item, name=str(d.pop("name")), weights=str(d.pop("weights", "published")),
                                     options=d))
            continue
        name, _, weights = item.partition(":")
        out.append(EncoderChoice(alias=item, name=name,
                                 weights=weights or ("random" if name.startswith("scratch") else "published")))
    return out


def _check_choice(c: EncoderChoice, missing: list[str]) -> str:
    """One contender's preflight: its note, or UserError; an offline missing published file goes to ``missing``."""
    from encoders import fetch_published
    from encoders.registry import get_entry
    from encoders.weights import offline, pinned_revision, published_cache_path, published_url, read_weights

    try:
        entry = get_entry(c.name)
    except ValueError as e:  # the registry's message: close matches and the known names
        raise UserError(str(e)) from None
    cfg = entry.cfg
    label = f"{c.alias} ({cfg.name})"
    unknown = sorted(set(c.options) - set(ENCODER_OPTIONS))
    if unknown:
        raise UserError(f"unknown option(s) {unknown} in its encoder_defs entry; valid: {list(ENCODER_OPTIONS)}")
    if c.options.get("feature") not in (None, *cfg.feature_dims):
        raise UserError(f"{cfg.name} has no feature mode {c.options['feature']!r}; "
                        f"choose one of {sorted(cfg.feature_dims)}")
    if c.weights == "random":
        return f"{label}: random init"
    if c.weights == "embedded":
        from mvp_tr.mae import embedded_encoder_info

        info = embedded_encoder_info()
        if cfg.family != "mae" or cfg.arch != info["arch"].removeprefix("mae_"):
            raise UserError(f"weights 'embedded' are the project's {info['arch']} MAE and do not fit {cfg.name}; "
                            f"use them with name {info['arch']}_{info['img_size']}")
        if info["finished"]:
            return f"{label}: embedded MAE, cached at {info['file']} ({info['description']})"
        return (f"{label}: the embedded MAE is not built yet: it is pre-trained (its full schedule, "
                f"{info['schedule_epochs']} epochs on rendered sim frames; minutes on a CPU) before {c.alias} "
                f"trains, then cached at {info['file']}")
    if c.weights == "published":
        if not cfg.has_published:
            raise UserError(f"{cfg.name} has no published weights: use '{cfg.name}:random' or '{cfg.name}:<file path>'")
        try:
            return f"{label}: published weights verified at {fetch_published(cfg)}"
        except CheckpointError:
            dest = published_cache_path(cfg)
            if not (offline() and not dest.exists()):
                raise  # downloads are on and failed, or the cached file failed verification (and was deleted)
            missing.append(f"{label}: {published_url(cfg, pinned_revision(cfg))} -> {dest}")
            return ""
    w = read_weights(entry, Path(c.weights).expanduser())  # exists, is safe to read, declares a fitting arch
    return f"{label}: {w.description}"


def preflight(choices: Sequence[EncoderChoice]) -> list[str]:
    """Resolve every contender and check its weights before any work (demos, pre-training, training).

    Published files must be in the verified cache (or the Hugging Face cache); online a missing one
    is downloaded and verified now. Local files must exist, be safe to read and declare a fitting
    architecture. The embedded MAE is not missing when it is not built yet: the note says it will
    be pre-trained, and where it will be cached.

    Returns:
        One line per contender saying what it will use.

    Raises:
        UserError: one message listing every problem, each missing published file with its URL
            and the path under ``$MVP_TR_HOME/weights`` to place it at.

    Example:
        >>> preflight(resolve_encoders(["mae_vit_tiny:random"]))
        ['mae_vit_tiny:random (mae_vit_tiny): random init']
    """
    notes, missing, problems = [], [], []
    for c in choices:
        try:
            note = _check_choice(c, missing)
        except (UserError, CheckpointError) as e:
            problems.append(f"{c.alias}: {e}")
            continue
        if note:
            notes.append(note)
    if missing:
        problems.insert(0, f"{len(missing)} weight file(s) missing and downloads are off (HF_HUB_OFFLINE/"
                           "MVP_TR_OFFLINE), so nothing was run; download each elsewhere and place it at the path "
                           "shown: " + "; ".join(missing))
    if problems:
        raise UserError(" | ".join(problems))
    return notes


def check_count(name: str, value, *, low: int = 1, high: int | None = None, example: str = "") -> int:
    """``value`` as an int in ``[low, high]``, else a UserError naming the option (bools are refused).

    Example:
        >>> check_count("demos", 20)
        20
    """
    if isinstance(value, bool) or not isinstance(value, int) or value < low or (high is not None and value > high):
        rng = f"an integer in [{low}, {high}]" if high is not None else ("a positive integer" if low == 1
                                                                          else f"an integer >= {low}")
        hint = f": pass e.g. {example}" if example else ""
        raise UserError(f"{name} must be {rng}, got {value!r}{hint}")
    return value


def check_env_inputs(task: str, *, cameras, image_size: int, seed: int, max_steps: int | None = None,
                     env_cfg: Mapping | None = None) -> dict:
    """Check what a user asked of a task before any work: its name, cameras, frame size, seed, robot.

    Returns:
        The ``tasks.make_env`` options of ``env_cfg`` that change the env (``mvp_tr.data.env_options``).

    Raises:
        UserError: the first bad value, named with how to fix it.

    Example:
        >>> check_env_inputs("reach_block", cameras=["wrist"], image_size=224, seed=0, env_cfg={"robot": "embedded"})
        {}
    """
    import tasks

    from mvp_tr.data import env_options

    if not isinstance(task, str) or task not in tasks.list_tasks():
        raise UserError(f"unknown task {task!r}; available: {tasks.list_tasks()}")
    cams = [cameras] if isinstance(cameras, str) else list(cameras) if isinstance(cameras, Sequence) else None
    if not cams:
        raise UserError(f"cameras must be a non-empty list of camera names, got {cameras!r}: pass e.g. cameras=[wrist]")
    for cam in cams:
        if cam not in keys.CAMERAS:
            raise UserError(f"unknown camera {cam!r}; available: {list(keys.CAMERAS)}")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise UserError(f"seed must be an integer, got {seed!r}")
    env = env_options(env_cfg)
    try:  # the task layer's config schema: pure validation of these values, no simulator is built
        tasks.TaskConfig.from_kwargs(task, cameras=tuple(cams), image_size=image_size, max_steps=max_steps, **env)
    except ValueError as e:
        raise UserError(str(e)) from None
    if env.get("robot") == "menagerie":
        from tasks.robots import find_menagerie_xml

        try:
            find_menagerie_xml(env.get("menagerie_path"))
        except ValueError as e:
            raise UserError(str(e)) from None
    return env


def _check_section(section: str, cls, values: Mapping, **fixed) -> None:
    names = {f.name for f in dataclasses.fields(cls)} - set(fixed)
    unknown = sorted(set(values) - names)
    if unknown:
        raise UserError(f"{section} has unknown option(s) {unknown}; valid: {sorted(names)}")
    try:
        cls(**fixed, **values)
    except ValueError as e:  # the config's own __post_init__ checks
        raise UserError(f"{section}: {e}") from None


def build_encoder(choice: EncoderChoice, *, progress: bool = True):
    """``create_encoder`` for a choice; ``weights: embedded`` is the project's own sim-pretrained MAE."""
    from encoders import create_encoder

    weights = choice.weights
    if weights == "embedded":
        from mvp_tr.mae import embedded_encoder_path

        weights = str(embedded_encoder_path(progress=progress))
    return create_encoder(choice.name, weights=weights, **choice.options)


def _provenance(choice: EncoderChoice, encoder) -> dict:
    """Which file a contender's weights came from (results.json), and for the embedded MAE whether
    its pre-training ran its whole schedule."""
    if choice.weights == "random":
        return {"weights_file": None}
    if choice.weights == "published":
        from encoders.weights import published_cache_path

        return {"weights_file": str(published_cache_path(encoder.cfg))}
    if choice.weights == "embedded":
        from mvp_tr.mae import embedded_encoder_info

        info = embedded_encoder_info()
        return {"weights_file": info["file"], "pretraining": {k: info[k] for k in
                                                              ("frames", "epochs", "schedule_epochs", "finished")}}
    return {"weights_file": str(Path(choice.weights).expanduser())}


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
    encoder = build_encoder(choice, progress=progress)  # the embedded MAE is pre-trained here on first use
    t_built = time.perf_counter()
    ccfg = ControllerConfig(feature_dim=encoder.embed_dim, **dict(controller))
    info = {"name": encoder.name, "weights": encoder.weights_description, "weights_id": encoder.weights_id,
            "trainable": bool(encoder.trainable), **_provenance(choice, encoder)}
    if "pretraining" in info:  # the report's weights column says which embedded model this was
        pt = info["pretraining"]
        state = "full schedule" if pt["finished"] else "UNFINISHED"
        info["weights"] = (f"embedded MAE, {state} ({pt['epochs']:g} of {pt['schedule_epochs']} epochs): "
                           f"{info['weights']}")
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
                encoder_s=round(t_built - t0, 2), features_s=round(t1 - t_built, 2), bc_s=round(result.seconds, 2))
    return contender, info


def run_compare(*, task: str, encoders: Sequence[str], demos: int, variations: int, seed: int, camera: str,
                image_size: int, run_dir: str | Path, encoder_defs: Mapping | None = None,
                controller: Mapping | None = None, bc: Mapping | None = None, bc_end_to_end: Mapping | None = None,
                data_root: str | None = None, progress: bool = True, env_cfg: Mapping | None = None,
                echo: Callable[[str], None] = print) -> dict:
    """Collect or reuse demos, train one policy per encoder, evaluate all under the protocol, report.

    Every input is checked first, and every contender's weights by :func:`preflight` (whose notes
    go to ``echo``), so a mistake or a missing file fails in seconds, before any demo, pre-training
    or training. Writes ``results.json``, ``report.md``, ``success.png`` and one
    ``policies/<alias>/policy.pt`` per model into ``run_dir``; returns the results dict.
    ``env_cfg`` holds extra ``tasks.make_env`` options (``robot="menagerie"``, ``menagerie_path=...``).

    Raises:
        UserError: a bad input or missing weights (one message listing every missing file).
    """
    import tasks

    env_cfg = check_env_inputs(task, cameras=[camera], image_size=image_size, seed=seed, env_cfg=env_cfg)
    check_count("demos", demos, example="demos=20")
    check_count("variations", variations, high=keys.NUM_VARIATIONS, example=f"variations={keys.NUM_VARIATIONS}")
    controller = dict(controller or {})
    if controller.get("hidden") is None:  # the task's own width (PickSink: [512, 256, 128])
        controller["hidden"] = list(tasks.task_class(task).controller_hidden)
    _check_section("controller", ControllerConfig, controller, feature_dim=1)
    _check_section("bc", BCConfig, bc or {})
    _check_section("bc_end_to_end", BCConfig, bc_end_to_end or {})
    choices = resolve_encoders(encoders, encoder_defs)
    for note in preflight(choices):
        echo(f"[preflight] {note}")
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    timings, t0 = {}, time.perf_counter()
    dataset = prepare_demos(task, demos, camera=camera, image_size=image_size, seed=seed,
                            data_root=data_root, progress=progress, env_cfg=env_cfg)
    timings["demos_s"] = round(time.perf_counter() - t0, 1)
    cache_root = str(Path(data_root) / "features") if data_root else None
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
                            encoders=infos, extra={"camera": camera, "image_size": image_size, "timings": timings,
                                                   "notes": {f"{a} weights file": i["weights_file"] or "none (random "
                                                             "init)" for a, i in infos.items()}})
    for alias, ts in trials.items():
        results["encoders"][alias]["steps"] = [t.steps for t in ts]
    write_results(results, run_dir)
    write_report(results, run_dir)
    plot_success(results, run_dir)
    return results
