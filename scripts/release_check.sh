#!/usr/bin/env bash
# make release-check: build the sdist and the wheel (the wheel from the sdist, as `python -m build`
# does), install the wheel into a fresh virtual environment and run the package from outside the
# clone, so a preset, table config or tune space missing from the package data fails here.
#   usage: scripts/release_check.sh BUILD_PYTHON FRESH_PYTHON TORCH_SPEC...
set -euo pipefail
cd "$(dirname "$0")/.."
build_python=$1; fresh_python=$2; shift 2
dist=dist
check_venv=.release-check-venv
rm -rf "$dist" "$check_venv"
"$build_python" -m build --outdir "$dist" . >"$dist.log" 2>&1 || { tail -40 "$dist.log"; exit 1; }
wheel=$(ls "$dist"/convitac-*.whl)
sdist=$(ls "$dist"/convitac-*.tar.gz)
echo "built $sdist and $wheel"
root=$PWD
work=$(mktemp -d)
# the check venv holds a second torch (about 6 GB): remove it with the scratch folder, pass or fail
trap 'rm -rf "$work" "$root/$check_venv"' EXIT
"$fresh_python" -m venv "$check_venv"
bin=$root/$check_venv/bin
"$bin/python" -m pip install -q --upgrade pip
"$bin/python" -m pip install -q "$@"          # torch first, on its own, as make venv does
"$bin/python" -m pip install -q "$root/$wheel"
cd "$work"                                      # nothing of the clone on the path
export HF_HUB_OFFLINE=1
"$bin/python" - "$OLDPWD/src/convitac" <<'PY'
import sys
from importlib.resources import files
from pathlib import Path

import convitac

src = Path(sys.argv[1])
installed = Path(convitac.__file__).parent
assert src.resolve() != installed.resolve(), f"imported the clone, not the wheel: {installed}"
shipped = sorted(
    str(p.relative_to(src)) for p in src.rglob("*")
    if p.is_file() and p.suffix not in (".py", ".pyc") and "__pycache__" not in p.parts
)
missing = [f for f in shipped if not (installed / f).is_file()]
assert not missing, f"package data missing from the wheel: {missing}"
assert files("convitac").joinpath("py.typed").is_file()
print(f"wheel holds all {len(shipped)} data files of src/convitac (presets, tables, tune spaces, py.typed)")
PY
"$bin/convitac" --version
"$bin/convitac" demo --quick --out "$work/demo" --run.progress false
"$bin/convitac" data limits >"$work/limits.txt"
head -3 "$work/limits.txt"
echo "release check passed: $wheel installs and runs in a fresh environment"
