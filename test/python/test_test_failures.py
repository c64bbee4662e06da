"""tools/test-failures.py: the last lines of a CI log say which test case failed and why."""
import subprocess
import sys
from pathlib import Path

TOOL = Path(__file__).resolve().parents[2] / "tools" / "test-failures.py"

# as rosunit writes it: the exception's message, then the traceback
ROSUNIT_XML = """<?xml version="1.0" encoding="utf-8"?>
<testsuite errors="0" failures="1" name="unittest.suite.TestSuite" tests="1" time="1.0">
  <testcase classname="__main__.OverloadTest" name="test_overload" time="1.0">
    <failure type="AssertionError">99.0 not greater than or equal to 100.0 : input not 2.0x the rate
  File "/usr/lib/python3.11/unittest/case.py", line 57, in testPartExecutor
    yield
  File "overload_test.py", line 47, in test_overload
    self.assertGreaterEqual(summary["input_hz"], overload * summary["answered_hz"],
</failure>
  </testcase>
  <testcase classname="__main__.OverloadTest" name="test_fine" time="1.0"/>
</testsuite>
"""


def run(results: Path):
    return subprocess.run([sys.executable, str(TOOL), str(results)], capture_output=True, text=True, timeout=30)


def test_names_the_failed_case_with_its_message_and_statement(tmp_path):
    (tmp_path / "softtrack").mkdir()
    (tmp_path / "softtrack" / "rosunit-overload.xml").write_text(ROSUNIT_XML)
    (tmp_path / "softtrack" / "broken.xml").write_text("<testsuite")
    r = run(tmp_path)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 2, lines
    broken, overload = lines
    assert broken.startswith("broken.xml: unreadable result file")
    assert overload.startswith("rosunit-overload.xml: __main__.OverloadTest.test_overload failure:")
    assert "99.0 not greater than or equal to 100.0" in overload
    assert "self.assertGreaterEqual(" in overload
    assert "test_fine" not in r.stdout


def test_no_directory_is_one_line_of_usage(tmp_path):
    r = run(tmp_path / "missing")
    assert r.returncode == 2 and r.stderr.strip().startswith("usage:") and "Traceback" not in r.stderr
