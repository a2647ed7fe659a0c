"""The README's library example runs as written."""

import pathlib
import re


def test_readme_library_example_runs(capsys):
    text = (pathlib.Path(__file__).resolve().parents[1] / "README.md").read_text()
    block = re.search(r"## Library\s+```python\n(.*?)```", text, re.S).group(1)
    exec(compile(block, "<README example>", "exec"), {})
    assert capsys.readouterr().out.strip()
