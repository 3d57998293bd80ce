#!/usr/bin/env bash
# Install stlrom, a peer in benchmarks/bench_stl.py. PyPI has only its source: pip compiles
# the C++ library (cmake, g++), whose STL parser is generated with bison and flex.
#
# Usage: benchmarks/install_stlrom.sh            (as root, or with sudo available)
#        PYTHON=/path/to/venv/bin/python benchmarks/install_stlrom.sh
set -euo pipefail

PYTHON="${PYTHON:-python}"
SUDO=""
if [ "$(id -u)" -ne 0 ]; then
    SUDO="sudo"
fi

$SUDO apt-get update
$SUDO apt-get install -y bison flex cmake g++
# 0.3.0 is the version measured in BENCHMARKS.md.
"$PYTHON" -m pip install "stlrom==0.3.0"
"$PYTHON" -c "import stlrom" && echo "stlrom installed"
