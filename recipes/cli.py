"""Shared recipe plumbing: process settings applied once at the entry point, user mistakes in one line."""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
from pathlib import Path

from mvp_tr.core.checkpoint import CheckpointError
from mvp_tr.core.errors import UserError

# Only errors that are the user's to fix. A CheckpointError always names a file the user gave or must
# place (a local weights path, a published download, a corrupt cache entry) and how to fix it. Any
# other exception, a ValueError or KeyError of our own included, is a bug: it keeps its traceback.
USER_ERRORS = (UserError, CheckpointError)


@contextlib.contextmanager
def user_errors():
    """Turn :class:`~mvp_tr.core.errors.UserError` and ``CheckpointError`` into ``error: <message>``
    and exit code 2; every other exception propagates with its traceback. A mistake leaves nothing
    behind: the run dir Hydra made for this run is removed when it holds only Hydra's own files.

    Set ``MVP_TR_DEBUG=1`` to see the full traceback of a user error too.
    """
    try:
        yield
    except USER_ERRORS as e:
        if os.environ.get("MVP_TR_DEBUG"):
            raise
        print(f"error: {e}", file=sys.stderr)
        discard_hydra_only_run_dir()
        sys.exit(2)


def discard_hydra_only_run_dir() -> None:
    """Remove this Hydra run's output dir if all it holds is ``.hydra/`` and the job's ``.log``: what
    Hydra writes before the recipe starts. A dir with anything else in it (a resumed run) is kept."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return
    out = Path(HydraConfig.get().runtime.output_dir)
    entries = list(out.iterdir()) if out.is_dir() else []
    if entries and all(p.name == ".hydra" or (p.is_file() and p.suffix == ".log") for p in entries):
        shutil.rmtree(out, ignore_errors=True)


def setup_process(recipe: str) -> dict:
    """Apply the process settings (:func:`mvp_tr.core.runtime.apply_process_settings`) and print
    them once, as the first line of the run's log. Every recipe's ``main`` calls it first."""
    from mvp_tr.core.runtime import apply_process_settings

    global _started
    _started = True
    settings = apply_process_settings()
    print(f"[{recipe}] process: " + ", ".join(f"{k}={v}" for k, v in settings.items()), flush=True)
    return settings


# ----------------------------------------------------------------------------- the command line
CONF_DIR = Path(__file__).resolve().parent / "conf"
# Sections whose entries are free-form (each checked where it is used: an env option by the task's
# config, an encoder entry by encoders.create_encoder): '+env.max_delta=0.05' adds to them. Every
# other '+key' names a key the recipe never reads.
OPEN_SECTIONS = frozenset({"encoder_defs", "env", "eval_sets", "studies", "device_options", "teleop"})
_started = False


def entry(main, config_name: str, argv: list[str] | None = None, *, config_dir: Path = CONF_DIR,
          interrupt: bool = True) -> None:
    """Run a Hydra recipe's ``main`` from the command line: every override is checked against the
    recipe's config first (:func:`check_overrides`), Hydra's own refusals exit 2 like ours, and
    Ctrl-C ends with one line and exit code 130 (:func:`_on_interrupt`). ``interrupt=False`` leaves
    Ctrl-C to the recipe: on the robot (``recipes.deploy``, ``recipes.record``) it is the operator's
    stop, which e-stops the episode or ends the session, and the recipe goes on to say what it kept."""
    import signal

    argv = sys.argv[1:] if argv is None else list(argv)
    if "--help" in argv or "-h" in argv:  # Hydra's own: --hydra-help
        try:
            print(recipe_help(main, config_name, config_dir=config_dir), flush=True)
        except BrokenPipeError:  # `--help | head`: the reader left; say nothing more (Python's own advice)
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(0)
    try:
        check_overrides(config_name, argv, config_dir=config_dir)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    if interrupt:
        signal.signal(signal.SIGINT, _on_interrupt)
    try:
        main()
    except KeyboardInterrupt:
        sys.exit(130)
    except SystemExit as e:
        if _interrupted:
            sys.exit(130)
        if e.code == 1 and not _started:      # Hydra refused the command line before the recipe ran
            sys.exit(2)
        raise


_interrupted = False


def _on_interrupt(signum, frame) -> None:
    """Ctrl-C: say so in one line, then unwind as any exception does (a writer removes its partial
    episode, envs close; what is published stays resumable, as after a kill -9). What the unwinding
    prints (a traceback rewritten by a library on its way out, EGL at teardown) goes to /dev/null.
    A second Ctrl-C ends the process at once."""
    global _interrupted
    if _interrupted:
        os._exit(130)
    _interrupted = True
    print("\ninterrupted; rerun the same command to resume", file=sys.stderr, flush=True)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 2)
    os.close(devnull)
    raise KeyboardInterrupt


def recipe_help(main, config_name: str, *, config_dir: Path = CONF_DIR) -> str:
    """A recipe's ``--help``: its usage (the module docstring's examples), its options as its YAML file has
    them (each with its comment, where the documentation lives), and the config groups it takes with their
    options. Hydra's own help is ``--hydra-help``."""
    import inspect

    module = sys.modules.get(getattr(main, "__module__", ""), None)
    usage = inspect.cleandoc(getattr(module, "__doc__", None) or "").split("\n\n")
    head = "\n\n".join(usage[:2]) if len(usage) > 1 and usage[1].lstrip().startswith("python -m") else usage[0]
    path = config_dir / f"{config_name}.yaml"
    groups = _groups(config_dir, path.read_text())
    lines = [head, "", f"Options ({path.relative_to(CONF_DIR.parent.parent)}; key=value, lists 'key=[a,b]', "
             "a sweep -m key=a,b):", "", path.read_text().rstrip()]
    if groups:
        lines += ["", "Config groups (group=option, or +group=option where the recipe has none by default):"]
        lines += [f"  {g}: {', '.join(options)}" for g, options in groups.items()]
    lines += ["", "--cfg job prints the composed config; --hydra-help Hydra's own flags."]
    return "\n".join(lines)


def _groups(config_dir: Path, text: str) -> dict[str, list[str]]:
    """The config groups a recipe takes: those its defaults list names, ``preset`` where its folder has one,
    and Hydra's launcher where its folder has the launcher configs; each with the options on disk."""
    import re

    names = re.findall(r"^\s*-\s*(?:optional\s+)?([\w/]+)\s*:", text, flags=re.M)
    compare_based = config_dir == CONF_DIR and re.search(r"^\s*-\s*compare\s*$", text, flags=re.M) is not None
    if compare_based or text.lstrip().startswith("# python -m recipes.compare"):
        names.append("preset")  # compare's own group, and of every recipe built on its config
    out = {}
    for name in dict.fromkeys(names):
        folder = config_dir / name
        if folder.is_dir():
            out[name] = sorted(p.stem for p in folder.glob("*.yaml"))
    launchers = config_dir / "hydra" / "launcher"  # the recipes in recipes/conf (compare and its studies)
    if launchers.is_dir():
        out["hydra/launcher"] = sorted(p.stem for p in launchers.glob("*.yaml"))
    return out


def check_overrides(config_name: str, argv: list[str], *, config_dir: Path = CONF_DIR) -> None:
    """Refuse a command line whose overrides the recipe would not read, before any work.

    A key that is not in the config (``demo=2`` for ``demos=2``) and an added one (``+demo=2``,
    which Hydra itself suggests and would then ignore) are one :class:`UserError` with a
    did-you-mean; ``+key`` is accepted only in a free-form section (:data:`OPEN_SECTIONS`, or one
    that is empty in the config), for a key that is there but null, and for a config group added
    whole (``+preset=paper``). Any other composition error
    (a group option that does not exist, a value of the wrong type) is the same one line. Command
    lines with Hydra's own flags (``--help``, ``--cfg``...) other than ``-m`` are left to Hydra.
    """
    if any(a.startswith("-") and a not in ("-m", "--multirun") for a in argv):
        return
    from hydra import compose, initialize_config_dir
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.override_parser.types import OverrideType
    from hydra.errors import HydraException
    from omegaconf import OmegaConf

    args = [a for a in argv if not a.startswith("-")]
    try:
        parsed = OverridesParser.create().parse_overrides(args)
    except HydraException as e:
        raise UserError(_one_line(e)) from None
    parsed = [o for o in parsed if not o.key_or_group.startswith("hydra")]
    plain = [f"{o.get_key_element()}={next(o.sweep_string_iterator())}" if o.is_sweep_override() else o.input_line
             for o in parsed]
    added = [(o, line) for o, line in zip(parsed, plain) if o.type in (OverrideType.ADD, OverrideType.FORCE_ADD)]

    def composed(overrides):
        with initialize_config_dir(config_dir=str(config_dir), version_base=None):
            return OmegaConf.to_container(compose(config_name, overrides=overrides), resolve=False)

    base = None
    try:
        base = composed([line for (o, line) in zip(parsed, plain) if (o, line) not in added])
        composed(plain)
    except HydraException as e:
        msg = str(e)
        if base is None:
            base = composed([])
        key = _unknown_key(msg)
        if key is not None:
            raise UserError(f"{key}: {_no_such_key(config_name, key, base)}") from None
        raise UserError(_one_line(e)) from None
    for o, line in added:
        key = o.key_or_group
        if (config_dir / key).is_dir():  # a config group added whole (+preset=paper): composed above, so it exists
            continue
        if o.value_type is not None and "/" not in key and not _may_add(base, key):
            raise UserError(f"{line}: {_no_such_key(config_name, key, base)} (a '+' adds a key the recipe never "
                            "reads, so it would be ignored)")


def _may_add(base: dict, key: str) -> bool:
    parts = key.split(".")
    if parts[0] in OPEN_SECTIONS:
        return True
    node = base
    for part in parts:
        if not isinstance(node, dict) or part not in node:
            return isinstance(node, dict) and not node and node is not base
        node = node[part]
    return node is None or node == {}


def _unknown_key(message: str) -> str | None:
    import re

    m = re.search(r"Could not override '([^']+)'", message)
    if m and "To append to your config" in message:
        return m.group(1)
    return None


def _no_such_key(config_name: str, key: str, base: dict) -> str:
    import difflib

    keys = list(_dotted(base))
    near = difflib.get_close_matches(key, keys, n=1, cutoff=0.6)
    hint = f"did you mean {near[0]}? " if near else ""
    return f"recipes.{config_name} has no option {key!r}; {hint}python -m recipes.{config_name} --cfg job lists them"


def _dotted(node: dict, prefix: str = ""):
    for k, v in node.items():
        if k == "hydra":
            continue
        yield prefix + str(k)
        if isinstance(v, dict):
            yield from _dotted(v, f"{prefix}{k}.")


def _one_line(e: BaseException) -> str:
    """Hydra's message and its cause's first line, on one line, without the config search path."""
    text = str(e).split("Config search path")[0]
    cause = e.__cause__
    if cause is not None:
        text += "\n" + str(cause).splitlines()[0]
        schema = getattr(getattr(cause, "object_type", None), "__name__", None)
        if getattr(cause, "full_key", None) and schema:  # a value of the wrong type: where the type is stated
            text += f"\n(the type of {cause.full_key} in recipes.schema.{schema})"
    lines = [ln.strip().rstrip(".:") for ln in text.splitlines() if ln.strip() and "HYDRA_FULL_ERROR" not in ln]
    return "; ".join(dict.fromkeys(lines))
