#!/usr/bin/env bash
# The aarch64 (RDKX5) checks, run on this x86 machine under qemu-aarch64:
#   build  `apf` for aarch64-unknown-linux-gnu in the robot profile (release without debug
#          info; no MuJoCo: --no-default-features; the telemetry bridge: --features
#          apf/bridge), what the robot runs, and in the same
#          cargo invocation the aarch64 test binaries,
#   test   the unit and integration tests of shm_types, rt, devices, inference (the reference
#          outputs of every engine in the robot's build: ONNX Runtime and the built-in one, its
#          NEON kernel included; tract is a feature the robot's apf leaves out), control and
#          bridge, gap's unit and CLI tests and apf's unit tests, under qemu,
#   up     `apf up --duration 20` on the built-in simulator set with every process of the robot
#          an aarch64 binary (the simulator, the robot's hardware, native): it must reach the
#          policy state, stop in order with control damping, and leave an MCAP log that the
#          native `apf log check` accepts,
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
apf_a64="$target_dir/$target/robot/apf"
tests_json="$target_dir/$target/robot/cross-check-tests.json"
tests_list="$target_dir/$target/robot/cross-check-tests.txt"

for step in "${steps[@]}"; do
    t0=$(date +%s)
    case "$step" in
        build)
            # One cargo invocation builds the robot's apf (the robot profile: release without
            # debug info) and the aarch64 test binaries of shm_types, rt, inference, control,
            # gap and apf's own unit tests, so every dependency is compiled once: a separate
            # `cargo build` of apf resolves other features (no dev-dependencies) and compiled
            # nearly everything a second time. The test binaries' list is kept for `test`.
            say "robot-profile build of apf and the aarch64 test binaries for $target"
            mkdir -p "$(dirname "$tests_json")"
            # The telemetry bridge (Zenoh, Foxglove) is in the robot's apf: it runs on the robot.
            cargo test --no-run --profile robot --target "$target" --no-default-features \
                --features apf/bridge \
                -p shm_types -p rt -p inference -p control -p gap -p bridge -p apf \
                --message-format=json-render-diagnostics >"$tests_json"
            python3 - "$tests_json" "$repo" "$tests_list" <<'PY'
import json, os, sys
messages, repo, out = sys.argv[1:4]
# Every test binary of these folders; of gap only its unit tests and the CLI's (its selftest,
# whole diagnoses of synthetic cases, takes over 10 minutes under emulation and runs natively
# in the workspace tests); of apf only the binary's unit tests (its integration tests run
# the set natively).
wanted = {"shm_types": None, "rt": None, "services/inference": None, "services/control": None,
          "services/bridge": None,
          "tools/gap": {("lib", "gap"), ("test", "cli")}, "tools/apf": {("bin", "apf")}}
rows = []
for line in open(messages):
    m = json.loads(line)
    if m.get("reason") != "compiler-artifact" or not m.get("profile", {}).get("test"):
        continue
    d = os.path.relpath(os.path.dirname(m["manifest_path"]), repo)
    if d not in wanted or not m.get("executable"):
        continue
    kind, name = m["target"]["kind"][0], m["target"]["name"]
    if wanted[d] is not None and (kind, name) not in wanted[d]:
        continue
    rows.append(f"{d}\t{kind}:{name}\t{m['executable']}")
if not rows:
    sys.exit("no test binaries in cargo's output")
open(out, "w").write("\n".join(sorted(rows)) + "\n")
print(f"cross-check.sh: {len(rows)} test binaries", file=sys.stderr)
PY
            # ELF header: class 64-bit, e_machine 0xB7 (AArch64).
            python3 -c 'import sys; h = open(sys.argv[1], "rb").read(20); sys.exit(not (h[:4] == b"\x7fELF" and h[4] == 2 and h[18:20] == b"\xb7\x00"))' "$apf_a64" ||
                fail "$apf_a64 is not an aarch64 executable"
            ;;
        test)
            [[ -s "$tests_list" ]] || fail "no $tests_list: run the build step first"
            say "tests of shm_types, rt, devices, inference, control, gap and apf for $target (under qemu-aarch64)"
            failed=()
            while IFS=$'\t' read -r dir what exe; do
                say "$dir $what"
                # As cargo test runs them: from the package's folder (binfmt hands the aarch64
                # binary to qemu-aarch64).
                (cd "$repo/$dir" && "$exe") || failed+=("$dir $what")
            done <"$tests_list"
            # devices on its own: its tests turn on its test-support feature (the scripted
            # fakes), which the robot's binary must not have.
            cargo test --no-fail-fast --profile robot --target "$target" -p devices ||
                failed+=("services/hardware/devices")
            ((${#failed[@]} == 0)) || fail "aarch64 tests failed: ${failed[*]}"
            ;;
        up)
            [[ -x "$apf_a64" ]] || fail "no $apf_a64: run the build step first"
            work="$(mktemp -d)"
            trap 'rm -rf "$work"' EXIT
            say "apf up --duration 20 on the built-in simulator set: the robot's processes aarch64 (under qemu), the simulator native"
            # The native apf the workspace tests built (.ci/run runs them first); a build of
            # its own would resolve other features and rebuild half the dependencies.
            apf_native="$target_dir/debug/apf"
            if [[ ! -x "$apf_native" ]]; then
                cargo build --quiet -p apf
            fi
            # It links MuJoCo (a default feature): its library is where setup.sh put it.
            mujoco_lib="$repo/.venv/mujoco/lib"
            [[ -d "$mujoco_lib" ]] || fail "no $mujoco_lib for the native apf: run tools/scripts/setup.sh"
            # The simulator runs natively: it stands in for the robot's hardware (the IMU and
            # the lower board), which is not the computer's code and keeps its own time. Emulated
            # it could not hold its 1 kHz loop (28985 loop overruns in 30 s, busy at FIFO
            # 70 on core 0, so sensing and the logger there got the 5 % the kernel leaves to
            # normal tasks, the lower board first answered after 500 ms and control exited,
            # then board writes failed and control never left passive, three runs out of three
            # on a quiet host). It is on no bus, only its ptys, so nothing crosses architectures
            # but the serial protocols, which is what the robot does.
            # The set with inference moved beside control on core 1: emulated,
            # every process runs tens of times slower, and core 0 cannot hold the simulator,
            # sensing and inference at once (sensing starved behind the simulator's FIFO
            # priority, the IMU went stale for up to 0.2 s and control never left stand-up).
            # Control keeps its core's top priority. The robot profile is the simulator's with
            # its stale limits ten times longer (stale action 400 ms, joint state 200 ms, IMU
            # 500 ms, and the action-delay budget they are bounded by, 200 ms), and so is
            # sensing's; control's board writes may fail for 100 ticks in a row (0.2 s) before
            # it calls the link lost (once the emulated simulator fell 77 writes behind in one
            # stall): emulation stalls a process for up to 0.2 s, and what is checked here is
            # function, the watchdogs' timing being what only native runs (and the robot) can
            # judge. The policy config is the built-in one with that longer delay allowed (its
            # contract says it was trained with 0-20 ms). Judged nowhere: under emulation the
            # budgets fail by construction.
            python3 - "$repo" "$work" "$apf_native" "$mujoco_lib" <<'EOF'
import os, re, sys
repo, work, apf_native, mujoco_lib = sys.argv[1:5]
text = open(os.path.join(repo, "tools/apf/manifests/sim.toml")).read()


def swap(text, old, new):
    assert old in text, old
    return text.replace(old, new)


text = swap(text, 'command = "apf:sim"\nargs = ["--dev-dir"',
            f'command = "env"\nargs = ["LD_LIBRARY_PATH={mujoco_lib}", "{apf_native}", "service", "sim", "--dev-dir"')


sim_profile = os.path.join(repo, "rt/robots/agile_pf_sim.toml")
profile = os.path.join(work, "profile_emulated.toml")
stale = {}
for f in (os.path.join(repo, "rt/robots/agile_pf.toml"), sim_profile):
    section = None
    for line in open(f):
        m = re.match(r"^\[+([\w.]+)\]+", line)
        if m:
            section = m.group(1)
        m = re.match(r"^(\w+) = ([0-9.]+)", line)
        if m and section == "stale":
            stale[m.group(1)] = float(m.group(2))
assert set(stale) == {"action_ms", "joint_state_ms", "imu_ms"}, stale
with open(profile, "w") as out:
    out.write(f'base = "{sim_profile}"\n[robot]\nname = "agile_pf_emulated"\n')
    out.write("[budgets]\naction_delay_ms = 200.0\n[cpus]\ninference = 1\n[stale]\n")
    for k, v in stale.items():
        out.write(f"{k} = {10 * v}\n")
text = swap(text, "{repo}/rt/robots/agile_pf_sim.toml", profile)

control = os.path.join(work, "control_emulated.toml")
cfg = open(os.path.join(repo, "services/control/control.toml")).read()
assert "max_send_failures" not in cfg
open(control, "w").write(cfg + "max_send_failures = 100\n")
text = swap(text, "{repo}/services/control/control.toml", control)

policy_dir = os.path.join(repo, "services/inference/policies")
policy = os.path.join(work, "policy_emulated.toml")
cfg = open(os.path.join(policy_dir, "agile_pf.toml")).read()
cfg = re.sub(r'^file = "([^"/][^"]*)"', lambda m: f'file = "{os.path.join(policy_dir, m.group(1))}"', cfg, flags=re.M)
cfg += '\n[[allowed_difference]]\nkey = "action_delay_ms"\nreason = "emulation: the stale limits and the delay budget are ten times longer"\n'
open(policy, "w").write(cfg)
text = swap(text, "{repo}/services/inference/policies/agile_pf.toml", policy)

# Sensing's own IMU staleness limit (its heartbeat), likewise ten times its default.
text = swap(text, '"--imu", "{devices.imu}"', '"--imu", "{devices.imu}", "--stale-ms", "500"')
open(os.path.join(work, "sim_emulated.toml"), "w").write(text)
EOF
            # 20 s: emulated, start-up alone takes about 6 s and stand-up 2 s; a stall on a busy
            # host can damp the stand-up once (seen: joint state 232 ms old against 200 ms, 23 %
            # of the CPU taken by other work), and the set recovers through stand-up after the
            # hold time, which a 10 s run left no room for. Up to three runs: emulation stalls
            # a process even on a quiet host (seen: the IMU went stale in the stand-up, then
            # the board link was called lost and latched), and what is judged here is
            # function, not timing; a set that does not work fails all three.
            emulated_run() {
                rm -rf "$work/run" "$work/report.json"
                "$apf_a64" up "$work/sim_emulated.toml" --duration 20 --run-dir "$work/run" \
                    --report "$work/report.json" --bus "apf-a64-$$-$1" >"$work/up.txt" 2>&1 || true
                cat "$work/up.txt"
                mcap="$(ls "$work"/run/log/*.mcap 2>/dev/null | head -n 1 || true)"
                [[ -n "$mcap" ]] || fail "the emulated run left no MCAP log in $work/run/log"
                say "native apf log check $mcap"
                LD_LIBRARY_PATH="$mujoco_lib" "$apf_native" log check "$mcap" ||
                    fail "the native apf log check refused the aarch64 set's log"
                python3 - "$work/report.json" <<'EOF'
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
            }
            status=1
            for attempt in 1 2 3; do
                status=0
                emulated_run "$attempt" || status=$?
                ((status == 0)) && break
                # Keep the failed run's logs and report (the work folder goes at exit).
                kept="$target_dir/tmp/cross-check-emulated-$attempt"
                rm -rf "$kept" && mkdir -p "$target_dir/tmp" &&
                    cp -r "$work/run" "$kept" && cp "$work/up.txt" "$kept/" || true
                say "the emulated run (attempt $attempt of 3) did not do what the set does; its logs: $kept"
            done
            ((status == 0)) || fail "the emulated run did not do what the set does, three times"
            ;;
        bundle)
            [[ -x "$apf_a64" ]] || fail "no $apf_a64: run the build step first"
            say "apf bundle for $target: unpack, install.sh into a temporary root, the bundled doctor under qemu"
            # The native test binary the workspace tests built (--workspace --all-features: the same feature
            # resolution, so nothing is rebuilt), the bundle made for aarch64. The aarch64
            # ORT_DYLIB_PATH of cross.sh --env is not for native processes.
            env -u ORT_DYLIB_PATH APF_BUNDLE_TARGET="$target" APF_BUNDLE_APF="$apf_a64" \
                cargo test --workspace --all-features --test bundle -- --test-threads 1 ||
                fail "the aarch64 bundle did not install, or its doctor refused the set"
            ;;
        *) fail "unknown step '$step' (build, test, up, bundle)" ;;
    esac
    say "$step: done in $(($(date +%s) - t0)) s"
done
