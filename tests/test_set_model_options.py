"""scripts/set_model_options.py: a checkpoint with options changed that add no parameters, or a clear refusal."""

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from neurhal_loc.model.weights import SHIPPED, load_model

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "set_model_options.py"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True)


@pytest.mark.skipif(not SHIPPED.is_file(), reason=f"no shipped weights at {SHIPPED}")
def test_options_without_new_parameters_are_set_and_every_tensor_kept(tmp_path):
    out = tmp_path / "gamma0.pt"  # the paper's ablation: nothing outpainted
    result = _run(str(SHIPPED), str(out), "gamma=0.0")
    assert result.returncode == 0, result.stderr
    model, meta = load_model(out)
    assert meta["architecture"] == "xfeat-lighterglue" and model.config.gamma == 0.0 and model.plane((64, 48)).pad == (0, 0)
    assert meta["localize_defaults"] == {} and "recalibrate" in result.stdout  # thresholds of the old options dropped
    assert meta["network_height"] == load_model()[1]["network_height"]
    before, after = torch.load(SHIPPED, weights_only=True)["model"], torch.load(out, weights_only=True)["model"]
    assert before.keys() == after.keys() and all(torch.equal(before[k], after[k]) for k in before)


@pytest.mark.skipif(not SHIPPED.is_file(), reason=f"no shipped weights at {SHIPPED}")
@pytest.mark.parametrize("option, message", [
    ("outpaint_layers=2", "change the parameters"),  # the file holds no weights for the off-image branch
    ("stride=16", "not a valid model configuration"),
    ("sharpness=2", "not options of architecture 'xfeat-lighterglue': sharpness"),
    ("gamma", "expected NAME=VALUE"),
])
def test_options_that_need_training_or_do_not_exist_are_refused(tmp_path, option, message):
    out = tmp_path / "refused.pt"
    result = _run(str(SHIPPED), str(out), option)
    assert result.returncode != 0 and message in result.stderr and not out.exists(), result.stderr
