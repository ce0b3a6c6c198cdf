"""Recipe configs: dataclasses whose fields carry their own help, exposed as CLI flags.

Every field becomes ``--field-name``; ``--config FILE.json`` loads a JSON object
of field values first, and flags given on the command line override it.
Tuple fields take comma-separated values (``--tasks reach,push``). The
effective config is saved with each run (``config.json``).

A config that names a pipeline stage (``PRESET_STAGE``, a ``ClassVar``) also takes
``--preset cpu|paper|smoke`` (default ``cpu``): its defaults are then that
``rlaif pipeline`` preset's settings for the stage
(:func:`rlaif_recipes.pipeline.command_defaults`), so ``rlaif finetune`` alone
trains the critic ``rlaif pipeline`` trains. Order: the dataclass defaults <
the preset < ``--config`` < flags.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import typing
from pathlib import Path
from typing import Any, Sequence, TypeVar

from rlaif.pipeline.engine import settings_defaults
from rlaif.utils.config import field_caster

__all__ = ["cfg", "parse_config", "stage_presets", "config_to_dict", "start_run", "apply_preset"]

T = TypeVar("T")


def cfg(default: Any, help: str) -> Any:
    """A config field with a default and the help text shown by ``--help``."""
    if isinstance(default, (list, dict, set)):
        raise TypeError("use a tuple for sequence defaults")
    return dataclasses.field(default=default, metadata={"help": help})


_PRESET_DEST = "_pipeline_preset"  # not a field name: a config's own ``preset`` field is set by the preset's values


def stage_presets(cls: type) -> tuple[dict[str, dict[str, Any]], str] | None:
    """``({preset: field values}, default preset)`` for a config naming a pipeline stage (``PRESET_STAGE``), else
    ``None``."""
    stage = getattr(cls, "PRESET_STAGE", None)
    if stage is None:
        return None
    from rlaif_recipes.pipeline import DEFAULT_PRESET, PRESETS, command_defaults

    return {name: command_defaults(name, stage) for name in PRESETS}, DEFAULT_PRESET


def _shown(value: Any) -> Any:
    return ",".join(map(str, value)) if isinstance(value, tuple) else value


def _build_parser(cls: type, prog: str | None, description: str | None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=description)  # each help text states its default
    parser.add_argument("--config", type=str, default=None, help="JSON file of field values (flags override it)")
    presets, first = stage_presets(cls) or ({}, None)
    if presets:
        parser.add_argument("--preset", dest=_PRESET_DEST, choices=list(presets), default=first,
                            help=f"the defaults below: `rlaif pipeline --preset P`'s {cls.PRESET_STAGE} settings "
                                 f"({' | '.join(presets)}; `rlaif pipeline --help` describes them); flags and "
                                 f"--config override them (default: {first})")
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if presets and f.name == "preset":
            continue  # this recipe's own preset is one of the pipeline preset's values
        flag = "--" + f.name.replace("_", "-")
        tp = hints[f.name]
        default = presets[first].get(f.name, f.default) if presets else f.default
        others = "".join(f"; --preset {name}: {_shown(v.get(f.name, f.default))}" for name, v in presets.items()
                         if name != first and v.get(f.name, f.default) != default)
        if tp is bool or (typing.get_origin(tp) is typing.Union and set(typing.get_args(tp)) == {bool, type(None)}):
            parser.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=argparse.SUPPRESS,
                                help=f"{f.metadata.get('help', '')} (default: {default}{others})")
        else:
            parser.add_argument(flag, dest=f.name, type=field_caster(tp), default=argparse.SUPPRESS,
                                help=f"{f.metadata.get('help', '')} (default: {_shown(default)}{others})")
    return parser


def parse_config(cls: type[T], argv: Sequence[str] | None = None, *, prog: str | None = None) -> T:
    """Parse ``argv`` into a ``cls`` instance (defaults < ``--preset``'s values < ``--config`` file < flags)."""
    parser = _build_parser(cls, prog, (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else None)
    args = parser.parse_args(argv)
    presets = stage_presets(cls)
    values: dict[str, Any] = dict(presets[0][getattr(args, _PRESET_DEST)]) if presets else {}
    if args.config:
        path = Path(args.config)
        try:
            loaded = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            parser.error(f"cannot read config file {path}: {exc}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(loaded) - names
        if unknown:
            parser.error(f"unknown fields in {path}: {sorted(unknown)}; valid fields: {sorted(names)}")
        hints = typing.get_type_hints(cls)
        for k, v in loaded.items():
            values[k] = tuple(v) if typing.get_origin(hints[k]) is tuple else v
    for f in dataclasses.fields(cls):
        if hasattr(args, f.name):  # given on the command line (``none`` included, for Optional fields)
            values[f.name] = getattr(args, f.name)
    try:
        return cls(**values)
    except (TypeError, ValueError, FileNotFoundError) as exc:
        parser.error(str(exc))
        raise  # unreachable
    except KeyError as exc:  # an unknown name (task, split): its message, without KeyError's quoting
        parser.error(str(exc.args[0]) if exc.args else repr(exc))
        raise  # unreachable


def apply_preset(config: Any, presets: dict[str, dict[str, Any]]) -> None:
    """Fill every field of ``config`` left ``None`` from ``presets[config.preset]`` (unknown preset: ValueError)."""
    if config.preset not in presets:
        raise ValueError(f"unknown preset {config.preset!r}; choose one of {', '.join(presets)}")
    for k, v in presets[config.preset].items():
        if getattr(config, k) is None:
            setattr(config, k, v)


def config_to_dict(config: Any) -> dict[str, Any]:
    return json.loads(json.dumps(dataclasses.asdict(config)))


class InputError(FileNotFoundError):
    """An input a recipe needs is missing; ``rlaif`` prints it as a usage error, without a traceback."""


def require_dir(flag: str, path: str | None, marker: str, hint: str) -> None:
    """Refuse, before any work, a directory argument that lacks the file its producer writes last.

    Called at the top of a recipe's ``run`` (not in its config: the pipeline builds every stage's config
    before the earlier stages have written their outputs)."""
    if path is not None and not (Path(path) / marker).exists():
        raise InputError(f"{flag} {path}: no {marker} there; {hint}")


RUN_FREE_FIELDS = ("progress", "threads", "device", "save_every", "logger")
"""Fields a resumed run may change: they change how a run is executed and shown, never what it computes."""


def check_resume(config: Any, *, resumes: str, free: Sequence[str] = RUN_FREE_FIELDS) -> None:
    """Refuse (:class:`InputError`, naming the fields) to resume ``config.out`` under other settings.

    When ``config.out`` holds saved progress (``resumes``, a path inside it) beside an earlier ``config.json``, the
    run is a resumption and must be the same run: a field outside ``free`` that differs is refused, because
    continuing a run under other settings mixes two runs in one result; a field added since the run was saved
    counts as its default there. A recipe that starts several runs (``compare-rewards``) checks them all with this
    before the first one starts."""
    out = Path(config.out)
    saved = out / "config.json"
    if not ((out / resumes).exists() and saved.exists()):
        return
    now, before = config_to_dict(config), json.loads(saved.read_text())
    # a field the saved run predates ran as its default then (as the pipeline reads a stage's record): a value
    # other than that is a change too (a default left unset, None, is filled from a preset: not compared)
    [defaults] = settings_defaults([config])
    before = {**{k: v for k, v in defaults.items() if v is not None}, **before}
    changed = sorted(k for k in now if k not in free and k in before and before[k] != now[k])
    if changed:
        diff = ", ".join(f"{k}: {before[k]!r} -> {now[k]!r}" for k in changed)
        flags = " ".join(_flag(k, before[k]) for k in changed)
        raise InputError(f"{out} holds a run with other settings ({diff}); resume it with the same flags "
                         f"({flags}), or choose another --out")


def _flag(field: str, value: Any) -> str:
    """The command-line flag that sets ``field`` to ``value`` (as ``parse_config`` reads it)."""
    name = field.replace("_", "-")
    if isinstance(value, bool):
        return f"--{name}" if value else f"--no-{name}"
    if isinstance(value, (list, tuple)):
        value = ",".join(str(v) for v in value)
    return f"--{name} {'none' if value is None else value}"


def start_run(config: Any, *, resumes: str | None = None, free: Sequence[str] = RUN_FREE_FIELDS) -> Path:
    """Create ``config.out`` and save the effective config there as ``config.json``.

    ``resumes``: the path, inside ``config.out``, of the saved progress this recipe resumes from (a checkpoint
    directory, a state file); a resumption under other settings is refused (:func:`check_resume`).
    """
    if resumes is not None:
        check_resume(config, resumes=resumes, free=free)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(config_to_dict(config), indent=2))
    return out
