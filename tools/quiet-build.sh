#!/bin/sh
# Keeps a build's log short: the full log goes to build/last-build.log, the terminal gets warnings,
# errors and test results. The exit status is the build's (the Makefile uses pipefail).
log="$(dirname "$0")/../build/last-build.log"
mkdir -p "$(dirname "$log")"
tee "$log" | grep -E --line-buffered "error|Error|ERROR|warning:|FAIL|PASS|\[ *[0-9]+%\] Built|tests, .* errors|Summary|RESULT" || true
