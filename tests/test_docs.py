"""The user documentation stays true: the tables of docs/results.md are those the script generates
from the committed docs/study run, and docs/ and the README speak of the software, not of its history."""

import pathlib
import re
import runpy

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_results_tables_are_generated_from_docs_study():
    script = runpy.run_path(str(ROOT / "experiments" / "results_tables.py"))
    generated = script["tables_markdown"](str(ROOT / "docs" / "study"))
    written = script["generated_block"]((ROOT / "docs" / "results.md").read_text())
    assert written == generated, "docs/results.md: run python experiments/results_tables.py docs/study --write docs/results.md"


def test_docs_and_readme_have_no_diary_language():
    """Measurement history goes to docs/history.md alone."""
    pattern = re.compile(r"session|stop [0-9]|issue [0-9]", re.I)
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    found = [f"{p.name}:{i}: {line.strip()}" for p in pages if p.name != "history.md"
             for i, line in enumerate(p.read_text().splitlines(), 1) if pattern.search(line)]
    assert not found, "\n".join(found[:20])
