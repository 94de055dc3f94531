"""A dataset: the frames that read cleanly, and every problem met while reading the others."""

from __future__ import annotations

import logging
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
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
    camera: str = ""  # where the readers' colour K came from and how depth was registered to it, if they say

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

    def near_names(self, name: str) -> list[str]:
        """The frames with ``name``'s file name under another folder: what a pair written without (or with
        another) folder prefix, such as the DeepVideoMVS layout's images/, meant."""
        if "_by_file_name" not in self.__dict__:  # built on first use: most runs never need it
            by_file_name: dict[str, list[str]] = {}
            for n in self._by_name:
                by_file_name.setdefault(PurePosixPath(n).name, []).append(n)
            self._by_file_name = by_file_name
        return [n for n in self._by_file_name.get(PurePosixPath(name).name, []) if n != name]

    def not_found(self, role: str, name: str) -> DatasetError:
        """The error for a pair's ``role`` image ``name`` that this dataset lacks, with the near name meant."""
        near = self.near_names(name)
        hint = f" (did you mean {' or '.join(near[:2])}{', ...' if len(near) > 2 else ''}?)" if near else ""
        return DatasetError(self.root, f"{role} {name} is not in the dataset{hint}")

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


def frames_of_one_size(frames: list[Frame], problems: list[DatasetError], camera: str) -> list[Frame]:
    """The frames that share one intrinsics matrix (``camera`` names its source), at their commonest size: a frame
    of another size would be matched and posed with a K that is not its own, so it is skipped as a problem."""
    sizes = Counter(f.image_size for f in frames)
    if len(sizes) <= 1:
        return frames
    (w, h), _ = sizes.most_common(1)[0]
    for f in frames:
        if f.image_size != (w, h):
            problems.append(DatasetError(f.color_path, f"is {f.image_size[0]}x{f.image_size[1]}, but its intrinsics ({camera}) "
                                         f"are shared with frames of {w}x{h}: skipped (its K would be wrong)"))
    return [f for f in frames if f.image_size == (w, h)]


def check_pair_names(references: Dataset, queries: Dataset, query: str, reference: str) -> None:
    """A DatasetError naming the dataset (and the near name meant) unless both images of the pair are in theirs."""
    if query not in queries:  # the query first, as localize checks them
        raise queries.not_found("query", query)
    if reference not in references:
        raise references.not_found("reference", reference)


def unknown_pair_names(references: Dataset, queries: Dataset, pairs: list[tuple[str, str]]) -> list[DatasetError]:
    """check_pair_names' error for each pair that names an image its dataset lacks, in the pairs' order."""
    errors = []
    for query, reference in pairs:
        try:
            check_pair_names(references, queries, query, reference)
        except DatasetError as err:
            errors.append(err)
    return errors


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def require_distinct_names(references: Dataset, queries: Dataset) -> None:
    """Where a separate query dataset meets the references, before any work: pairs files, maps and matches know an
    image by its name alone, so two different images with one name (two sequences of one 7-Scenes scene both hold
    frame-000003.color.png) are refused naming both files. One image in both (a query list of reference
    images, or one folder given twice) stays one image."""
    if queries is references:
        return
    clashes = [n for n in queries.names if n in references and not _same_file(queries[n].color_path, references[n].color_path)]
    if not clashes:
        return
    name = clashes[0]
    more = f" (and {len(clashes) - 1} more names like it)" if len(clashes) > 1 else ""
    raise DatasetError(queries[name].color_path, f"query and reference {references[name].color_path} are two images with "
                       f"one name {name}{more}, which pairs, maps and matches would take for one image: rename the images "
                       "of one side, or give a folder above them (--queries scene/ for scene/seq-02: names then start seq-02/)")
