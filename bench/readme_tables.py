"""Regenerates every generated block of README.md from the committed JSON results (and the parameter
declarations), so that no table in the README is typed by hand or older than its data.

    python bench/readme_tables.py            # rewrite the blocks in README.md
    python bench/readme_tables.py --check    # exit 1 if a block differs from what its JSON gives

A block is the text between ``<!-- generated:NAME -->`` and ``<!-- /generated:NAME -->``; NAME is a key
of SECTIONS (its JSON file and the markdown function of the script that wrote it)."""

import argparse
import importlib
import json
import os
import re
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
README = os.path.join(ROOT, "README.md")

# name -> (JSON file under the repository, module in bench/, function(json) -> markdown)
SECTIONS = {
    "benchmark": ("docs/benchmark-results.json", "benchmark", lambda m, d: m.markdown(d, summary_only=True)),
    "pick": ("docs/benchmark-results.json", "pick", lambda m, d: m.markdown(d)),
    "dynamic": ("docs/dynamic.json", "dynamic", lambda m, d: m.markdown(d)),
    "scale": ("docs/scale/scale.json", "scale", lambda m, d: _no_title(m.markdown(d, "scale.png", "docs/scale/scale.png"))),
    "scale30": ("docs/scale30/scale.json", "scale", lambda m, d: _no_title(m.markdown(d))),
    "queries": ("docs/queries.json", "queries", lambda m, d: m.markdown(d)),
    "distributed": ("docs/distributed.json", "dask_views", lambda m, d: m.markdown(d)),
    "instances": ("docs/instances.json", "instances", lambda m, d: m.markdown(d)),
    "packets": ("docs/packets.json", "packets", lambda m, d: m.markdown(d)),
    "bv_kinds": ("docs/bv_kinds.json", "bv_kinds", lambda m, d: m.markdown(d)),
    "ray_classification": ("docs/ray_classification.json", "ray_classification", lambda m, d: m.markdown(d)),
}
def _no_title(md):
    """A standalone report's markdown inside a README section: its top-level title dropped."""
    return re.sub(r"\A# [^\n]*\n+", "", md)


BLOCK = re.compile(r"(<!-- generated:(\w+) -->\n)(.*?)(<!-- /generated:\2 -->)", re.S)


def render(name):
    path, module, fn = SECTIONS[name]
    sys.path.insert(0, HERE)
    sys.path.insert(0, ROOT)
    with open(os.path.join(ROOT, path)) as f:
        data = json.load(f)
    return fn(importlib.import_module(module), data)


def regenerate(text):
    """(new README text, names of the blocks found); unknown block names raise."""
    names = []

    def sub(m):
        name = m.group(2)
        if name not in SECTIONS:
            raise KeyError(f"README block {name!r} has no source in bench/readme_tables.py SECTIONS")
        names.append(name)
        text = render(name)
        return m.group(1) + text + ("" if text.endswith("\n") else "\n") + m.group(4)

    return BLOCK.sub(sub, text), names


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="only compare; exit 1 when a block is stale")
    a = ap.parse_args(argv)
    with open(README) as f:
        text = f.read()
    new, names = regenerate(text)
    if a.check:
        if new != text:
            print("README.md: generated blocks are stale; run python bench/readme_tables.py", file=sys.stderr)
            return 1
        print(f"README.md: {len(names)} generated blocks current ({', '.join(names)})")
        return 0
    with open(README, "w") as f:
        f.write(new)
    print(f"README.md: regenerated {', '.join(names) or 'no blocks'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
