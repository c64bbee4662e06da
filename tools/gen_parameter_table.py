"""Writes docs/parameters.md, the table of every tracker parameter, from src/softtrack/config.py.

The table is generated, never edited by hand, so that the documentation cannot disagree with the
one place the defaults live: each row is a ``TrackerConfig`` field with its type, its default
(the realtime preset), the thesis preset's value where ``THESIS_OVERRIDES`` changes it, and the
``#:`` comment written above or beside the field in config.py.

    .venv/bin/python tools/gen_parameter_table.py          # rewrite docs/parameters.md
    .venv/bin/python tools/gen_parameter_table.py --check  # exit 1 if it is out of date (a test runs this)
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import sys
from pathlib import Path
from typing import List, Tuple

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "src" / "softtrack" / "config.py"
OUTPUT = REPO / "docs" / "parameters.md"

HEADER = """# Tracker parameters

Generated from `src/softtrack/config.py` by `tools/gen_parameter_table.py`; do not edit by hand
(`test/python/test_parameter_table.py` fails when this page and config.py disagree).

Every parameter is a field of `TrackerConfig`. The command line takes them as
`softtrack track ... --param KEY=VALUE`, the tracker node as private parameters of the same names
(`~KEY`, e.g. `<param name="ransac_threshold" value="25"/>` inside the node, or `rosparam set
/softtrack/ransac_threshold 25` before it starts), and the benchmarks read the same dataclass.
`mode` selects a preset first (`realtime`, the default column, or `thesis`); the other keys
override it. Lengths in pixels are pixels of the processed (downscaled) frame.

| parameter | type | default (`realtime`) | `thesis` | what it is |
|---|---|---|---|---|
"""


def field_comments(source: str) -> dict:
    """The ``#:`` comment of each field of ``TrackerConfig``: the lines above it, or beside it."""
    lines = source.splitlines()
    tree = ast.parse(source)
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "TrackerConfig")
    comments = {}
    for node in cls.body:
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        line = lines[node.lineno - 1]
        text: List[str] = []
        i = node.lineno - 2
        while i >= 0 and lines[i].strip().startswith("#:"):
            text.insert(0, lines[i].strip()[2:].strip())
            i -= 1
        if "#:" in line:
            text.append(line.split("#:", 1)[1].strip())
        comments[node.target.id] = " ".join(text)
    return comments


def _cell(value) -> str:
    text = repr(value) if isinstance(value, str) else str(value)
    return "`" + text + "`"


def _escape(text: str) -> str:
    return text.replace("|", "\\|")


def rows() -> List[Tuple[str, str, str, str, str]]:
    sys.path.insert(0, str(REPO / "src"))
    from softtrack.config import THESIS_OVERRIDES, TrackerConfig

    comments = field_comments(CONFIG.read_text())
    out = []
    for f in dataclasses.fields(TrackerConfig):
        thesis = _cell(THESIS_OVERRIDES[f.name]) if f.name in THESIS_OVERRIDES else "same"
        if f.name == "mode":
            thesis = _cell("thesis")
        out.append((f"`{f.name}`", str(f.type), _cell(f.default), thesis,
                    _escape(comments.get(f.name, ""))))
    return out


def render() -> str:
    return HEADER + "".join("| " + " | ".join(r) + " |\n" for r in rows())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if docs/parameters.md is out of date")
    args = parser.parse_args(argv)
    text = render()
    if args.check:
        if not OUTPUT.exists() or OUTPUT.read_text() != text:
            print(f"gen_parameter_table: {OUTPUT.relative_to(REPO)} is out of date with config.py; "
                  f"run .venv/bin/python tools/gen_parameter_table.py", file=sys.stderr)
            return 1
        return 0
    OUTPUT.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
