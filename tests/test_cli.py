"""The neurhal-loc command line as a user runs it."""

import json
import subprocess
import sys

from click.testing import CliRunner

from neurhal_loc import __version__
from neurhal_loc.cli import main


def test_version_and_help():
    result = CliRunner().invoke(main, ["--version"])
    assert result.exit_code == 0 and __version__ in result.output
    result = CliRunner().invoke(main, ["dataset", "--help"])
    assert "info" in result.output and "synth" in result.output


def test_console_script_is_installed():
    out = subprocess.run([sys.executable, "-m", "neurhal_loc.cli", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and "neurhal-loc" in out.stdout


def test_synth_then_info_json(tmp_path):
    runner = CliRunner()
    result = runner.invoke(main, ["dataset", "synth", str(tmp_path / "room"), "--frames", "6", "--size", "96x72", "--seed", "4"])
    assert result.exit_code == 0, result.output
    assert "wrote 6 frames" in result.output
    result = runner.invoke(main, ["dataset", "info", str(tmp_path / "room"), "--json", "--overlap", "96x72"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["layout"] == "7scenes" and report["frames"] == 6 and report["with_pose"] == 6
    assert report["image_sizes"] == {"96x72": 6}
    assert report["invalid_depth_share"] == 0.0
    assert 0.3 < report["depth_min_m"] < report["depth_median_m"] < report["depth_max_m"] < 12
    assert sum(b["pairs"] for b in report["overlap_histogram"]) == 15
    assert report["problems"] == [] and report["warnings"] == []


def test_info_on_real_hololens(hololens_dir):
    result = CliRunner().invoke(main, ["dataset", "info", str(hololens_dir), "--json", "--max-frames", "20"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["layout"] == "dvmvs" and report["frames"] == 187 and report["frames_checked"] == 20
    assert report["image_sizes"] == {"540x360": 187}
    assert 0.2 < report["invalid_depth_share"] < 0.5  # about 37% per SOURCE.md
    assert 6.0 < report["pose_span_m"][0] < 7.0 and 8.0 < report["pose_span_m"][2] < 9.0


def test_bad_options_are_reported():
    runner = CliRunner()
    result = runner.invoke(main, ["dataset", "synth", "/tmp/x", "--size", "big"])
    assert result.exit_code == 2 and "WIDTHxHEIGHT" in result.output
    result = runner.invoke(main, ["--intrinsics", "1,2", "dataset", "info", "/tmp"])
    assert result.exit_code == 2 and "fx,fy,cx,cy" in result.output
