"""The public API as a notebook user meets it: the README's example runs as written, and every name
``neurhal_loc`` exports is importable."""

import importlib
import re
from pathlib import Path

import neurhal_loc

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_example() -> str:
    text = README.read_text()
    section = text[text.index("### From Python"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_readme_example_runs_as_written(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    exec(compile(readme_example(), str(README), "exec"), {})
    posed = eval(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(posed) == {"NeurHal+NRE", "auto"}
    assert posed["auto"] >= 1  # SIFT poses queries of a synthetic room
    assert (tmp_path / "report" / "report.md").is_file() and (tmp_path / "maps.h5").is_file()


def test_every_exported_name_imports():
    importlib.import_module("neurhal_loc.train.config")  # a subpackage imported first must not shadow an export

    for name in neurhal_loc.__all__:
        value = getattr(neurhal_loc, name)
        assert callable(value) or name == "__version__", name
    from neurhal_loc import Dataset, evaluate, localize, match  # the issue's own example

    assert callable(match) and callable(localize) and callable(evaluate) and isinstance(Dataset, type)
