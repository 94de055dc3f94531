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
"""

from __future__ import annotations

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
