"""Command-line options generated from a config dataclass's fields, so a new field is a new flag.

A field's name, type and default come from the dataclass; its help and command-line hints from the
field's metadata, written with `option(...)` (or `not_cli(why=...)` for a field with no flag):

    @dataclass
    class TrainConfig:
        phase: str = option(help="phase to train", argument=True, choices=PHASES)
        steps: int = option(1000, "optimizer steps", min=1)
        teachers: dict = option(factory=dict, help="...", flag="--teacher", cli_type=list[str], parse=_teachers)

`typer_command(app, TrainConfig, fn)` adds `fn` to a typer app as a command whose parameters are those
fields: `--log-every` for `log_every`, `--progress/--no-progress` for a bool, a repeatable option for
a list, a positional argument where `argument=True`. `fn` gets the parsed values as keyword
arguments of the dataclass (`TrainConfig(**values)`), after the `choices` and `parse` checks, whose
errors name the flag, what was expected and what was given. Typer itself checks `min`/`max`.

A field type typer cannot parse (a dict, say) needs `cli_type` and `parse`, or `not_cli(why=...)`:
`typer_command` raises TypeError naming the field otherwise, so such a field cannot be forgotten.
Fields with `init=False` (derived values) are not options.
"""

from __future__ import annotations

import dataclasses
import inspect
import types
import typing
from dataclasses import MISSING
from typing import Any, Callable, Optional, Sequence, Union

KEYS = {"help", "argument", "flag", "metavar", "min", "max", "choices", "cli_type", "parse", "cli_default",
        "panel"}
SCALARS = (str, int, float, bool)


def option(default: Any = MISSING, help: str = "", *, factory: Any = MISSING, **cli) -> Any:
    """A dataclass field with its help text and command-line hints in `metadata`:
    argument (positional), flag (another spelling, e.g. "--teacher"), metavar, min, max,
    choices (checked before the dataclass is built), cli_type + parse (the flag's type and a function
    from its value to the field's, raising ValueError), cli_default (the flag's default where it is not
    the field's: what parse turns into it; a list flag's is []), panel (the --help section)."""
    unknown = set(cli) - KEYS
    if unknown:
        raise TypeError(f"option(): unknown keys {sorted(unknown)}; expected some of {sorted(KEYS - {'help'})}")
    return dataclasses.field(default=default, default_factory=factory, metadata={"help": help, **cli})


def not_cli(default: Any = MISSING, *, why: str, factory: Any = MISSING) -> Any:
    """A dataclass field deliberately without a flag; `why` says why (checked by the tests)."""
    if not why:
        raise TypeError("not_cli(): give the reason the field has no flag (why=...)")
    return dataclasses.field(default=default, default_factory=factory, metadata={"cli": False, "why": why})


@dataclasses.dataclass(frozen=True)
class CliField:
    name: str
    type: Any            # what typer parses (the field's type, or its cli_type)
    default: Any         # `...` when required
    decls: tuple[str, ...]  # option spellings; () for a positional argument
    meta: dict

    @property
    def hint(self) -> str:
        """How errors name it: --flag, or the argument's metavar."""
        return self.decls[0].split("/")[0] if self.decls else self.name.upper()

    @property
    def is_list(self) -> bool:
        return _base(self.type)[1]


def _base(tp: Any) -> tuple[Any, bool]:
    """(scalar type, is a list) of X, Optional[X], list[X]; (None, False) if typer cannot parse it."""
    origin = typing.get_origin(tp)
    if origin is Union or origin is types.UnionType:  # Optional[X], X | None
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _base(args[0]) if len(args) == 1 else (None, False)
    if origin in (list, Sequence):
        (arg,) = typing.get_args(tp) or (None,)
        return (arg if arg in SCALARS else None), True
    return (tp if tp in SCALARS else None), False


def cli_fields(cls: type) -> list[CliField]:
    """The fields of `cls` that are command-line parameters, in field order."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        if not f.init or f.metadata.get("cli", True) is False:
            continue
        meta = dict(f.metadata)
        tp = meta.get("cli_type", hints[f.name])
        base, is_list = _base(tp)
        if base is None:
            raise TypeError(f"{cls.__name__}.{f.name}: type {tp!r} has no command-line form; give it "
                            "option(..., cli_type=..., parse=...) or not_cli(why=...)")
        if "cli_type" in meta and "parse" not in meta:
            raise TypeError(f"{cls.__name__}.{f.name}: cli_type needs parse (the flag's value -> the field's)")
        if "cli_default" in meta:
            default = meta["cli_default"]
        elif "cli_type" in meta:  # the flag's default is in the flag's type, not the field's
            if not is_list:
                raise TypeError(f"{cls.__name__}.{f.name}: give cli_default (the {tp!r} flag's default)")
            default = []
        elif f.default is not MISSING:
            default = f.default
        elif f.default_factory is not MISSING:
            default = f.default_factory()
        else:
            default = ...
        kebab = f.name.replace("_", "-")
        if meta.get("argument"):
            decls: tuple[str, ...] = ()
        elif "flag" in meta:
            decls = (meta["flag"],)
        elif base is bool and not is_list:
            decls = (f"--{kebab}/--no-{kebab}",)
        else:
            decls = (f"--{kebab}",)
        out.append(CliField(f.name, tp, default, decls, meta))
    return out


def _help(f: CliField) -> str:
    text = f.meta.get("help", "")
    if "choices" in f.meta:
        text = f"{text}; one of {list(f.meta['choices'])}" if text else f"one of {list(f.meta['choices'])}"
    return text


def _param(f: CliField) -> inspect.Parameter:
    import typer

    kw: dict = {"help": _help(f)}
    for key in ("min", "max", "metavar"):
        if key in f.meta:
            kw[key] = f.meta[key]
    if "panel" in f.meta:
        kw["rich_help_panel"] = f.meta["panel"]
    info = typer.Argument(f.default, **kw) if not f.decls else typer.Option(f.default, *f.decls, **kw)
    return inspect.Parameter(f.name, inspect.Parameter.POSITIONAL_OR_KEYWORD, default=info, annotation=f.type)


def values_to_kwargs(fields: Sequence[CliField], values: dict) -> dict:
    """Parsed command-line values -> keyword arguments of the dataclass (choices checked, parse applied)."""
    import typer

    out = {}
    for f in fields:
        v = values[f.name]
        if f.is_list and v is not None:
            v = list(v)
        if "parse" in f.meta:
            try:
                v = f.meta["parse"](v)
            except ValueError as e:
                raise typer.BadParameter(str(e), param_hint=f.hint) from None
        choices = f.meta.get("choices")
        if choices is not None and v is not None and v not in choices:
            raise typer.BadParameter(f"expected one of {list(choices)}, got {v!r}", param_hint=f.hint)
        out[f.name] = v
    return out


def typer_command(app, cls: type, fn: Callable[..., Any], *, name: Optional[str] = None, **command_kw) -> Callable:
    """Add `fn(**kwargs of cls)` to the typer `app` as a command with one parameter per field of `cls`
    (its docstring is the command's help)."""
    fields = cli_fields(cls)

    def command(**values):
        return fn(**values_to_kwargs(fields, values))

    command.__signature__ = inspect.Signature([_param(f) for f in fields])
    command.__name__, command.__doc__ = fn.__name__, fn.__doc__
    command.__module__, command.__qualname__ = fn.__module__, fn.__qualname__
    app.command(name or fn.__name__.replace("_", "-"), **command_kw)(command)
    return command
