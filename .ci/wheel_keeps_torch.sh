#!/usr/bin/env bash
# The built wheel, installed into a fresh venv that already holds the CPU torch of
# constraints.txt (torch==2.13.0+cpu; PyPI's default build is the CUDA one), keeps that torch:
# the package requires a compatible range, not the exact build. The fresh venv sees the
# repository venv's packages through a .pth file (so it holds torch without a copy), and the
# install runs with --no-index: replacing torch, or fetching anything, fails it (setuptools,
# which torch requires, is installed first). Its `lga --version` names the commit it was built from.
set -euo pipefail
cd "$(dirname "$0")/.."
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
.venv/bin/pip wheel -q --no-deps -w "$tmp/dist" .
python3 -m venv "$tmp/v"
site=$("$tmp/v/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
.venv/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])' > "$site/held.pth"
"$tmp/v/bin/python" -m pip install -q "setuptools>=77.0.3"  # torch's own requirement, which .venv may lack
before=$("$tmp/v/bin/python" -c 'import torch; print(torch.__version__)')
"$tmp/v/bin/python" -m pip install -q --no-index "$tmp"/dist/lga-*.whl
after=$("$tmp/v/bin/python" -c 'import torch; print(torch.__version__)')
where=$("$tmp/v/bin/python" -c 'import lga, sys; from lga import train; print(lga.__file__)')
version=$("$tmp/v/bin/python" -m lga.cli --version)  # the wheel names the commit it was built from
echo "torch before $before, after $after; lga from $where; $version"
[[ "$before" == "$after" && "$where" == "$tmp/v/"* && "$version" == *"$(git rev-parse HEAD)"* ]]
