"""The project's errors: bad input (``DatasetError``: it always names the file and what is wrong with it),
stores that cannot be written, and usage or setup errors that stop a command before any work."""

from __future__ import annotations

from pathlib import Path


class DatasetError(ValueError):
    """Bad or missing input data.

    ``path`` is the offending file or folder and ``problem`` a short sentence a user can act on.
    Readers raise it for fatal problems and collect it for per-frame problems (see ``Dataset.problems``).
    """

    def __init__(self, path: str | Path | None, problem: str):
        self.path = Path(path) if path is not None else None
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path is not None else problem)

    def __reduce__(self):
        # rebuilt from both fields: a dataset's skipped-frame problems travel to Ray workers inside it, and the
        # default (the message alone) cannot be passed back to __init__
        return type(self), (self.path, self.problem)


class OtherSettingsError(DatasetError):
    """An output made with other settings than this run's (``made_with`` says which): resuming into it would mix
    the two. ``advice`` is what the user can do; a command that chose the settings itself (the demo) gives its own."""

    def __init__(self, path: str | Path | None, made_with: str, advice: str = "use another --output or the same settings"):
        self.made_with, self.advice = made_with, advice
        super().__init__(path, f"{made_with}; {advice}")

    def __reduce__(self):
        return type(self), (self.path, self.made_with, self.advice)


class StoreWriteError(DatasetError):
    """An output store could not be written (disk full, I/O error): the batch stops, what was
    committed before stays readable, and rerunning the command resumes."""


class MissingInputError(DatasetError):
    """An input a stage needs is not there yet (maps or matches another stage still writes): the item
    is recorded as failed for now and a later run tries it again; only bad input is final."""


class UsageError(Exception):
    """The command cannot run as asked (options that do not go together, a missing extra, no worker left):
    nothing is done or retried, the command stops with one line and exit code 2."""
