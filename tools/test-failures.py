#!/usr/bin/python3
"""Prints one line per failed or erroring test case in a catkin test_results directory, with the
start of its message, so that the last lines of a CI log say why (catkin_test_results names only
the files). Usage: tools/test-failures.py build/test_results"""
import sys
import xml.etree.ElementTree as ET
from pathlib import Path


def failures(results_dir):
    for path in sorted(Path(results_dir).rglob("*.xml")):
        try:
            root = ET.parse(path).getroot()
        except ET.ParseError as e:
            yield f"{path.name}: unreadable result file ({e})"
            continue
        for case in root.iter("testcase"):
            for kind in ("failure", "error"):
                for item in case.findall(kind):
                    # rosunit writes the exception's message first, then the traceback, whose last
                    # line is the failed statement; pytest and gtest put the message in an attribute
                    lines = [l.strip() for l in (item.text or "").splitlines() if l.strip()]
                    parts = [item.get("message") or ""] + lines[:1] + lines[-1:] * (len(lines) > 1)
                    text = " ".join(" | ".join(p for p in parts if p).split())
                    yield f"{path.name}: {case.get('classname', '')}.{case.get('name', '')} {kind}: {text[:400]}"


def main(argv):
    if len(argv) != 2 or not Path(argv[1]).is_dir():
        print("usage: tools/test-failures.py TEST_RESULTS_DIR", file=sys.stderr)
        return 2
    for line in failures(argv[1]):
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
