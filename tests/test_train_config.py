"""Issue 32 item 13: every value of a training config is checked as the command line's options are: a wrong one is
one line naming the config file and the key, before any data is read."""

import copy
import tomllib
from pathlib import Path

import pytest
from click.testing import CliRunner

from neurhal_loc.cli import main
from neurhal_loc.errors import DatasetError
from neurhal_loc.train.config import config_from_dict

SMOKE = Path(__file__).resolve().parents[1] / "configs" / "smoke.toml"


def with_value(doc: dict, keys: str, value) -> dict:
    out = copy.deepcopy(doc)
    *path, last = keys.split(".")
    node = out
    for key in path:
        node = node[int(key)] if key.isdigit() else node[key]
    if last.isdigit():
        node[int(last)] = value
    else:
        node[last] = value
    return out


BAD = [
    ("optim.lr", -1e-3, "optim.lr must be above 0"),
    ("optim.lr", float("nan"), "optim.lr must be a finite number"),
    ("optim.lr", "fast", "optim.lr must be a number"),
    ("optim.batch_size", 0, "optim.batch_size must be above 0"),
    ("data.keypoints_per_pair", 0, "data.keypoints_per_pair must be above 0"),
    ("data.grid_cell", 0, "data.grid_cell must be above 0"),
    ("checkpoint_every_steps", 0, "checkpoint_every_steps must be above 0"),
    ("data.image_size", [161, 120], "must be multiples of model.stride (8)"),
    ("data.image_size", [-160, 120], "data.image_size must be above 0"),
    ("data.train.0.overlap", [0.1, 0.2, 0.3], "overlap must be a list of 2 numbers"),
    ("data.train.0.overlap", [0.5, 0.2], "overlap is a range of shares, 0 <= low < high <= 1"),
    ("data.train.0.scenes", 0, "renders at least 1 scene"),
    ("model.dim", 63, "model (paper): dim (63) must be a multiple of heads (4)"),
    ("model.architecture", "transformer", "model.architecture must be one of paper, xfeat-lighterglue, got 'transformer'"),
    ("architecture", "paper", "architecture belongs in the [model] table"),
    ("device", "banana", "device 'banana' is not a device"),
    ("data", 5, "data must be a table of keys"),
    ("model", [1, 2], "model must be a table of keys"),
    ("optim.epochs", 2.5, "optim.epochs must be an integer"),
]


@pytest.mark.parametrize("keys, value, shown", BAD, ids=[f"{k}={v!r}" for k, v, _ in BAD])
def test_a_bad_config_value_names_the_file_and_the_key(keys, value, shown):
    doc = tomllib.loads(SMOKE.read_text())
    with pytest.raises(DatasetError) as err:
        config_from_dict(with_value(doc, keys, value), SMOKE)
    assert str(err.value).startswith(f"{SMOKE}: ") and shown in str(err.value), str(err.value)


def test_the_shipped_configs_all_pass_and_the_train_command_says_one_line(tmp_path):
    for path in sorted(SMOKE.parent.glob("*.toml")):
        config_from_dict(tomllib.loads(path.read_text()), path)
    bad = tmp_path / "bad.toml"
    bad.write_text(SMOKE.read_text().replace("batch_size = 2", "batch_size = 0"))
    r = CliRunner().invoke(main, ["train", "--config", str(bad), "--output", str(tmp_path / "run")])
    assert r.exit_code == 2 and "optim.batch_size must be above 0, got 0" in " ".join(r.output.split()), r.output
    assert "Traceback" not in r.output and not (tmp_path / "run").exists()
