"""Click options built from the stages' options dataclasses (options.py), the parameter types they
need (WxH sizes, comma-separated numbers, devices) and the checks on output paths. Generic: it knows
no command; cli.py declares the commands with it."""

from __future__ import annotations

import os
from dataclasses import fields
from pathlib import Path
from typing import NamedTuple, get_args, get_type_hints

import click

from .options import CLI, cli_fields, default_of, flag_of


class SizeType(click.ParamType):
    """WIDTHxHEIGHT -> (width, height); with ``allow_none``, 'none' -> None."""

    name = "WxH"

    def __init__(self, allow_none: bool = False):
        self.allow_none = allow_none

    def get_metavar(self, param, ctx=None) -> str:
        return "WxH" + ("|none" if self.allow_none else "")

    def convert(self, value, param, ctx):
        if value is None or isinstance(value, tuple):
            return value
        if self.allow_none and str(value).lower() == "none":
            return None
        try:
            w, h = (int(v) for v in str(value).lower().split("x"))
        except ValueError:
            self.fail(f"expected WIDTHxHEIGHT, got {value!r}", param, ctx)
        if w <= 0 or h <= 0:
            self.fail(f"size must be positive, got {value!r}", param, ctx)
        return w, h


class NumbersType(click.ParamType):
    """Comma-separated numbers -> a tuple of floats; ``count`` of them when given."""

    name = "A,B,..."

    def __init__(self, count: int | None = None, example: str = "fx,fy,cx,cy"):
        self.count, self.example = count, example

    def convert(self, value, param, ctx):
        if value is None or isinstance(value, tuple):
            return value
        try:
            numbers = tuple(float(v) for v in str(value).replace(",", " ").split())
        except ValueError:
            self.fail(f"expected numbers {self.example}, got {value!r}", param, ctx)
        if self.count is not None and len(numbers) != self.count:
            self.fail(f"expected {self.count} numbers {self.example}, got {len(numbers)}", param, ctx)
        return numbers


SIZE, SIZE_OR_NONE, INTRINSICS = SizeType(), SizeType(allow_none=True), NumbersType(4)


class PointingChoice(click.Choice):
    """A case-insensitive choice whose refusal of a value another command takes says where it goes."""

    def __init__(self, choices, elsewhere: dict[str, str]):
        super().__init__(choices, case_sensitive=False)
        self.elsewhere = elsewhere

    def convert(self, value, param, ctx):
        hint = self.elsewhere.get(str(value).lower())
        if hint is not None and str(value).lower() not in self.choices:
            self.fail(f"{value!r} is not one of {', '.join(map(repr, self.choices))}: {hint}", param, ctx)
        return super().convert(value, param, ctx)


def _check_device(ctx, param, value: str) -> str:
    """A torch device this machine has, or a usage error naming the ones it has."""
    from .model.precision import device_problem

    if problem := device_problem(value):
        raise click.BadParameter(problem)
    return value


class StageOption(click.Option):
    """An option made from a field of a stage's options dataclass (``field_of`` names it), so a test can
    check that its default is the dataclass's."""

    def __init__(self, *args, field_of: tuple[type, str], **kwargs):
        super().__init__(*args, **kwargs)
        self.field_of = field_of

    def get_help_extra(self, ctx: click.Context):
        """Click's help extras, a default shown as typed (0.02,0.1) rather than in parentheses."""
        extra = super().get_help_extra(ctx)
        if isinstance(self.show_default, str) and extra.get("default") == f"({self.show_default})":
            extra["default"] = self.show_default
        return extra


def _shown(default) -> str | bool:
    """A default as it is typed on the command line (320x240, 0.02,0.5), or whether to show it."""
    if isinstance(default, tuple) and default and all(isinstance(v, int) for v in default):
        return "x".join(map(str, default))
    if isinstance(default, tuple) and default:
        return ",".join(f"{v:g}" for v in default)
    return default not in (None, ())


def _kind(cls: type, f) -> str:
    """"bool", "int", "float" or "str" from the field's type (None allowed), unless the field names its kind."""
    if f.metadata[CLI].kind:
        return f.metadata[CLI].kind
    hint = get_type_hints(cls)[f.name]
    types = [t for t in get_args(hint) if t is not type(None)] or [hint]
    return {bool: "bool", int: "int", float: "float", str: "str"}[types[0]]


def _click_option(cls: type, f) -> click.Option:
    spec, default, flag = f.metadata[CLI], default_of(f), flag_of(f)
    kwargs = {"default": default, "help": spec.help, "show_default": _shown(default), "cls": StageOption,
              "field_of": (cls, f.name)}
    if spec.metavar:
        kwargs["metavar"] = spec.metavar
    decls = [flag]
    kind = _kind(cls, f)
    if kind == "bool":
        if spec.negatable:
            decls = [f"{flag}/--no-{flag[2:]}"]
        else:
            kwargs.update(is_flag=True, show_default=False)
    elif spec.choices:
        kwargs["type"] = PointingChoice(spec.choices, dict(spec.elsewhere))  # names: NRE is nre
    elif kind == "path":
        kwargs["type"] = click.Path(path_type=Path)
    elif kind == "size":
        kwargs["type"] = SIZE
    elif kind == "floats":
        kwargs["type"] = NumbersType(example="A,B,...")
    elif kind == "multiple":
        kwargs["multiple"] = True
    elif kind == "device":
        kwargs["callback"] = _check_device
    elif kind in ("int", "float"):
        limits = {"min": spec.low, "max": spec.high, "min_open": spec.low_open}
        ranged = spec.low is not None or spec.high is not None
        number, ranged_type = {"int": (int, click.IntRange), "float": (float, click.FloatRange)}[kind]
        kwargs["type"] = ranged_type(**limits) if ranged else number
    return click.option(*decls, f.name, **kwargs)


def stage_options(*classes: type):
    """Decorator: a click option for every command-line field of ``classes`` (options.py), in order."""

    def decorate(command):
        for cls in reversed(classes):
            for f in reversed(cli_fields(cls)):
                command = _click_option(cls, f)(command)
        return command

    return decorate


def build(cls: type, params: dict, **given):
    """An options object from the command's parameters (those of ``cls`` are taken out of ``params``)."""
    names = {f.name for f in fields(cls)}
    values = {k: params.pop(k) for k in list(params) if k in names}
    try:
        return cls(**values, **given)
    except ValueError as err:
        raise click.UsageError(str(err)) from None


# --- common inputs and outputs -------------------------------------------------------------------


def _writable_place(path: Path, inside: Path) -> None:
    """A usage error unless the nearest existing folder at or above ``inside`` lets this process write ``path``."""
    existing = next((p for p in (inside, *inside.parents) if p.exists()), Path("."))
    if not os.access(existing, os.W_OK | os.X_OK):
        raise click.BadParameter(f"{existing} is not writable, so {path} cannot be written there")


def _output_file(ctx, param, value: Path | None) -> Path | None:
    """An output file path that can be written: not a folder, in a folder this process may write."""
    if value is not None:
        if value.is_dir():
            raise click.BadParameter(f"{value} is a folder; --output names the file to write")
        _writable_place(value, value.parent)
    return value


def _output_folder(ctx, param, value: Path) -> Path:
    """An output folder that can be made and written: not a file, under a folder this process may write."""
    if value.exists() and not value.is_dir():
        raise click.BadParameter(f"{value} is a file; this option names a folder to write into")
    _writable_place(value, value)
    return value


def output_file(help: str, **kwargs):
    return click.option("--output", type=click.Path(path_type=Path), callback=_output_file, help=help, **kwargs)


def output_dir(help: str, flag: str = "--output-dir", **kwargs):
    return click.option(flag, type=click.Path(path_type=Path), callback=_output_folder, help=help, **kwargs)


def input_options(command):
    """A stage's inputs: --dataset, or --references and --queries (+ --query-intrinsics), then --pairs
    (data.queries.load_references_and_queries reads them)."""
    for option in reversed([
        click.option("--dataset", "dataset_root", type=click.Path(path_type=Path), help="RGB-D dataset holding references and queries."),
        click.option("--references", "references_root", type=click.Path(path_type=Path), help="RGB-D reference dataset."),
        click.option("--queries", "queries_root", type=click.Path(path_type=Path),
                     help="Query images: a dataset, or a folder of images with --query-intrinsics."),
        click.option("--query-intrinsics", type=click.Path(path_type=Path), help="hloc-style list 'name MODEL w h params...' for --queries."),
        click.option("--pairs", "pairs_path", required=True, type=click.Path(path_type=Path), help="Pairs file ('query reference' per line)."),
    ]):
        command = option(command)
    return command


def named_paths(ctx, param, items: tuple[str, ...]) -> dict[str, Path]:
    """A repeatable NAME=PATH option's values as {name: path}."""
    named = {}
    for item in items:
        if "=" not in item:
            raise click.BadParameter(f"expected NAME={param.metavar.split('=')[1]}, got {item!r}")
        name, path = item.split("=", 1)
        if name in named:  # the first would be dropped without a word
            raise click.BadParameter(f"the name {name!r} is given twice ({named[name]} and {path}): one name per file")
        named[name] = Path(path)
    return named


class HelpSection(NamedTuple):
    """One section of a command's --help: the options it names (their parameter names), then those whose help
    starts with one of its prefixes."""

    title: str
    names: tuple[str, ...] = ()
    prefixes: tuple[str, ...] = ()


INPUT_NAMES = ("dataset_root", "references_root", "queries_root", "query_intrinsics", "pairs_path", "output")
EXECUTION = HelpSection("Execution", ("kind", "workers", "address", "max_attempts"))


def sectioned_help(*sections: HelpSection) -> type[click.Command]:
    """A click.Command class whose --help lists the options in ``sections``: each option in the first section that
    takes it, the rest under "Other options" (a long flat list hides which options belong to which estimator)."""

    class SectionedCommand(click.Command):
        def format_options(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
            rows: dict[str, list] = {section.title: [] for section in sections}
            rows["Other options"] = []
            for param in self.get_params(ctx):
                record = param.get_help_record(ctx)
                if record is not None:
                    rows[_section_of(param, sections)].append(record)
            for title, records in rows.items():
                if records:
                    with formatter.section(title):
                        formatter.write_dl(records)

    return SectionedCommand


def _section_of(param: click.Parameter, sections: tuple[HelpSection, ...]) -> str:
    help_text = getattr(param, "help", None) or ""
    for section in sections:
        if param.name in section.names or any(help_text.startswith(prefix) for prefix in section.prefixes):
            return section.title
    return "Other options"
