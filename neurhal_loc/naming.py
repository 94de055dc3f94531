"""Every rule that names a file on disk or a key inside a store, in one place, so that stages find each
other's outputs without importing each other. A stage's output OUTPUT has its companions beside it:

    MATCHES.h5       -> MATCHES-features.h5      local-feature keypoints of a matches store
    RESULTS          -> RESULTS.jsonl            one record per query of a localize run
                        RESULTS.settings.json    the settings the results were made with
    PAIRS            -> PAIRS.overlap            ground-truth overlap of each pair (evaluation sets)
    OUTPUT           -> OUTPUT.lock              the one-writer lock of any store
                        OUTPUT.failed.jsonl      the pairs a match run could not do, and why
    MAPS.h5          -> MAPS.h5.shards/*.h5      per-worker stores of a sharded match run
    (query, ref)     -> "query/ref" ('/' in names as '-')   hloc's pair key inside matches and maps stores

An image name is UTF-8 text without whitespace or control characters (name_problem): a pairs file is
"query reference" per line, and stores and messages hold text.
"""

from __future__ import annotations

import unicodedata
from pathlib import Path


def features_path_for(matches_path: str | Path) -> Path:
    """Default features.h5 beside a matches.h5: NAME-features.h5."""
    p = Path(matches_path)
    return p.with_name(p.stem + "-features.h5")


def records_path(results: str | Path) -> Path:
    return Path(str(results) + ".jsonl")


def settings_path(results: str | Path) -> Path:
    return Path(str(results) + ".settings.json")


def overlap_path(pairs_path: str | Path) -> Path:
    """Where the overlaps of a pairs file are written: beside it, as PAIRS.overlap."""
    return Path(str(pairs_path) + ".overlap")


def lock_path(output: str | Path) -> Path:
    return Path(str(output) + ".lock")


def failures_path(output: str | Path) -> Path:
    """Where a match run lists the pairs it could not do and why (OUTPUT.failed.jsonl)."""
    return Path(str(output) + ".failed.jsonl")


def shards_dir(path: str | Path) -> Path:
    """Where a sharded match run keeps its per-worker stores: MAPS.shards/ beside MAPS."""
    return Path(str(path) + ".shards")


def shard_files(path: str | Path) -> list[Path]:
    folder = shards_dir(path)
    return sorted(folder.glob("*.h5")) if folder.is_dir() else []


def names_to_pair(query: str, reference: str) -> str:
    """hloc's pair key."""
    return f"{query.replace('/', '-')}/{reference.replace('/', '-')}"


def names_to_pair_old(a: str, b: str) -> str:
    """hloc's former pair key, still found in older files."""
    return f"{a.replace('/', '-')}_{b.replace('/', '-')}"


def name_problem(name: str) -> str | None:
    """Why ``name`` cannot name an image in pairs files and stores, or None. A file name of bytes that are
    not UTF-8 reaches Python as a str with lone surrogates (surrogateescape)."""
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        return "is not valid UTF-8"
    if any(c.isspace() for c in name):  # str.split's whitespace: what cuts a 'query reference' line
        return "holds whitespace, which cuts a 'query reference' line of a pairs file"
    if any(unicodedata.category(c) == "Cc" for c in name):
        return "holds a control character"
    return None


def printable(text: str) -> str:
    """``text`` for a one-line message: bytes that are not UTF-8 as \\xNN, other unprintable characters (a
    newline, a tab) escaped as Python writes them."""
    text = text.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in text)
