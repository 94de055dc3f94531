"""Running a command as a user would: root reads and writes any file, so the tests of unreadable or read-only
files run root's commands through setpriv with the read and write overrides dropped."""

from __future__ import annotations

import os
import shutil

import pytest

OVERRIDES = "-dac_override,-dac_read_search"


def as_a_user() -> list[str]:
    """A command prefix without root's power over file permissions: nothing for a user; setpriv for root
    (the test is skipped where setpriv is absent)."""
    if os.geteuid() != 0:
        return []
    if shutil.which("setpriv") is None:
        pytest.skip("root ignores file permissions and setpriv is absent: run as a user to test this")
    return ["setpriv", f"--bounding-set={OVERRIDES}", f"--inh-caps={OVERRIDES}"]
