#!/usr/bin/env bash
# Sets up the aarch64 build for the robot's computer (RDKX5: 8 x Cortex-A55), idempotently:
#   - the Rust target aarch64-unknown-linux-gnu (rustup; the target's standard library),
#   - Debian's gcc-aarch64-linux-gnu and libc6-dev-arm64-cross (the linker, the C library to
#     link against, and the C compiler zstd's build script uses),
#     qemu-user (qemu-aarch64 runs aarch64 Linux binaries, tests included, on this machine) and
#     libstdc++6-arm64-cross (the C++ runtime ONNX Runtime's library needs),
#   - ONNX Runtime for aarch64: libonnxruntime.so out of PyPI's manylinux aarch64 wheel (the
#     library only; the wheel's Python version does not matter), into
#     <repo>/.venv-aarch64/onnxruntime/.
# The linker and the qemu runner are set in .cargo/config.toml under
# [target.aarch64-unknown-linux-gnu], which a native build never reads.
#
# Then, from the repository:
#   cargo build --profile robot -p apf --no-default-features --target aarch64-unknown-linux-gnu
#   eval "$(tools/scripts/cross.sh --env)"   # ORT_DYLIB_PATH for the aarch64 tests
#   cargo test --target aarch64-unknown-linux-gnu -p shm_types -p rt ...   # under qemu-aarch64
#
# Usage: tools/scripts/cross.sh [--env] [--binfmt]
#   --env     print the environment the aarch64 tests and runs need (after setting up), for eval
#   --binfmt  also register qemu-aarch64 with the kernel (binfmt_misc, root) so that aarch64
#             binaries run when exec'd, as `apf up` does with its children
# Fails, naming what is missing, when the target, the cross compiler or qemu cannot be installed.
set -euo pipefail

repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
target=aarch64-unknown-linux-gnu
ort_dir="$repo/.venv-aarch64/onnxruntime"
python="${PYTHON:-python3}"
print_env=0
binfmt=0

for arg in "$@"; do
    case "$arg" in
        --env) print_env=1 ;;
        --binfmt) binfmt=1 ;;
        -h | --help)
            sed -n '2,23p' "${BASH_SOURCE[0]}"
            exit 0
            ;;
        *)
            echo "cross.sh: unknown argument '$arg' (try --help)" >&2
            exit 2
            ;;
    esac
done

# Progress goes to stderr: with --env, stdout is only the environment.
say() { echo "cross.sh: $*" >&2; }
fail() {
    echo "cross.sh: error: $*" >&2
    exit 1
}

if ! rustup target list --installed 2>/dev/null | grep -qx "$target"; then
    say "installing the Rust target $target"
    rustup target add "$target" >&2 || fail "rustup target add $target failed"
fi

missing=()
command -v aarch64-linux-gnu-gcc >/dev/null 2>&1 || missing+=(gcc-aarch64-linux-gnu)
command -v qemu-aarch64 >/dev/null 2>&1 || missing+=(qemu-user)
# The C library's start files and link libraries (a recommendation of gcc-aarch64-linux-gnu,
# which --no-install-recommends leaves out).
[[ -e /usr/aarch64-linux-gnu/lib/crti.o ]] || missing+=(libc6-dev-arm64-cross)
# ONNX Runtime's library needs the aarch64 C++ runtime when qemu loads it.
[[ -e /usr/aarch64-linux-gnu/lib/libstdc++.so.6 ]] || missing+=(libstdc++6-arm64-cross)
if ((${#missing[@]})); then
    say "installing ${missing[*]}"
    if [[ "$(id -u)" == "0" ]] && command -v apt-get >/dev/null 2>&1; then
        export DEBIAN_FRONTEND=noninteractive
        apt_log="$(mktemp)"
        { apt-get install -y -qq --no-install-recommends "${missing[@]}" ||
            { apt-get update -qq && apt-get install -y -qq --no-install-recommends "${missing[@]}"; }; } >"$apt_log" 2>&1 ||
            { cat "$apt_log" >&2; fail "apt-get install ${missing[*]} failed"; }
        rm -f "$apt_log"
    else
        fail "${missing[*]} missing and not root with apt-get: install them (Debian/Ubuntu: apt-get install ${missing[*]})"
    fi
fi
# qemu before 8 passes the host's /proc/cpuinfo through to the aarch64 program; ONNX Runtime's
# CPU detection (pytorch/cpuinfo) then finds no ARM core and crashes (SIGSEGV at load). qemu 8+
# emulates the file. Debian 12 (bookworm) ships 7.2, its backports 10.
qemu_major() { qemu-aarch64 --version 2>/dev/null | sed -n 's/^qemu-aarch64 version \([0-9]*\).*/\1/p'; }
if command -v qemu-aarch64 >/dev/null 2>&1 && (("$(qemu_major)" < 8)); then
    codename="$(. /etc/os-release 2>/dev/null && echo "${VERSION_CODENAME:-}")"
    if [[ "$codename" == "bookworm" && "$(id -u)" == "0" ]]; then
        say "qemu-aarch64 $(qemu_major) passes the host's /proc/cpuinfo through (ONNX Runtime crashes on it): installing qemu-user from bookworm-backports"
        src=/etc/apt/sources.list.d/apf-bookworm-backports.sources
        if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
            printf '%s\n' "Types: deb" "URIs: http://deb.debian.org/debian" "Suites: bookworm-backports" \
                "Components: main" "Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg" >"$src"
        fi
        apt_log="$(mktemp)"
        { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
            -t bookworm-backports qemu-user; } >"$apt_log" 2>&1 ||
            { cat "$apt_log" >&2; fail "installing qemu-user from bookworm-backports failed"; }
        rm -f "$apt_log"
    fi
    (("$(qemu_major)" >= 8)) ||
        fail "qemu-aarch64 $(qemu_major) is older than 8: ONNX Runtime crashes under it (install qemu-user 8 or newer)"
fi
command -v aarch64-linux-gnu-gcc >/dev/null 2>&1 || fail "aarch64-linux-gnu-gcc not found after installing gcc-aarch64-linux-gnu"
command -v qemu-aarch64 >/dev/null 2>&1 || fail "qemu-aarch64 not found after installing qemu-user"
[[ -e /usr/aarch64-linux-gnu/lib/ld-linux-aarch64.so.1 ]] ||
    fail "/usr/aarch64-linux-gnu/lib/ld-linux-aarch64.so.1 missing (package libc6-arm64-cross): qemu-aarch64 cannot load the binaries"

# ONNX Runtime >= 1.31 (ort is built with api-31), the aarch64 manylinux wheel from PyPI.
ort_lib() { ls "$ort_dir"/libonnxruntime.so.1.* 2>/dev/null | sort -V | tail -n 1 || true; }
if [[ -z "$(ort_lib)" ]]; then
    say "fetching ONNX Runtime for aarch64 (PyPI manylinux aarch64 wheel)"
    tmp="$(mktemp -d)"
    trap 'rm -rf "$tmp"' EXIT
    "$python" -m pip download --quiet --disable-pip-version-check --no-deps \
        --platform manylinux_2_28_aarch64 --platform manylinux_2_27_aarch64 \
        --platform manylinux2014_aarch64 --only-binary=:all: \
        --dest "$tmp" "onnxruntime>=1.31" >&2 ||
        fail "pip download of the aarch64 onnxruntime wheel failed"
    wheel="$(ls "$tmp"/onnxruntime-*.whl | head -n 1)"
    mkdir -p "$ort_dir"
    "$python" - "$wheel" "$ort_dir" <<'EOF' || fail "unpacking libonnxruntime.so from the wheel failed"
import os, sys, zipfile
wheel, out = sys.argv[1], sys.argv[2]
with zipfile.ZipFile(wheel) as z:
    libs = [n for n in z.namelist() if "/capi/libonnxruntime.so" in n]
    if not libs:
        sys.exit(f"no onnxruntime/capi/libonnxruntime.so* in {wheel}")
    for n in libs:
        dest = os.path.join(out, os.path.basename(n))
        with z.open(n) as src, open(dest, "wb") as dst:
            dst.write(src.read())
        print(f"cross.sh: {os.path.basename(n)} -> {out}", file=sys.stderr)
    open(os.path.join(out, "WHEEL"), "w").write(os.path.basename(wheel) + "\n")
EOF
fi
lib="$(ort_lib)"
[[ -n "$lib" ]] || fail "no libonnxruntime.so.1.* in $ort_dir"

# With --binfmt: the kernel hands every aarch64 ELF it is asked to exec to qemu-aarch64, so an
# emulated `apf up` can start its aarch64 children (cargo's runner covers only the first
# process). Flag F: the kernel opens qemu now, so it works in any mount namespace later. The
# magic and mask are qemu's own (scripts/qemu-binfmt-conf.sh).
if ((binfmt)); then
    bm=/proc/sys/fs/binfmt_misc
    if [[ ! -e "$bm/qemu-aarch64" ]]; then
        [[ "$(id -u)" == "0" ]] || fail "--binfmt needs root (it registers qemu-aarch64 in $bm)"
        if [[ ! -e "$bm/register" ]]; then
            mount -t binfmt_misc binfmt_misc "$bm" || fail "cannot mount binfmt_misc on $bm"
        fi
        say "registering qemu-aarch64 for aarch64 binaries in $bm"
        printf '%s' ':qemu-aarch64:M::\x7fELF\x02\x01\x01\x00\x00\x00\x00\x00\x00\x00\x00\x00\x02\x00\xb7\x00:\xff\xff\xff\xff\xff\xff\xff\x00\xff\xff\xff\xff\xff\xff\xff\xff\xfe\xff\xff\xff:'"$(command -v qemu-aarch64)"':F' >"$bm/register" ||
            fail "registering qemu-aarch64 in $bm/register failed"
    fi
fi

if ((print_env)); then
    echo "export ORT_DYLIB_PATH='$lib'"
    echo "export QEMU_LD_PREFIX=/usr/aarch64-linux-gnu"
else
    say "ready: target $target, $(aarch64-linux-gnu-gcc -dumpversion | sed 's/^/gcc /'), $(qemu-aarch64 --version | head -n 1), ONNX Runtime $lib"
fi
