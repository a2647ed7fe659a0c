"""The README's library example runs as written."""

import pathlib
import re


def test_readme_library_example_runs(capsys):
    text = (pathlib.Path(__file__).resolve().parents[1] / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert len(blocks) >= 2
    namespace = {}
    for block in blocks:  # in order, one namespace, as a reader would paste them
        exec(compile(block, "<README example>", "exec"), namespace)
    assert capsys.readouterr().out.strip()
