"""The stages chained through files by the command line, as a user runs them: pairs -> match -> localize."""

import json

import click
from click.testing import CliRunner

from neurhal_loc.cli import main
from neurhal_loc.stores.maps import MapsReader
from neurhal_loc.naming import records_path
from neurhal_loc.stores.results import read_results


def test_pairs_match_localize_chain(small_scene_dir, tmp_path):
    """pairs -> match (the shipped network) -> localize with each estimator, through the command line."""
    run = CliRunner().invoke
    pairs = tmp_path / "pairs.txt"
    r = run(main, ["pairs", "overlap", "--dataset", str(small_scene_dir), "--total", "4", "--bins", "0.1,0.4,0.8",
                   "--output", str(pairs)])
    assert r.exit_code == 0, r.output
    maps = tmp_path / "maps.h5"
    r = run(main, ["match", "--dataset", str(small_scene_dir), "--pairs", str(pairs), "--output", str(maps)])
    assert r.exit_code == 0, r.output
    with MapsReader(maps) as reader:
        assert len(reader) == 4
    for estimator in ("nre", "lo-ransac", "identity"):
        out = tmp_path / f"results-{estimator}.txt"
        args = ["localize", "--dataset", str(small_scene_dir), "--pairs", str(pairs), "--estimator", estimator,
                "--output", str(out), "--iterations", "200"]
        if estimator != "identity":
            args += ["--maps", str(maps)]
        r = run(main, args)
        records = [json.loads(line) for line in records_path(out).read_text().splitlines()]
        assert len(records) == 4 and all(rec["status"] in ("ok", "failed") for rec in records)
        localized = sum(rec["status"] == "ok" for rec in records)
        assert len(read_results(out)) == localized
        assert localized >= 2 and r.exit_code == 0, r.output  # the shipped network poses a synthetic room's pairs
    assert len(read_results(tmp_path / "results-identity.txt")) == 4
    # a run where every query fails (here a support no pose reaches) says so and exits 1
    r = run(main, ["localize", "--dataset", str(small_scene_dir), "--pairs", str(pairs), "--estimator", "nre", "--maps",
                   str(maps), "--min-support", "100000", "--iterations", "200", "--output", str(tmp_path / "none.txt")])
    assert r.exit_code == 1 and "error: all 4 queries failed" in r.output, r.output
    r = run(main, ["localize", "--dataset", str(small_scene_dir), "--pairs", str(pairs), "--estimator", "nre",
                   "--output", str(tmp_path / "x.txt")])
    assert r.exit_code == 2 and "needs --maps" in r.output


def _commands(group, path=()):
    for name, command in group.commands.items():
        if isinstance(command, click.Group):
            yield from _commands(command, (*path, name))
        else:
            yield " ".join((*path, name)), command


# Options with a default that no stage dataclass holds: where the command writes by default.
OUTPUT_DEFAULTS = {("demo", "output"), ("maps show", "output"), ("import superglue", "resize")}


def test_every_command_takes_its_defaults_from_the_stage_dataclasses():
    """One source for every default: each option made from an options dataclass field has that field's
    default (and every command-line field of the dataclass is an option); no other option carries a
    default of its own but where the command writes by default (and SuperGlue's documented resize)."""
    from dataclasses import fields

    from neurhal_loc.click_options import StageOption
    from neurhal_loc.localization import LocalizeOptions
    from neurhal_loc.options import cli_fields

    checked = set()
    for path, command in _commands(main):
        for param in command.params:
            if isinstance(param, StageOption):
                cls, name = param.field_of
                default = next(f.default for f in fields(cls) if f.name == name)
                assert param.default == default, (path, name)
                checked.add((cls, name))
            elif isinstance(param, click.Option) and not param.is_flag and not param.count and not param.multiple:
                no_default = param.default is None or param.default is getattr(click.core, "UNSET", None)
                assert no_default or (path, param.name) in OUTPUT_DEFAULTS, (path, param.name, param.default)
    assert {(LocalizeOptions, f.name) for f in cli_fields(LocalizeOptions)} <= checked
    localize = {p.name: p for p in main.commands["localize"].params}
    assert localize["p3p_iterations"].opts == ["--iterations"] and localize["p3p_iterations"].default == LocalizeOptions.p3p_iterations


def test_help_of_every_command():
    for path, command in _commands(main):
        result = CliRunner().invoke(main, [*path.split(), "--help"])
        assert result.exit_code == 0 and "Usage:" in result.output, (path, result.output)


def test_fused_estimators_and_fallback_from_the_command_line(small_scene_dir, tiny_weights, tmp_path):
    """match twice (NeurHal maps, SIFT matches), then localize over both: every query is posed (the
    fallback marks the failures prior), each auto record says which path it took, and evaluate keeps the
    prior poses in a row of their own."""
    run = CliRunner().invoke
    pairs = tmp_path / "pairs.txt"
    assert run(main, ["pairs", "overlap", "--dataset", str(small_scene_dir), "--total", "4", "--bins", "0.1,0.4,0.8",
                      "--output", str(pairs)]).exit_code == 0
    maps, matches = tmp_path / "maps.h5", tmp_path / "sift.h5"
    r = run(main, ["match", "--dataset", str(small_scene_dir), "--pairs", str(pairs), "--output", str(maps),
                   "--weights", str(tiny_weights), "--resize", "96x72"])
    assert r.exit_code == 0, r.output
    r = run(main, ["match", "--dataset", str(small_scene_dir), "--pairs", str(pairs), "--output", str(matches),
                   "--method", "sift"])
    assert r.exit_code == 0, r.output
    out = tmp_path / "auto.txt"
    r = run(main, ["localize", "--dataset", str(small_scene_dir), "--pairs", str(pairs), "--estimator", "auto",
                   "--maps", str(maps), "--matches", str(matches), "--output", str(out), "--iterations", "300",
                   "--fallback", "reference-pose"])
    assert r.exit_code == 0, r.output
    records = [json.loads(line) for line in records_path(out).read_text().splitlines()]
    assert len(records) == 4 and len(read_results(out)) == 4
    assert all(rec["path"] in ("matches", "nre") and rec["path_reason"] for rec in records)
    assert all(rec["status"] in ("ok", "prior") for rec in records)
    report = tmp_path / "report"
    r = run(main, ["evaluate", "--dataset", str(small_scene_dir), "--pairs", str(pairs), "--results", f"auto={out}",
                   "--output-dir", str(report)])
    assert r.exit_code == 0, r.output
    methods = json.loads((report / "metrics.json").read_text())["methods"]
    priors = sum(rec["status"] == "prior" for rec in records)
    assert methods["auto"]["localized"] == 4 - priors
    if priors:
        assert methods["auto +prior poses"]["localized"] == 4


def test_intrinsics_before_the_command_reach_every_dataset_it_reads(small_scene_dir, tmp_path):
    """7-Scenes ships no intrinsics file: --intrinsics before the command stands in for it."""
    import shutil

    import numpy as np

    scene = tmp_path / "chess"
    shutil.copytree(small_scene_dir, scene)
    K = np.loadtxt(scene / "camera-intrinsics.txt")
    (scene / "camera-intrinsics.txt").unlink()
    out = tmp_path / "pairs.txt"
    refused = CliRunner().invoke(main, ["pairs", "exhaustive", "--dataset", str(scene), "--output", str(out)])
    assert refused.exit_code == 2 and "intrinsics" in refused.output
    given = f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"
    done = CliRunner().invoke(main, ["--intrinsics", given, "pairs", "exhaustive", "--dataset", str(scene),
                                     "--query-prefix", "frame-000000", "--output", str(out)])
    assert done.exit_code == 0, done.output
    assert len(out.read_text().split("\n")) > 2
    info = CliRunner().invoke(main, ["--intrinsics", given, "dataset", "info", str(scene), "--json"])
    assert info.exit_code == 0, info.output


def test_match_precision_bf16_stores_the_fp32_maps_within_rounding(small_scene_dir, tiny_weights, tmp_path):
    import numpy as np

    from neurhal_loc.data import load_dataset
    from neurhal_loc.stores.pairs import write_pairs

    run = CliRunner().invoke
    pairs = tmp_path / "pairs.txt"
    names = [frame.name for frame in load_dataset(small_scene_dir).frames]
    write_pairs(pairs, [(names[3], names[0]), (names[6], names[2])])
    stores = {}
    for precision in ("fp32", "bf16"):
        stores[precision] = tmp_path / f"maps-{precision}.h5"
        r = run(main, ["match", "--dataset", str(small_scene_dir), "--pairs", str(pairs), "--output",
                       str(stores[precision]), "--weights", str(tiny_weights), "--resize", "96x72", "--precision", precision])
        assert r.exit_code == 0, r.output
    with MapsReader(stores["fp32"]) as a, MapsReader(stores["bf16"]) as b:
        assert a.pairs == b.pairs and len(a.pairs) == 2
        for q, ref in a.pairs:
            fp32, bf16 = a.read(q, ref).dense_nll(), b.read(q, ref).dense_nll()
            assert np.abs(fp32 - bf16).max() < 0.1  # nats, every cell (measured 0.02; the maps' head stays float32)
    r = run(main, ["match", "--dataset", str(small_scene_dir), "--pairs", str(pairs), "--output", str(tmp_path / "x.h5"),
                   "--weights", str(tiny_weights), "--precision", "fp16"])
    assert r.exit_code == 2 and "fp16" in r.output
