"""The demo end to end in a small configuration with the shipped network: every stage runs, the report has every
method, and the network poses queries of a room it never saw."""

import json

import h5py
from click.testing import CliRunner

from neurhal_loc.cli import main
from tests.markdown_tables import table_problems


def test_demo_small(tmp_path):
    out = tmp_path / "demo"
    result = CliRunner().invoke(main, ["demo", "--output", str(out), "--frames", "12", "--size", "320x240",
                                       "--pair-count", "5"])
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "report" / "metrics.json").read_text())
    assert set(metrics["methods"]) == {"NeurHal+NRE", "NeurHal+LO-RANSAC", "SIFT+LO-RANSAC", "NeurHal+SIFT NRE",
                                       "auto NeurHal+SIFT", "identity"}
    assert all(m["queries"] == 5 for m in metrics["methods"].values())
    fine = {name: m["0.25m_5deg"]["recall_all"] for name, m in metrics["methods"].items()}
    assert fine["NeurHal+NRE"] >= 40.0 > fine["identity"], fine  # 60 and 0 here: the shipped network in a room it never saw
    report = (out / "report" / "report.md").read_text()
    assert all(name in report for name in metrics["methods"])
    assert table_problems(report) == []
    assert (out / "report" / "qualitative.png").stat().st_size > 10_000
    # every stage says what it did and at what rate, the NeurHal one on which device and precision
    assert "> match: NeurHal maps for 5 pairs, on cpu in " in result.output
    assert result.output.count("5 pairs in ") == 2 and result.output.count("5 queries in ") == 6
    assert metrics["hallucination"]["pairs"] == 5 and "identified" in metrics["hallucination"]["tasks"]
    sift = metrics["matcher_correspondences"]["SIFT"]["tasks"]  # the local matcher on the same pairs
    assert sift["identified"]["matched"] > 0 and sift["identified"]["right_share"] > 0.5, sift
    outpainted = sift["outpainted"]["right_share"]
    assert outpainted is None or outpainted < 0.1, sift  # nothing to find in view (but the image border)
    assert "Local matchers on the same pairs" in report
    assert "identified, outpainted maps" in report  # the maps outpainted by each pair's motion, beside the stored ones
    # a second run resumes: nothing is redone, the same report comes back
    again = CliRunner().invoke(main, ["demo", "--output", str(out), "--frames", "12", "--size", "320x240",
                                      "--pair-count", "5"])
    assert again.exit_code == 0, again.output
    assert json.loads((out / "report" / "metrics.json").read_text()) == metrics
    assert again.output.count("nothing to do; 5 done before") == 8  # 2 match stages, 6 localize runs
    # a folder an older version made (other store settings) is refused in one line that says what to do, untouched
    with h5py.File(out / "maps.h5", "r+") as f:
        f.attrs["keypoint_layout"] = json.dumps("grid")  # the layout before checkerboard became the default
    before = (out / "maps.h5").read_bytes()
    old = CliRunner().invoke(main, ["demo", "--output", str(out), "--frames", "12", "--size", "320x240",
                                    "--pair-count", "5"])
    assert old.exit_code == 2 and "Traceback" not in old.output, old.output
    last = old.output.strip().splitlines()[-1]
    assert last.startswith(f"error: {out / 'maps.h5'}: was written with other settings (keypoint_layout"), old.output
    assert last.endswith(f"{out} was made with other settings (another neurhal-loc version, other weights or options, "
                         "another machine's precision, or it was moved); remove it or give another output folder"), old.output
    assert (out / "maps.h5").read_bytes() == before
