"""The model package's registry: each network by name, checkpoints that store the name and the conf, and the
checkpoints from before it refused where they used an option that left, naming the commit that loads them."""

import ast
from pathlib import Path

import pytest
import torch

from neurhal_loc.errors import DatasetError
from neurhal_loc.model import ARCHITECTURES, LAST_COMMIT_WITH_EVERY_OPTION, architecture_class
from neurhal_loc.model.weights import SHIPPED, load_model

PACKAGE = Path(__file__).resolve().parents[1] / "neurhal_loc"


def test_the_registered_networks_and_their_confs():
    assert set(ARCHITECTURES) == {"paper", "xfeat-lighterglue"}
    for name in ARCHITECTURES:
        cls = architecture_class(name)
        assert cls.name == name and cls.Conf().problem() is None and "nre_loss" in cls.losses


def test_a_checkpoint_stores_its_architecture_and_conf(tiny_weights):
    stored = torch.load(tiny_weights, weights_only=True)
    assert stored["architecture"] == "paper" and stored["model_config"]["dim"] == 32
    model, meta = load_model(tiny_weights)
    assert type(model).__name__ == "PaperNeurHal" and meta["model_config"] == stored["model_config"]


def test_a_checkpoint_from_before_the_registry_loads_unless_it_used_an_option_that_left(tmp_path):
    """The shipped file predates the registry (one config for every network, "head" naming the one): it loads as
    xfeat-lighterglue. The same file with one of the options the networks lost switched on is refused, naming the
    commit that loads it; so is one naming an architecture that does not exist."""
    stored = torch.load(SHIPPED, weights_only=True)
    assert "architecture" not in stored and stored["model_config"]["head"] == "lighterglue"
    assert load_model(SHIPPED)[1]["architecture"] == "xfeat-lighterglue"
    own = set(architecture_class("xfeat-lighterglue").Conf.__dataclass_fields__)
    left = next(k for k, v in stored["model_config"].items() if v is False and k not in own)  # a switch that left
    retired = dict(stored, model_config={**stored["model_config"], left: True})
    torch.save(retired, tmp_path / "retired.pt")
    with pytest.raises(DatasetError, match=f"{left} = True.*commit {LAST_COMMIT_WITH_EVERY_OPTION} loads it") as err:
        load_model(tmp_path / "retired.pt")
    assert "retired.pt" in str(err.value)
    torch.save(dict(stored, architecture="transformer"), tmp_path / "unknown.pt")
    with pytest.raises(DatasetError, match="unknown architecture 'transformer'"):
        load_model(tmp_path / "unknown.pt")


def test_the_package_has_no_import_cycle():
    """Module-level imports only (an import inside a function runs when it is called, not when the module loads)."""
    modules = {".".join(p.relative_to(PACKAGE.parent).with_suffix("").parts).removesuffix(".__init__"): p
               for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        targets = set()
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.ImportFrom):
                base = package
                for _ in range(node.level - 1):
                    base = base.rpartition(".")[0]
                stem = (f"{base}.{node.module}" if node.module else base) if node.level else node.module
                targets |= {f"{stem}.{a.name}" if f"{stem}.{a.name}" in modules else stem for a in node.names}
            elif isinstance(node, ast.Import):
                targets |= {a.name for a in node.names}
        graph[name] = {t for t in targets if t in modules and t != name}

    def cycle_from(start, node, seen):
        for nxt in graph[node]:
            if nxt == start:
                return [node, nxt]
            if nxt not in seen:
                seen.add(nxt)
                if (path := cycle_from(start, nxt, seen)) is not None:
                    return [node, *path]
        return None

    cycles = [c for m in graph if (c := cycle_from(m, m, {m})) is not None]
    assert not cycles, cycles[0]
