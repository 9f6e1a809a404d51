#!/usr/bin/env bash
# The robot's own set, as shipped, on the simulator's devices: the robot manifest
# (tools/apf/manifests/agile_pf_rdkx5.toml: its control config, policy and schedule, no
# auto-enable) with the simulator started first and a profile over the robot's that changes
# only [devices] (the simulator's pseudo-terminals), [cpus] (this machine's 2 cores) and the
# simulated set's stale limits (rt/robots/agile_pf_on_sim_devices.toml, which the test uses
# too). Nothing stands it up but the operator's enable, which this script sends once control
# runs; the latency table is the one `apf up` prints.
#
#   tools/scripts/robot_on_sim.sh [SECONDS] [APF_UP_ARGS...]     # default 30 s
#
# Builds apf in release first (`cargo build --release -p apf`), or runs the binary named by
# the environment's APF (e.g. to compare two builds). The same set is what
# tools/apf/tests/robot_set.rs faults and checks.
set -euo pipefail
cd "$(dirname "$0")/../.."
repo=$(pwd)
seconds=${1:-30}
shift || true
if [[ -n "${APF:-}" ]]; then
    apf=$APF
else
    cargo build --release -p apf
    apf="${CARGO_TARGET_DIR:-$repo/target}/release/apf"
fi

work=$(mktemp -d /tmp/apf-robot-on-sim.XXXXXX)
bus="apf_robot_on_sim_$$"
# The robot's profile with the simulator's devices and cores (shared with the test).
profile="$repo/rt/robots/agile_pf_on_sim_devices.toml"

manifest="$work/robot_on_sim.toml"
python3 - "$repo/tools/apf/manifests/agile_pf_rdkx5.toml" "$profile" "$manifest" <<'EOF'
import sys
src, profile, out = sys.argv[1:]
text = open(src).read()
anchor = "\n# The HI14M0"
robot_profile = "{repo}/rt/robots/agile_pf.toml"
if anchor not in text or robot_profile not in text:
    sys.exit(f"{src} changed its layout: cannot place the simulator in front of it")
if '"--auto-' in text:
    sys.exit(f"{src} stands the robot up by itself: refused")
sim = '''
[[process]]
name = "sim"
command = "apf:sim"
args = ["--dev-dir", "{run_dir}/dev"]
priority = 70
ready_file = "{run_dir}/dev/ready"
'''
text = text.replace(anchor, sim + anchor, 1).replace(robot_profile, profile)
open(out, "w").write(text)
EOF

"$apf" up "$manifest" --duration "$seconds" --run-dir "$work/run" --bus "$bus" "$@" &
up=$!
# Enable once control answers (it starts passive; the enable is refused until it runs).
for _ in $(seq 1 100); do
    if "$apf" enable --bus "$bus" --timeout 1 >/dev/null 2>&1; then
        echo "robot_on_sim: operator enable sent"
        break
    fi
    kill -0 "$up" 2>/dev/null || break
    sleep 0.2
done
wait "$up"
