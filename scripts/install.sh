#!/usr/bin/env bash
# The install of `make run` and `make test` (Makefile: $(VENV)/.installed), in the order that
# gets the dashboard's default study running soonest on a fresh machine:
#   1. the venv, pip, and the packages the kernels compile with (numpy, scipy, numba, pydantic,
#      tqdm, at the versions pyproject.toml allows);
#   2. in the background, the default study's realtime loop compiling into the kernel cache
#      (`teletune precompile --only loop:ch8-teleop-redundant`, from this checkout; its output in
#      $VENV/early-precompile.log), while
#   3. pip installs the rest, keeping the versions of step 1 (-c). If it cannot, the early compile
#      is stopped (its packages are about to change under it) and the rest installs freely.
# The dashboard's warm worker waits for the early compile's claim on the unit (robots/claims.py)
# and then loads it, instead of compiling it a second time. The early compile ends on its own
# (a minute or two on a cold cache, seconds on a warm one), also if make is interrupted.
#
# usage: scripts/install.sh PYTHON VENV
set -euo pipefail
python=$1
venv=$2
"$python" -m venv "$venv"
py="$venv/bin/python"
"$py" -m pip install --upgrade pip
mapfile -t early < <("$py" - <<'EOF'
import re
import tomllib

names = {"numpy", "scipy", "numba", "pydantic", "tqdm"}
with open("pyproject.toml", "rb") as fh:
    for req in tomllib.load(fh)["project"]["dependencies"]:
        if re.split(r"[<>=!~\[;\s]", req, maxsplit=1)[0].lower() in names:
            print(req)
EOF
)
"$py" -m pip install --no-compile "${early[@]}"
"$py" -m pip freeze --exclude-editable > "$venv/early-constraints.txt"
PYTHONPATH="$PWD" "$py" -m teletune.cli precompile --only loop:ch8-teleop-redundant --json \
    > "$venv/early-precompile.log" 2>&1 < /dev/null &
early_pid=$!
# byte-compiled on first import instead (--no-compile): 23 s less here
if ! "$py" -m pip install --no-compile -e . -c "$venv/early-constraints.txt"; then
    kill "$early_pid" 2>/dev/null || true
    "$py" -m pip install --no-compile -e .
fi
