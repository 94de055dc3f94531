"""The project's own Markdown renders: each table in the README, the model card and docs/ parses as a table with
the header's number of cells in every row (the reports evaluate writes are checked where they are made)."""

from pathlib import Path

import pytest

from tests.markdown_tables import table_problems

ROOT = Path(__file__).resolve().parents[1]
DOCUMENTS = [ROOT / "README.md", ROOT / "neurhal_loc" / "weights" / "MODEL_CARD.md", *sorted((ROOT / "docs").glob("*.md"))]


@pytest.mark.parametrize("document", DOCUMENTS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_table_renders(document):
    text = document.read_text()
    assert "|---" in text or document.name != "README.md"  # the README has tables to check
    assert table_problems(text) == []


def test_the_checker_sees_a_broken_table():
    assert table_problems("| a | b |\n|---|---|\n| 1 | 2 |\n") == []
    assert table_problems("| a | b |\n|---|---|\n| 1 | ln|Omega| |\n")[0].startswith("line 3: 4 cells under a header of 2")
    assert "not in a table" in table_problems("text\n| a | b |\n| 1 | 2 |\n")[0]  # no delimiter row
    assert table_problems("| a | b |\n|---|---|\n| 1 | ln\\|Omega\\| |\n") == []  # escaped pipes are text
