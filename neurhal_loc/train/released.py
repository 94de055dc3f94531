"""``init_from = "git:COMMIT:PATH"``: a weights file as the commit that released it has it. Every shipped weights
file stays in git history, so a config names the file it starts from by its commit instead of by a copy in a
working folder; ``git show`` brings it back once into the user's cache."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

from ..errors import DatasetError
from ..stores.newfile import create_new

PREFIX = "git:"


def is_released(spec: str) -> bool:
    return spec.startswith(PREFIX)


def released_checkpoint(spec: str, repository: Path, where: Path) -> Path:
    """The file ``spec`` ("git:COMMIT:PATH", PATH from the repository's root) names, from the git repository that
    holds ``repository``, cached; a DatasetError naming the config ``where`` when git cannot show it."""
    commit, _, path = spec[len(PREFIX):].partition(":")
    if not commit or not path:
        raise DatasetError(where, f"init_from {spec!r} must be git:COMMIT:PATH (PATH from the repository's root)")
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "neurhal-loc" / "released"
    target = cache / f"{commit}-{path.replace('/', '_')}"
    if target.is_file():
        return target
    try:
        shown = subprocess.run(["git", "-C", str(repository), "show", f"{commit}:{path}"], capture_output=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise DatasetError(where, f"init_from {spec!r}: git could not run ({exc})") from None
    if shown.returncode:
        reason = shown.stderr.decode(errors="replace").strip().splitlines()
        raise DatasetError(where, f"init_from {spec!r}: git cannot show it ({reason[-1] if reason else 'no repository'})")
    cache.mkdir(parents=True, exist_ok=True)
    partial = target.with_name(f"{target.name}.{os.getpid()}.partial")
    with create_new(partial, binary=True) as f:  # whole or not at all: two runs may fetch it at once
        f.write(shown.stdout)
    os.replace(partial, target)
    return target
