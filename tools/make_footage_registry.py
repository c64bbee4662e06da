#!/usr/bin/python3
# Run with the venv's python: .venv/bin/python tools/make_footage_registry.py [SOURCES_JSON]
"""Write src/softtrack/footage_registry.json from a copy's sources.json (default: ../shared/data's).

The registry is committed: it is what a clone without the copy fetches the footage by (pinned
commit URLs, sha256). Run this again when the copy's sources.json changes; test_footage.py checks
that the committed registry is what this writes from the copy in use.
"""
import argparse
import json
import sys
from pathlib import Path

from softtrack import footage


def registry_text(sources_path):
    """The registry file's text for the sources.json at sources_path (stable: sorted, indented)."""
    with open(sources_path) as f:
        return json.dumps(footage.registry_from_sources(json.load(f)), indent=1) + "\n"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sources", nargs="?", type=Path, default=footage.SHARED_DIR / "sources.json")
    parser.add_argument("--out", type=Path, default=footage.REGISTRY_PATH)
    args = parser.parse_args(argv)
    try:
        text = registry_text(args.sources)
    except (OSError, ValueError, KeyError) as exc:
        print(f"make_footage_registry: error: {args.sources}: {exc}", file=sys.stderr)
        return 2
    args.out.write_text(text)
    print(f"make_footage_registry: {len(json.loads(text)['files'])} files -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
