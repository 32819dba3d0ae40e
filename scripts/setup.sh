#!/usr/bin/env bash
# Create or refresh the virtual environment and install mi-normalmap with its dev extras.
# Usage: scripts/setup.sh PYTHON VENV
# On a fresh Debian 12 machine `python3 -m venv` needs the python3-venv package: installed
# here when running as root, otherwise the command to run is printed.
set -euo pipefail
PYTHON=${1:-python3}
VENV=${2:-.venv}

as_root_or_say() {  # $1: the apt packages; runs apt-get as root, else prints the fix and fails
    if [ "$(id -u)" = 0 ]; then
        # Try the existing package lists first; refresh them only when that fails.
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $1 >/dev/null 2>&1 || {
            apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $1 >/dev/null; }
    else
        echo "mi-normalmap setup: missing system packages; run as root: apt-get update && apt-get install -y $1" >&2
        exit 1
    fi
}

command -v "$PYTHON" >/dev/null || as_root_or_say "python3 python3-venv"
if [ ! -x "$VENV/bin/python" ]; then
    if ! "$PYTHON" -m venv "$VENV" 2>/dev/null; then
        rm -rf "$VENV"
        as_root_or_say "python3-venv"
        "$PYTHON" -m venv "$VENV"
    fi
fi
# pip's and setuptools' chatter goes to a log; it is shown only when the install fails.
log="$VENV/setup.log"
echo "mi-normalmap setup: installing into $VENV (log: $log)"
if ! { "$VENV/bin/python" -m pip install -q --disable-pip-version-check --upgrade pip &&
       "$VENV/bin/python" -m pip install -q --disable-pip-version-check -e '.[dev]'; } >"$log" 2>&1; then
    cat "$log" >&2
    echo "mi-normalmap setup: pip install failed (see above)" >&2
    exit 1
fi
