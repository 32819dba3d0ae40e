#!/usr/bin/env bash
# Make sure Dr.Jit's LLVM backend works (it aborts the process with Debian 12's libLLVM 15).
# The diagnosis comes from `mi-normalmap doctor --check` (mi_normalmap.variant.probe_backends,
# which tests in a child process).
# As root the fix (libllvm19) is installed; otherwise the command to run is printed.
set -uo pipefail
PY=${1:-.venv/bin/python}
check() { "$PY" -m mi_normalmap.cli doctor --check; }
check && exit 0
if [ "$(id -u)" != 0 ]; then
    echo "mi-normalmap setup: run as root: apt-get update && apt-get install -y libllvm19" >&2
    exit 1
fi
echo "mi-normalmap setup: installing libllvm19 for Dr.Jit's LLVM backend" >&2
if ! DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19 >/dev/null 2>&1; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19 >/dev/null
fi
check
