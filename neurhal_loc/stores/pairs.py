"""The pairs file ("query reference" per line) and its overlaps beside it (PAIRS.overlap): what the
pairs commands write and every later stage reads."""

from __future__ import annotations

import logging
from collections import OrderedDict
from pathlib import Path
from typing import Sequence

from ..errors import DatasetError
from ..naming import name_problem, names_to_pair, overlap_path, printable
from .atomic import TextKind, check_replaceable, columns_problem, write_text_atomic

logger = logging.getLogger(__name__)

Pair = tuple[str, str]


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


PAIRS_FILE = TextKind("a pairs file", lambda text: columns_problem(text, lambda parts: len(parts) == 2, "'query reference'"))
OVERLAPS_FILE = TextKind("an overlap file", lambda text: columns_problem(
    text, lambda parts: len(parts) == 3 and _is_float(parts[2]), "'query reference overlap'"))


def check_pairs_output(path: str | Path) -> None:
    """Before any work: ``path`` (and its PAIRS.overlap) may be written only over files of their kind."""
    check_replaceable(path, PAIRS_FILE)
    check_replaceable(overlap_path(path), OVERLAPS_FILE)


def write_pairs(path: str | Path, pairs: Sequence[Pair], overlaps: Sequence[float] | None = None) -> Path:
    path = Path(path)
    check_pairs_output(path)  # before the earlier overlaps are removed
    check_names(path, pairs)
    check_pair_keys(path, list(enumerate(pairs, 1)), "pairs")
    path.parent.mkdir(parents=True, exist_ok=True)
    # The overlaps of an earlier file go first: a failure between the two writes leaves pairs without
    # overlaps (evaluate then computes them), never beside another file's.
    overlap_path(path).unlink(missing_ok=True)
    write_text_atomic(path, "".join(f"{q} {r}\n" for q, r in pairs), PAIRS_FILE)
    if overlaps is not None:
        write_text_atomic(overlap_path(path), "".join(f"{q} {r} {o:.4f}\n" for (q, r), o in zip(pairs, overlaps)),
                          OVERLAPS_FILE)
    return path


def check_names(path: Path, pairs: Sequence[Pair]) -> None:
    """The last line of defence (readers skip such frames): a name that would cut or garble its line is refused."""
    for q, r in pairs:
        for name in (q, r):
            problem = name_problem(name)
            if problem:
                raise DatasetError(path, f"image name '{printable(name)}' {problem}: not written")


def check_pair_keys(path: Path, numbered: Sequence[tuple[int, Pair]], what: str = "lines") -> None:
    """Two different pairs with one store key (hloc's: '/' in names written '-') would share one entry of maps.h5
    and matches.h5, each pair's matches stored under the other: refused, naming both ``what`` ("lines") and the key."""
    first: dict[str, tuple[int, Pair]] = {}
    for number, pair in numbered:
        key = names_to_pair(*pair)
        first.setdefault(key, (number, pair))
        # the stores find a pair under its key in either order: the reversed key may not be another pair's either
        for shared in (key, names_to_pair(pair[1], pair[0])):
            other_number, other = first.get(shared, (number, pair))
            if other != pair and set(other) != set(pair):
                raise DatasetError(path, f"{what} {other_number} ({' '.join(other)}) and {number} ({' '.join(pair)}) are "
                                   f"two pairs with one store key {shared} ('/' in names is '-' in keys, in either "
                                   "order): rename one of the images")


def read_pairs(path: str | Path) -> list[Pair]:
    """Pairs from a pairs file; '#' comments and blank lines are skipped, anything else malformed is an error."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "missing pairs file")
    numbered: list[tuple[int, Pair]] = []
    same: list[int] = []
    try:
        text = path.read_text(encoding="utf-8-sig")  # an editor's byte-order mark is not part of the first name
    except UnicodeDecodeError as exc:
        raise DatasetError(path, f"is not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    for lineno, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if len(parts) != 2:
            raise DatasetError(path, f"line {lineno} is not 'query reference': {line!r}")
        if parts[0] == parts[1]:  # its ground truth would be its own pose: a 100% score that means nothing
            same.append(lineno)
            continue
        numbered.append((lineno, (parts[0], parts[1])))
    check_pair_keys(path, numbered)
    pairs = [pair for _, pair in numbered]
    if same:
        logger.warning("%s: skipped %d pair(s) whose reference is the query itself (line %s)", path, len(same),
                       ", ".join(map(str, same[:10])) + (" ..." if len(same) > 10 else ""))
    if not pairs:
        raise DatasetError(path, "pairs file is empty" + (" once pairs of a frame with itself are skipped" if same else ""))
    return pairs


def read_overlaps(path: str | Path) -> dict[Pair, float]:
    """(query, reference) -> overlap from a PAIRS.overlap file."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "missing overlap file (written by 'pairs overlap' beside the pairs file)")
    out = {}
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        try:
            out[(parts[0], parts[1])] = float(parts[2])
        except (IndexError, ValueError):
            raise DatasetError(path, f"line {lineno} is not 'query reference overlap': {line!r}") from None
    return out


def group_by_query(pairs: Sequence[Pair]) -> "OrderedDict[str, list[str]]":
    """Each query's references, in the order of the pairs (a reference listed twice counts once)."""
    groups: OrderedDict[str, list[str]] = OrderedDict()
    for q, r in pairs:
        groups.setdefault(q, [])
        if r not in groups[q]:
            groups[q].append(r)
    return groups
