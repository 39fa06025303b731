#!/usr/bin/env bash
# The package as a user gets it: build the wheel, install it with the pinned constraints into a
# fresh venv, and from a folder outside the checkout run the first-contact commands: --help,
# build-fmu, the environment, and export of a committed run. Fails loudly on the first failure.
# Usage: .ci/wheel_test.sh [WORKDIR]   (default: a temp folder, removed at the end)
set -euo pipefail
REPO="$(cd "$(dirname "$0")/.." && pwd)"
PYTHON="${PYTHON:-python3}"
RUN="${RUN:-tests/data/runs/paper}"  # a committed run (config.toml + policy.pt): the tests' fixture

if [ $# -ge 1 ]; then
    WORK="$(mkdir -p "$1" && cd "$1" && pwd)"
else
    WORK="$(mktemp -d "${TMPDIR:-/tmp}/cdrloa-wheel-test.XXXXXX")"
    trap 'rm -rf "$WORK"' EXIT
fi
case "$WORK/" in "$REPO/"*) echo "wheel_test: WORKDIR must be outside the checkout" >&2; exit 2;; esac

step() { echo "wheel_test: $*"; }
fail() { echo "wheel_test: FAILED: $*" >&2; exit 1; }
trap 'echo "wheel_test: FAILED at line $LINENO: $BASH_COMMAND" >&2' ERR
start=$SECONDS

# the build's inputs (tracked or new, never ignored files such as build/ or __pycache__), copied:
# building in place would leave build/lib/ in the checkout, and stale files there in the wheel
step "building the wheel from a copy of $REPO's package files"
mkdir -p "$WORK/src"
git -C "$REPO" ls-files -z --cached --others --exclude-standard -- pyproject.toml setup.py \
    MANIFEST.in README.md LICENSE constraints.txt cdrloa fmu_build export/runtime modelica |
    (cd "$REPO" && xargs -0 sh -c 'for f; do [ -e "$f" ] && printf "%s\0" "$f"; done' _) |
    tar -C "$REPO" --null -T - -cf - | tar -C "$WORK/src" -xf -
"$PYTHON" -m pip wheel --quiet --no-deps -w "$WORK/dist" "$WORK/src"
wheels=("$WORK"/dist/cdrloa-*.whl)
[ ${#wheels[@]} -eq 1 ] && [ -f "${wheels[0]}" ] || fail "expected one cdrloa wheel in $WORK/dist"
WHEEL="${wheels[0]}"
"$PYTHON" - "$WHEEL" <<'EOF' || fail "the wheel lacks its package data"
import sys, zipfile
names = set(zipfile.ZipFile(sys.argv[1]).namelist())
need = ["cdrloa/_data/fmu_build/glue/glue.c", "cdrloa/_data/fmu_build/tools/describe.c",
        "cdrloa/_data/fmu_build/vessel/vessel.c", "cdrloa/_data/runtime/cdrloa_policy.c",
        "cdrloa/_data/modelica/CDRLOA/package.mo"]
missing = [n for n in need if n not in names]
sys.exit(f"missing from the wheel: {missing}" if missing else 0)
EOF
built=$SECONDS

step "installing $(basename "$WHEEL") into a fresh venv with $REPO/constraints.txt"
"$PYTHON" -m venv "$WORK/venv"
VPY="$WORK/venv/bin/python"
# torch==2.13.0 is the CPU build on this machine's disk (constraints.txt pins it)
"$VPY" -m pip install --quiet -c "$REPO/constraints.txt" "$WHEEL"
"$VPY" -m pip show --quiet torch >/dev/null || fail "torch is not installed"
"$VPY" -c "import torch, sys; v = torch.__version__; sys.exit(0 if v.startswith('2.13.0') and '+cu' not in v else f'torch {v} is not the 2.13.0 CPU build')"
installed=$SECONDS

mkdir -p "$WORK/outside"
cd "$WORK/outside"  # nothing of the checkout is importable or found from here
export XDG_CACHE_HOME="$WORK/cache"  # the user cache the installed cdrloa builds its FMU into
unset CDRLOA_CACHE_DIR PYTHONPATH || true
CLI="$WORK/venv/bin/cdrloa"

step "cdrloa --help"
"$CLI" --help >help.txt || fail "cdrloa --help"
grep -q "build-fmu" help.txt || fail "cdrloa --help does not list build-fmu"

step "cdrloa build-fmu --out Vessel.fmu"
"$CLI" build-fmu --out Vessel.fmu
"$VPY" -c "import zipfile; assert 'modelDescription.xml' in zipfile.ZipFile('Vessel.fmu').namelist()"

step "gym.make(cdrloa/VesselAvoid-v0): reset and step"
"$VPY" - "$WORK" <<'EOF'
import logging, sys
from pathlib import Path
logging.basicConfig(level=logging.INFO, format="wheel_test: %(name)s: %(message)s")
import gymnasium as gym
import cdrloa
work = Path(sys.argv[1])
assert Path(cdrloa.__file__).is_relative_to(work / "venv"), f"cdrloa came from {cdrloa.__file__}"
env = gym.make(cdrloa.ENV_ID)
obs, info = env.reset(seed=0)
for action in (0, 1, 2, 3):
    obs, reward, terminated, truncated, info = env.step(action)
assert obs.shape == env.observation_space.shape and env.observation_space.contains(obs)
fmu = env.unwrapped.plant.fmu_path
assert fmu.is_relative_to(work / "cache" / "cdrloa"), f"the env's FMU is {fmu}, not in the cache"
print(f"wheel_test: 4 steps, reward {reward:.3f}, FMU {fmu}")
env.close()
EOF

step "cdrloa export on a copy of $RUN"
cp -r "$REPO/$RUN" run
rm -f run/checkpoint.pt run/.lock
"$CLI" export run --out export
for f in policy.onnx Controller.fmu Controller3.fmu export.json; do
    [ -s "export/$f" ] || fail "cdrloa export wrote no export/$f"
done
[ -n "$(ls export/c/*.c 2>/dev/null)" ] || fail "cdrloa export wrote no C"

step "passed: wheel built in $((built - start)) s, installed in $((installed - built)) s, commands in $((SECONDS - installed)) s; total $((SECONDS - start)) s"
