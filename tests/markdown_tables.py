"""Markdown tables as a reader's renderer sees them (markdown-it, the parser behind rich): every block of lines
that looks like a table must parse as one, and every row must have its header's number of cells."""

from __future__ import annotations

import re

from markdown_it import MarkdownIt

_UNESCAPED_PIPE = re.compile(r"(?<!\\)\|")
_CODE_SPAN = re.compile(r"`[^`]*`")


def cell_count(row: str) -> int:
    """The cells of a table row: its unescaped pipes outside code spans, less the outer ones."""
    inner = _CODE_SPAN.sub("code", row.strip()).strip("|")
    return len(_UNESCAPED_PIPE.split(inner))


def table_problems(text: str) -> list[str]:
    """What a renderer would show broken: table-like lines that are no table, rows whose cell count is not the header's."""
    tokens = MarkdownIt("commonmark").enable("table").parse(text)
    lines = text.splitlines()
    in_table, problems = set(), []
    for token in tokens:
        if token.type != "table_open":
            continue
        start, stop = token.map
        in_table.update(range(start, stop))
        header = cell_count(lines[start])
        for n in range(start + 2, stop):
            if cell_count(lines[n]) != header:
                problems.append(f"line {n + 1}: {cell_count(lines[n])} cells under a header of {header}: {lines[n][:80]}")
    code = set()
    for token in tokens:
        if token.type in ("fence", "code_block") and token.map:
            code.update(range(*token.map))
    for n, line in enumerate(lines):
        if line.lstrip().startswith("|") and n not in in_table and n not in code:
            problems.append(f"line {n + 1}: looks like a table row but is not in a table: {line[:80]}")
    return problems
