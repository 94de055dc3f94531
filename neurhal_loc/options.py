"""Stage options whose fields carry their own command-line description.

Each stage's options dataclass holds every default once. A field made with ``setting`` also says how
the command line shows it (help, flag, range, choices taken from a registry), and the CLI builds its
click options from those fields (click_options.py ``stage_options``), so no default is written twice. This
module knows nothing of click: the description is plain data.
"""

from __future__ import annotations

from dataclasses import MISSING, Field, dataclass, field, fields
from typing import Any, Sequence

CLI = "cli"  # the metadata key of a field's command-line description


@dataclass(frozen=True)
class CliSpec:
    help: str
    flag: str | None = None  # the option's name (default: --field-name)
    choices: tuple[str, ...] | None = None
    low: float | None = None  # inclusive unless low_open
    high: float | None = None
    low_open: bool = False
    metavar: str | None = None
    # "size" (WxH -> (w, h)), "floats" (A,B,... -> tuple), "multiple" (a repeatable option), "path",
    # "device" (checked against this machine); else the field's type (bool, int, float, str)
    kind: str | None = None
    negatable: bool = True  # a bool field: --x/--no-x (else a plain --x flag)
    # choices: what to say when a user names one of these values instead (a value another command takes)
    elsewhere: tuple[tuple[str, str], ...] = ()


def setting(default: Any, help: str, *, flag: str | None = None, choices: Sequence[str] | None = None,
            low: float | None = None, high: float | None = None, low_open: bool = False, metavar: str | None = None,
            kind: str | None = None, negatable: bool = True, elsewhere: dict[str, str] | None = None) -> Any:
    """A dataclass field with ``default`` that the command line offers as an option described by the rest."""
    spec = CliSpec(help, flag, tuple(choices) if choices is not None else None, low, high, low_open, metavar, kind, negatable,
                   tuple((elsewhere or {}).items()))
    return field(default=default, metadata={CLI: spec})


def cli_fields(cls: type) -> list[Field]:
    """The fields of options class ``cls`` that the command line offers, in declaration order."""
    return [f for f in fields(cls) if CLI in f.metadata]


def default_of(f: Field) -> Any:
    return None if f.default is MISSING else f.default


def flag_of(f: Field) -> str:
    return f.metadata[CLI].flag or "--" + f.name.replace("_", "-")
