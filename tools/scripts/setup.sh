#!/usr/bin/env bash
# Installs the runtimes the workspace needs beside cargo, into <repo>/.venv:
#   - ONNX Runtime (the PyPI wheel `onnxruntime` ships libonnxruntime.so, which the inference
#     service loads at run time; ort's own download of a prebuilt runtime does not work here),
#   - numpy and onnx, for services/inference/fixtures/make_fixtures.py,
#   - mcap, the independent MCAP reader the logger's tests check its files with,
#   - mujoco==3.17.0 (its libmujoco.so, linked by tools/sim_mujoco through mujoco-rs),
#   - tmux (system package, when missing), the terminal the `apf monitor` UI test runs in,
#   - rosbags==0.11.9 (ROS 2's message definitions, CDR, RIHS01 type hashes and rosbag2
#     reader in pure Python), which the ROS 2 bag test opens `apf log export --ros2` with,
#   - the npm client of the Foxglove WebSocket protocol (tools/scripts/foxglove-client, from
#     its package-lock.json) that the bridge's live-view test joins with, when node is here.
# With --with-torch (or APF_SETUP_TORCH=1) it also installs PyTorch, for the TorchScript
# column of `cargo bench -p inference`. That is about 5 GB (the PyPI wheel pulls the CUDA
# libraries even on a CPU-only machine), so it is opt-in.
#
# Idempotent and fast when already done: it only calls pip when an import check fails.
# Usage: tools/scripts/setup.sh [--with-torch]
set -euo pipefail

repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
venv="$repo/.venv"
python="${PYTHON:-python3}"
with_torch="${APF_SETUP_TORCH:-0}"

for arg in "$@"; do
    case "$arg" in
        --with-torch) with_torch=1 ;;
        -h | --help)
            sed -n '2,18p' "${BASH_SOURCE[0]}"
            exit 0
            ;;
        *)
            echo "setup.sh: unknown argument '$arg' (try --help)" >&2
            exit 2
            ;;
    esac
done

# tmux: the terminal `apf monitor`'s UI test (tools/apf/tests/monitor.rs) runs in. Without it
# that check is skipped with a message, so a failed install is only a warning.
if ! command -v tmux >/dev/null 2>&1; then
    echo "setup.sh: installing tmux"
    if [[ "$(id -u)" == "0" ]] && command -v apt-get >/dev/null 2>&1; then
        { apt-get install -y -qq tmux || { apt-get update -qq && apt-get install -y -qq tmux; }; } >/dev/null ||
            echo "setup.sh: warning: apt-get install tmux failed" >&2
    else
        echo "setup.sh: warning: tmux missing and not root with apt-get; install it to run the monitor UI test" >&2
    fi
fi

if [[ ! -x "$venv/bin/python" ]]; then
    echo "setup.sh: creating $venv"
    "$python" -m venv "$venv"
fi
py="$venv/bin/python"

# onnxruntime >= 1.31: ort is built with api-31 and refuses older runtimes.
if ! "$py" - <<'EOF' 2>/dev/null; then
from importlib.metadata import version
version("numpy"), version("onnx"), version("mcap")
major, minor = (int(x) for x in version("onnxruntime").split(".")[:2])
assert (major, minor) >= (1, 31)
EOF
    echo "setup.sh: installing onnxruntime, numpy, onnx, mcap into $venv"
    "$py" -m pip install --quiet --disable-pip-version-check \
        "onnxruntime>=1.31" "numpy>=1.26" "onnx>=1.16" "mcap>=1.2"
fi

# The Zenoh Python client (the bridge's Zenoh version) and xxhash: a ROS 2 laptop on rmw_zenoh,
# for tools/apf/tests/ros2_zenoh.rs (which also uses rosbags, below).
if ! "$py" -c 'from importlib.metadata import version; assert version("eclipse-zenoh") == "1.10.2"; version("xxhash")' 2>/dev/null; then
    echo "setup.sh: installing eclipse-zenoh==1.10.2, xxhash into $venv"
    "$py" -m pip install --quiet --disable-pip-version-check "eclipse-zenoh==1.10.2" "xxhash>=3.4"
fi

# rosbags: a ROS 2 implementation other than ours, for tools/apf/tests/ros2_bag.rs.
if ! "$py" -c 'from importlib.metadata import version; assert version("rosbags") == "0.11.9"' 2>/dev/null; then
    echo "setup.sh: installing rosbags==0.11.9 into $venv"
    "$py" -m pip install --quiet --disable-pip-version-check "rosbags==0.11.9"
fi

# The published Foxglove client (@foxglove/ws-protocol, ws, ajv) for
# tools/apf/tests/foxglove_clients.rs, which skips without node. Offline, a warning.
fox="$repo/tools/scripts/foxglove-client"
if command -v npm >/dev/null 2>&1 && [[ ! -d "$fox/node_modules/@foxglove/ws-protocol" ]]; then
    echo "setup.sh: installing the Foxglove npm client into $fox/node_modules"
    (cd "$fox" && npm ci --no-audit --no-fund --loglevel=error) ||
        echo "setup.sh: warning: npm ci in $fox failed (is the npm registry reachable?); the Foxglove client test will fail until it is installed" >&2
elif ! command -v npm >/dev/null 2>&1; then
    echo "setup.sh: note: no node/npm; the Foxglove npm client test is skipped" >&2
fi

if [[ "$with_torch" == "1" ]] && ! "$py" -c 'from importlib.metadata import version; version("torch")' 2>/dev/null; then
    echo "setup.sh: installing torch into $venv (large download)"
    "$py" -m pip install --quiet --disable-pip-version-check torch
fi

# MuJoCo for tools/sim_mujoco (mujoco-rs 7.0.0+mj-3.17.0 wants exactly this version). Its
# build script links against a file named `libmujoco.so` in MUJOCO_DYNAMIC_LINK_DIR, which
# .cargo/config.toml points at $venv/mujoco/lib; the wheel ships only libmujoco.so.3.17.0.
if ! "$py" -c 'from importlib.metadata import version; assert version("mujoco") == "3.17.0"' 2>/dev/null; then
    echo "setup.sh: installing mujoco==3.17.0 into $venv"
    "$py" -m pip install --quiet --disable-pip-version-check "mujoco==3.17.0"
fi
mj_so="$(ls "$venv"/lib/python3*/site-packages/mujoco/libmujoco.so.3.17.0 2>/dev/null | head -n 1 || true)"
if [[ -z "$mj_so" ]]; then
    echo "setup.sh: mujoco installed but libmujoco.so.3.17.0 not found under $venv" >&2
    exit 1
fi
mkdir -p "$venv/mujoco/lib"
ln -sfn "$mj_so" "$venv/mujoco/lib/libmujoco.so"
ln -sfn "$mj_so" "$venv/mujoco/lib/libmujoco.so.3.17.0"

lib="$(ls "$venv"/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so* 2>/dev/null | head -n 1 || true)"
if [[ -z "$lib" ]]; then
    echo "setup.sh: onnxruntime installed but libonnxruntime.so not found under $venv" >&2
    exit 1
fi
echo "setup.sh: ready (ONNX Runtime: $lib; MuJoCo: $venv/mujoco/lib)"
