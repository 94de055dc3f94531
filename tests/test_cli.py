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


def test_help_lists_the_commands_in_pipeline_order_with_the_workflow():
    result = CliRunner().invoke(main, ["--help"])
    assert result.exit_code == 0, result.output
    listed = [line.split()[0] for line in result.output.split("Commands:\n")[1].split("\n\n")[0].splitlines()]
    assert listed[:5] == ["dataset", "pairs", "match", "localize", "evaluate"]
    assert sorted(listed) == sorted(main.commands)  # the rest follow, none left out
    assert "Workflow: pairs -> match -> localize -> evaluate" in result.output


def test_evaluate_and_maps_show_say_what_each_option_is():
    for command, shown in ((["evaluate"], "The pairs file the results were localized on"),
                           (["maps", "show"], "A separate query dataset holding QUERY")):
        result = CliRunner().invoke(main, [*command, "--help"])
        assert result.exit_code == 0 and shown in " ".join(result.output.split()), result.output
        group = main
        for name in command:
            group = group.commands[name]
        assert all(p.help for p in group.params if p.param_type_name == "option"), command


def test_choices_of_names_take_any_case(small_scene_dir, tmp_path):
    from neurhal_loc.data import load_dataset
    from neurhal_loc.naming import records_path
    from neurhal_loc.stores.pairs import write_pairs

    names = load_dataset(small_scene_dir).names
    pairs = write_pairs(tmp_path / "pairs.txt", [(names[0], names[1])])
    out = tmp_path / "results.txt"
    result = CliRunner().invoke(main, ["--layout", "7Scenes", "localize", "--dataset", str(small_scene_dir), "--pairs",
                                       str(pairs), "--estimator", "IDENTITY", "--executor", "Local", "--output", str(out)])
    assert result.exit_code == 0, result.output
    assert "1 queries localized" in result.output
    assert json.loads(records_path(out).read_text())["estimator"] == "identity"  # stored as the name it is


def test_localize_and_match_help_list_their_options_by_estimator_and_matcher():
    """Each option once, under the section of the estimator or matcher it belongs to, sections in a run's order."""
    expected = {"localize": {"Inputs and output": "--maps", "Estimator": "--estimator", "NRE": "--min-confident-share",
                             "NRE with --matches": "--map-weight", "LO-RANSAC": "--min-inlier-ratio",
                             "auto": "--auto-min-inliers", "Execution": "--workers"},
                "match": {"Inputs and output": "--method", "NeurHal": "--grid-cell", "Local matchers": "--max-keypoints",
                          "Execution": "--executor"}}
    for command, sections in expected.items():
        result = CliRunner().invoke(main, [command, "--help"])
        assert result.exit_code == 0, result.output
        blocks = {block.split(":\n", 1)[0]: block for block in result.output.split("\n\n") if ":\n  -" in block}
        assert list(blocks)[: len(sections)] == list(sections), list(blocks)
        for title, option in sections.items():
            assert f"\n  {option} " in blocks[title], (command, title, blocks[title])
        flags = [opt for param in main.commands[command].params for opt in param.opts if opt.startswith("--")]
        shown = [line.split()[0].split("/")[0] for line in result.output.splitlines() if line.startswith("  --")]
        assert sorted(shown) == sorted(set(f for f in flags if not f.startswith("--no-"))), command


def test_a_matcher_that_comes_in_by_import_is_pointed_to_its_import_command(tmp_path):
    result = CliRunner().invoke(main, ["match", "--dataset", str(tmp_path), "--pairs", str(tmp_path / "p.txt"),
                                       "--output", str(tmp_path / "m.h5"), "--method", "SuperGlue"])
    assert result.exit_code == 2 and "come in with `neurhal-loc import superglue`" in " ".join(result.output.split())
    result = CliRunner().invoke(main, ["match", "--dataset", str(tmp_path), "--pairs", str(tmp_path / "p.txt"),
                                       "--output", str(tmp_path / "m.h5"), "--method", "loftr"])
    assert "neurhal-loc import loftr" in " ".join(result.output.split())


def test_defaults_print_as_they_are_typed():
    result = CliRunner().invoke(main, ["pairs", "overlap", "--help"])
    assert "[default: 0.02,0.1,0.2,0.3,0.4,0.5,0.6,0.7,0.8]" in "".join(result.output.split()).replace("default:", "default: "), result.output


def test_a_progress_bar_shows_from_its_first_update_so_a_refused_stage_prints_none():
    import io

    from rich.console import Console

    from neurhal_loc.tables import progress_bar

    out = io.StringIO()
    bar, update = progress_bar(Console(file=out, force_terminal=True, width=100), "match", 3)
    try:
        with bar:
            raise RuntimeError("a usage error before the first pair")
    except RuntimeError:
        pass
    assert out.getvalue() == ""  # a terminal shows the error line alone, no empty "match 0/3" above it
    bar, update = progress_bar(Console(file=out, force_terminal=True, width=100), "match", 3)
    with bar:
        update(0)
        update(3, info="2.00 pairs/s")
    assert "3/3" in out.getvalue() and "2.00 pairs/s" in out.getvalue()
