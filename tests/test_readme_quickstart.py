"""The README's whole run on your own data (pairs -> match -> localize -> evaluate) runs as written on the real
HoloLens frames it names, with one change: 12 pairs instead of 150, so that it takes a minute (with fewer, SIFT can fail every
query, and a stage where every query failed exits 1, which stops the script)."""

import os
import re
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def quickstart_block() -> str:
    text = README.read_text()
    section = text[text.index("## Running it on your own data"):]
    return re.search(r"```bash\n(.*?)```", section, re.S).group(1)


def test_the_readmes_whole_run_on_real_frames_runs_as_written(hololens_dir, tmp_path):
    block = quickstart_block()
    assert "--total 150" in block and block.startswith("D=../shared/data/hololens_dvmvs\n")
    script = block.replace("--total 150", "--total 12").replace("D=../shared/data/hololens_dvmvs", f"D={hololens_dir}", 1)
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}  # this venv's command
    done = subprocess.run(["bash", "-euo", "pipefail", "-c", script], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=1200)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    report = (tmp_path / "out" / "report" / "report.md").read_text()
    for method in ("NeurHal", "SIFT", "auto", "identity"):  # every method of the block is in the report
        assert re.search(rf"^\| {method} \| 12 \| \d+ \|", report, re.M), report
