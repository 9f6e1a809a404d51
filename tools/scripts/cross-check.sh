#!/usr/bin/env bash
# The aarch64 (RDKX5) checks, run on this x86 machine under qemu-aarch64:
#   build  the release build of `apf` for aarch64-unknown-linux-gnu, what the robot runs
#          (no MuJoCo: --no-default-features),
#   test   the unit and integration tests of shm_types, rt, devices, inference (every engine's
#          reference outputs, the NEON kernel's included) and control, gap's unit and CLI
#          tests, built for aarch64,
#   up     `apf up --duration 10` on the built-in simulator set with every process an aarch64
#          binary: it must reach the policy state, stop in order with control damping, and
#          leave an MCAP log that the native `apf log check` accepts,
#   bundle `apf bundle` of the robot manifest with the aarch64 apf and ONNX Runtime: unpacked by
#          the system's tar, installed by its install.sh into a temporary root where every
#          path of its units and manifest must exist, and the bundled apf's `doctor
#          --manifest` (under qemu) must load the configs and run the policy for a step
#          (tools/apf/tests/bundle.rs, natively, pointed at the aarch64 apf).
# Timing under emulation means nothing (each process runs many times slower than on a board):
# `up` checks function only and judges no budget; missed ticks are printed, not gated.
#
# Sets itself up with tools/scripts/cross.sh --binfmt (root: `up` and `bundle` need the kernel
# to hand aarch64 binaries to qemu when they are exec'd). Usage:
# tools/scripts/cross-check.sh [build|test|up|bundle]... (default: all four, in that order).
set -euo pipefail

repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$repo"
target=aarch64-unknown-linux-gnu
steps=("$@")
((${#steps[@]})) || steps=(build test up bundle)

say() { echo "cross-check.sh: $*" >&2; }
fail() {
    echo "cross-check.sh: error: $*" >&2
    exit 1
}

tools/scripts/cross.sh --binfmt
eval "$(tools/scripts/cross.sh --env)"
target_dir="${CARGO_TARGET_DIR:-$repo/target}"
apf_a64="$target_dir/$target/release/apf"

for step in "${steps[@]}"; do
    t0=$(date +%s)
    case "$step" in
        build)
            say "release build of apf for $target"
            cargo build --release -p apf --no-default-features --target "$target"
            # ELF header: class 64-bit, e_machine 0xB7 (AArch64).
            python3 -c 'import sys; h = open(sys.argv[1], "rb").read(20); sys.exit(not (h[:4] == b"\x7fELF" and h[4] == 2 and h[18:20] == b"\xb7\x00"))' "$apf_a64" ||
                fail "$apf_a64 is not an aarch64 executable"
            ;;
        test)
            say "tests of shm_types, rt, devices, inference, control and gap for $target (under qemu-aarch64)"
            cargo test --no-fail-fast --target "$target" -p shm_types -p rt -p devices -p inference -p control
            # gap: its unit tests and the CLI's. Its selftest (tests/selftest.rs: whole
            # diagnoses of synthetic cases, f64 arithmetic that is the same here) takes over
            # 10 minutes under emulation and runs natively in the workspace tests.
            cargo test --no-fail-fast --target "$target" -p gap --lib --test cli
            ;;
        up)
            [[ -x "$apf_a64" ]] || fail "no $apf_a64: run the build step first"
            work="$(mktemp -d)"
            trap 'rm -rf "$work"' EXIT
            say "apf up --duration 10 on the built-in simulator set, every process aarch64 (under qemu)"
            # The built-in manifest with inference moved beside control on core 1: emulated,
            # every process runs tens of times slower, and core 0 cannot hold the simulator,
            # sensing and inference at once (sensing starved behind the simulator's FIFO
            # priority, the IMU went stale for up to 0.2 s and control never left stand-up).
            # Control keeps its core's top priority. Its staleness limits are ten times the
            # simulated set's (stale action 400 ms, joint state 200 ms, IMU 500 ms, and the
            # action-delay budget they are bounded by, 200 ms), and so is sensing's: emulation
            # stalls a process for up to 0.2 s, and what is checked here is function, the
            # watchdogs' timing being what only native runs (and the robot) can judge. Judged
            # nowhere: under emulation the budgets fail by construction.
            python3 - tools/apf/manifests/sim.toml services/control/control.toml "$work" <<'EOF'
import os, re, sys
manifest, control, work = sys.argv[1:4]
text = open(manifest).read()
block = re.search(r'\[\[process\]\]\nname = "inference"\n.*?(?=\n\[\[process\]\]|\Z)', text, re.S)
moved = re.sub(r"^cpu = 0$", "cpu = 1", block.group(0), count=1, flags=re.M)
assert moved != block.group(0), "no 'cpu = 0' in the inference process"
text = text[: block.start()] + moved + text[block.end() :]
relaxed = os.path.join(work, "control_emulated.toml")
assert "{repo}/services/control/control.toml" in text
text = text.replace("{repo}/services/control/control.toml", relaxed)
# Sensing's own IMU staleness limit (its heartbeat), likewise ten times its default.
assert '"--imu", "{run_dir}/dev/imu"' in text
text = text.replace('"--imu", "{run_dir}/dev/imu"', '"--imu", "{run_dir}/dev/imu", "--stale-ms", "500"')
open(os.path.join(work, "sim_emulated.toml"), "w").write(text)
cfg = open(control).read()
for key in ("stale_action_ms", "stale_joint_state_ms", "stale_imu_ms", "action_delay_budget_ms"):
    cfg, n = re.subn(rf"^{key} = ([0-9.]+)", lambda m: f"{key} = {10 * float(m.group(1))}", cfg, flags=re.M)
    assert n == 1, key
open(relaxed, "w").write(cfg)
EOF
            "$apf_a64" up "$work/sim_emulated.toml" --duration 10 --run-dir "$work/run" \
                --report "$work/report.json" --bus "apf-a64-$$" >"$work/up.txt" 2>&1 || true
            cat "$work/up.txt"
            mcap="$(ls "$work"/run/log/*.mcap 2>/dev/null | head -n 1 || true)"
            [[ -n "$mcap" ]] || fail "the emulated run left no MCAP log in $work/run/log"
            say "native apf log check $mcap"
            # The native apf the workspace tests built (.ci/run runs them first); a build of
            # its own would resolve other features and rebuild half the dependencies.
            apf_native="$target_dir/debug/apf"
            if [[ ! -x "$apf_native" ]]; then
                cargo build --quiet -p apf
            fi
            "$apf_native" log check "$mcap" ||
                fail "the native apf log check refused the aarch64 set's log"
            python3 - "$work/report.json" <<'EOF' || fail "the emulated run did not do what the set does"
import json, sys
rep = json.load(open(sys.argv[1]))
states = [s["state"] for s in rep["states"]]
c = rep["counters"]
print(f"cross-check.sh: states {' -> '.join(states)}; control ticks {c['control_ticks']}, "
      f"missed {c['missed_ticks']} (overrun {c['overrun_ticks']}, late wake-up "
      f"{c['late_wakeup_ticks']}), invalid actions {c['invalid_actions']}, crc errors {c['crc_errors']}",
      file=sys.stderr)
problems = []
if "policy" not in states:
    problems.append("control never reached the policy state")
if not states or states[-1] != "damping":
    problems.append(f"the run did not end damping (last state: {states[-1] if states else 'none'})")
if c["control_ticks"] == 0:
    problems.append("control ran no tick")
if c["invalid_actions"]:
    problems.append("invalid actions reached control")
crashed = [p["name"] for p in rep["processes"] if p.get("restarts", 0) > 0]
if crashed:
    problems.append(f"restarted: {', '.join(crashed)}")
for p in problems:
    print(f"cross-check.sh: {p}", file=sys.stderr)
sys.exit(1 if problems else 0)
EOF
            ;;
        bundle)
            [[ -x "$apf_a64" ]] || fail "no $apf_a64: run the build step first"
            say "apf bundle for $target: unpack, install.sh into a temporary root, the bundled doctor under qemu"
            # The native test binary the workspace tests built (--workspace: the same feature
            # resolution, so nothing is rebuilt), the bundle made for aarch64. The aarch64
            # ORT_DYLIB_PATH of cross.sh --env is not for native processes.
            env -u ORT_DYLIB_PATH APF_BUNDLE_TARGET="$target" APF_BUNDLE_APF="$apf_a64" \
                cargo test --workspace --test bundle -- --test-threads 1 ||
                fail "the aarch64 bundle did not install, or its doctor refused the set"
            ;;
        *) fail "unknown step '$step' (build, test, up, bundle)" ;;
    esac
    say "$step: done in $(($(date +%s) - t0)) s"
done
