"""The README's Python snippets are the tested code: every ```python block of the "Use" section runs,
in order, in one namespace (each block may use names from the blocks before it)."""

import os
import re

README = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "README.md")


def use_blocks():
    text = open(README, encoding="utf-8").read()
    start = text.index("\n## Use")
    end = text.index("\n## ", start + 1)
    return re.findall(r"```python\n(.*?)```", text[start:end], flags=re.S)


def test_readme_has_snippets():
    assert len(use_blocks()) >= 4


def test_readme_use_snippets_run(tmp_path):
    """Warp kernels need their source in a file: the blocks are written to one module and run."""
    import runpy

    path = tmp_path / "readme_use.py"
    path.write_text("\n\n".join(f"# ---- README Use, block {i + 1}\n{b}" for i, b in enumerate(use_blocks())))
    runpy.run_path(str(path), run_name="readme_use")


def test_generated_blocks_are_current():
    """Every table between <!-- generated:NAME --> markers is what bench/readme_tables.py makes from the
    committed JSON: no hand-typed or stale numbers."""
    import sys

    root = os.path.dirname(README)
    sys.path.insert(0, os.path.join(root, "bench"))
    import readme_tables

    text = open(README, encoding="utf-8").read()
    new, names = readme_tables.regenerate(text)
    assert "benchmark" in names
    assert new == text, "README generated blocks are stale: run python bench/readme_tables.py"
