"""The contenders of a comparison: encoder entries resolved and their weights checked before any work.

``resolve_encoders`` turns ``encoders=[...]`` (recipe aliases, registry names, ``name:weights``)
into :class:`EncoderChoice` s; :func:`preflight` checks every weight file exists (or downloads it
when online) and names every missing one in a single :class:`~mvp_tr.core.errors.UserError`,
before demos are collected, an encoder is pre-trained or a policy is trained.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from mvp_tr.core.checkpoint import CheckpointError
from mvp_tr.core.errors import UserError
from mvp_tr.core.keys import ORACLE

__all__ = ["ENCODER_OPTIONS", "EncoderChoice", "resolve_encoders", "preflight", "check_oracle"]


ENCODER_OPTIONS = ("finetune", "seed", "precision", "feature")  # what an encoder_defs entry may add to create_encoder
#: the privileged-state contender: the same controller and BC on the task's privileged state
#: (``("observation", "privileged")``: what its expert reads) plus proprio, no pixels; the
#: pipeline's upper bound on a task


def check_oracle(task: str, choices) -> None:
    """Refuse ``oracle_state`` on a task that declares no privileged state (one line naming it).

    Example:
        >>> check_oracle("reach_block", resolve_encoders(["oracle_state"]))
    """
    if not any(c.name == ORACLE for c in choices):
        return
    import tasks

    if not tasks.task_class(task).privileged_names:
        raise UserError(f"oracle_state needs the task's privileged state, and task {task!r} declares none "
                        "(its core has no privileged_names: a real robot, or a gymnasium env made without them)")


@dataclass
class EncoderChoice:
    """One entry of ``encoders=[...]``: the alias shown in reports, a registry name and weights.

    ``weights`` is ``published``, ``random``, a file path, or ``sim`` (the project's own
    MAE, pre-trained on sim frames on first use: :func:`mvp_tr.mae.sim.mae_sim_path`).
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
        if name == ORACLE:
            if weights:
                raise UserError(f"{ORACLE} has no weights (it reads the task's privileged state): write '{ORACLE}'")
            out.append(EncoderChoice(alias=item, name=ORACLE, weights="none"))
            continue
        out.append(EncoderChoice(alias=item, name=name,
                                 weights=weights or ("random" if name.startswith("scratch") else "published")))
    return out


def _check_choice(c: EncoderChoice, missing: list[str]) -> str:
    """One contender's preflight: its note, or UserError; an offline missing published file goes to ``missing``."""
    from encoders import fetch_published
    from encoders.registry import get_entry
    from encoders.weights import offline, pinned_revision, published_cache_path, published_url, read_weights

    if c.name == ORACLE:
        return f"{c.alias}: the task's privileged state and proprio, no pixels (the pipeline's upper bound)"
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
    if c.weights == "sim":
        from mvp_tr.mae.sim import mae_sim_info, shipped_for

        info = mae_sim_info()
        if cfg.family != "mae" or cfg.arch != info["arch"].removeprefix("mae_"):
            raise UserError(f"weights 'sim' are the project's {info['arch']} MAE and do not fit {cfg.name}; "
                            f"use them with name {info['arch']}_{info['img_size']}")
        if info["finished"]:
            return f"{label}: sim MAE, cached at {info['file']} ({info['description']})"
        rec = shipped_for(info["file"])
        if rec is not None:
            return (f"{label}: the shipped sim MAE (sha256 {rec['sha256'][:12]}…) is installed at {info['file']} "
                    f"before {c.alias} trains; MVP_TR_BUILD_MAE_SIM=1 pre-trains it here instead")
        return (f"{label}: the sim MAE is not built yet: it is pre-trained (its full schedule, "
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
    architecture. The sim MAE is not missing when it is not built yet: the note says it will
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
