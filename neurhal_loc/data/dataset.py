"""A dataset: the frames that read cleanly, and every problem met while reading the others."""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

from ..errors import DatasetError
from .frame import Frame

logger = logging.getLogger(__name__)


@dataclass
class Dataset:
    root: Path
    layout: str
    frames: list[Frame]
    problems: list[DatasetError] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._by_name = {f.name: f for f in self.frames}

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self) -> Iterator[Frame]:
        return iter(self.frames)

    def __contains__(self, name: str) -> bool:
        return name in self._by_name

    def __getitem__(self, name: str) -> Frame:
        try:
            return self._by_name[name]
        except KeyError:
            raise DatasetError(self.root, f"no frame named {name!r} in this {self.layout} dataset") from None

    @property
    def names(self) -> list[str]:
        return [f.name for f in self.frames]

    def problem_summary(self, examples: int = 3) -> list[tuple[str, int, list[str]]]:
        """Problems grouped by what is wrong: (problem, count, example paths)."""
        counts: Counter[str] = Counter()
        paths: dict[str, list[str]] = {}
        for p in self.problems:
            counts[p.problem] += 1
            paths.setdefault(p.problem, [])
            if len(paths[p.problem]) < examples:
                paths[p.problem].append(str(p.path))
        return [(problem, n, paths[problem]) for problem, n in counts.most_common()]

    def log_problems(self) -> None:
        """One warning per kind of problem, with a count and an example."""
        for problem, n, examples in self.problem_summary(1):
            logger.warning("%s: skipped %d frame(s): %s (e.g. %s)", self.root, n, problem, examples[0])

    def raise_if_empty(self) -> None:
        """DatasetError when no frame is usable; a single cause is raised naming its own file."""
        if self.frames:
            return
        summary = self.problem_summary(1)
        if len(summary) == 1:
            problem, n, _ = summary[0]
            first = self.problems[0]
            raise DatasetError(first.path, problem + (f" (and {n - 1} more frame(s) like it)" if n > 1 else ""))
        detail = "; ".join(f"{n}x {p} (e.g. {ex[0]})" for p, n, ex in summary)
        raise DatasetError(self.root, f"no usable frame in this {self.layout} dataset" + (f": {detail}" if detail else ""))


def collect_frames(items: list, build: Callable[[object], Frame]) -> tuple[list[Frame], list[DatasetError]]:
    """Build a frame per item; a DatasetError skips that item, logs it and keeps it as a problem."""
    frames: list[Frame] = []
    problems: list[DatasetError] = []
    for item in items:
        try:
            frames.append(build(item))
        except DatasetError as err:
            problems.append(err)
            logger.debug("skipping frame: %s", err)
    return frames, problems


def check_pair_names(references: Dataset, queries: Dataset, query: str, reference: str) -> None:
    """A DatasetError naming the dataset unless both images of the pair are in theirs."""
    if reference not in references:
        raise DatasetError(references.root, f"reference {reference} is not in the dataset")
    if query not in queries:
        raise DatasetError(queries.root, f"query {query} is not in the dataset")
