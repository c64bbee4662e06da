"""softtrack.ros.periodic.start_memory_report, the nodes' tracemalloc diagnosis aid, in a process
of its own (tracing would slow every other test): it must name the call site that kept memory."""

import subprocess
import sys
import textwrap


def test_report_names_the_allocation_that_grew(tmp_path):
    report = tmp_path / "memory.txt"
    script = textwrap.dedent(f"""
        import time
        from softtrack.ros.periodic import start_memory_report
        start_memory_report({str(report)!r}, 0.3)
        time.sleep(0.45)                                   # the first report: the baseline
        kept = [bytearray(2 ** 20) for _ in range(8)]      # 8 MiB that stay alive
        time.sleep(0.6)
        """)
    subprocess.run([sys.executable, "-c", script], check=True, timeout=60)
    text = report.read_text()
    reports = text.count("--- t ")
    assert reports >= 2, text
    assert "RSS" in text and "traced" in text
    grown = [line for line in text.splitlines() if "<string>:6" in line]
    assert grown, text
    assert float(grown[-1].split()[0]) >= 8 * 1024 - 1, grown  # KiB


def test_off_without_a_path(tmp_path):
    from softtrack.ros.periodic import start_memory_report

    assert start_memory_report("", 1.0) is None
    assert start_memory_report(str(tmp_path / "x.txt"), 0.0) is None
