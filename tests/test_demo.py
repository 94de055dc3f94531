"""The demo end to end in a small configuration: every stage runs and the report has every method."""

import json

from click.testing import CliRunner

from neurhal_loc.cli import main


def test_demo_small(tmp_path, tiny_weights):
    out = tmp_path / "demo"
    result = CliRunner().invoke(main, ["demo", "--output", str(out), "--weights", str(tiny_weights), "--frames", "12",
                                       "--size", "160x120", "--pairs", "5"])
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "report" / "metrics.json").read_text())
    assert set(metrics["methods"]) == {"NeurHal+NRE", "NeurHal+LO-RANSAC", "SIFT+LO-RANSAC", "identity"}
    assert all(m["queries"] == 5 for m in metrics["methods"].values())
    report = (out / "report" / "report.md").read_text()
    assert all(name in report for name in metrics["methods"])
    assert (out / "report" / "qualitative.png").stat().st_size > 10_000
    assert metrics["hallucination"]["pairs"] == 5 and "identified" in metrics["hallucination"]["tasks"]
    # a second run resumes: nothing is redone, the same report comes back
    again = CliRunner().invoke(main, ["demo", "--output", str(out), "--weights", str(tiny_weights), "--frames", "12",
                                      "--size", "160x120", "--pairs", "5"])
    assert again.exit_code == 0, again.output
    assert json.loads((out / "report" / "metrics.json").read_text()) == metrics
