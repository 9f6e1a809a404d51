#!/usr/bin/env bash
# The same sensor → policy → control loop through this project's bus, bare iceoryx2, dora-rs and
# copper-rs, quiet and beside a CPU hog, in one run; prints the table (also in the results folder).
#
#   benches/peers/run.sh --seconds 60 [--impls ours,bare,dora,copper,copper-mp]
#
# Builds into $CARGO_TARGET_DIR (default ~/.cache/apf-peers/target, apart from the main build);
# the dora CLI comes from PyPI (the `dora-rs-cli` wheel, into a venv in benches/peers/.tools),
# or, where pip cannot reach it, from crates.io (`cargo install dora-cli`, built in
# $DORA_CLI_TARGET, default ~/.cache/apf-peers/cli-target). A peer that does not build gets a row
# saying what failed.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
seconds=60
impls=ours,bare,dora,copper,copper-mp
while [ $# -gt 0 ]; do
    case "$1" in
        --seconds) seconds=$2; shift 2 ;;
        --impls) impls=$2; shift 2 ;;
        *) echo "usage: $0 [--seconds N] [--impls ours,bare,dora,copper,copper-mp]" >&2; exit 2 ;;
    esac
done
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$HOME/.cache/apf-peers/target}
bin=$CARGO_TARGET_DIR/release
out=${PEERS_RESULTS:-$here/results/$(date -u +%Y%m%dT%H%M%SZ)}
mkdir -p "$out" "$bin"
rm -f "$bin"/*.unavailable

cargo build --release --manifest-path "$here/Cargo.toml" -p peers-harness -p peers-bare -p peers-ours

# A peer that fails to build: its row says why (the last lines of the build's errors).
try_build() {
    local name=$1; shift
    if ! "$@" > "$out/build-$name.log" 2>&1; then
        { echo "build failed: $*:"; grep -E '^error' "$out/build-$name.log" | head -3; } \
            | tr '\n' ' ' > "$bin/$name.unavailable"
        echo "peers: $name did not build (see $out/build-$name.log)" >&2
    fi
}
case ",$impls," in *,dora,*)
    try_build dora cargo build --release --manifest-path "$here/Cargo.toml" -p peers-dora
    if [ ! -x "$here/.tools/bin/dora" ]; then
        # dora publishes its CLI built, as the PyPI wheel `dora-rs-cli` (seconds to install,
        # where building it from crates.io took hours on this machine): into a venv of its own.
        if python3 -m venv "$here/.tools/venv" > "$out/build-dora-cli.log" 2>&1 \
            && "$here/.tools/venv/bin/pip" install --quiet dora-rs-cli==1.1.0 >> "$out/build-dora-cli.log" 2>&1; then
            mkdir -p "$here/.tools/bin" && ln -sf "$here/.tools/venv/bin/dora" "$here/.tools/bin/dora"
        else
            # From source otherwise. Its own target folder: the CLI's ~700 crates never share a
            # lock with the loop's build, and a build cut short resumes where it stopped.
            try_build dora env CARGO_TARGET_DIR="${DORA_CLI_TARGET:-$HOME/.cache/apf-peers/cli-target}" \
                cargo install dora-cli --version 1.1.0 --locked --root "$here/.tools"
        fi
    fi
    [ -x "$here/.tools/bin/dora" ] && ln -sf "$here/.tools/bin/dora" "$bin/dora"
esac
case ",$impls," in *,copper,*)
    try_build copper cargo build --release --manifest-path "$here/Cargo.toml" -p peers-copper
esac
case ",$impls," in *,copper-mp,*)
    # Copper split into two processes over its iceoryx2 bridge (its own iceoryx2, 0.9).
    try_build copper-mp cargo build --release --manifest-path "$here/Cargo.toml" -p peers-copper-mp
esac

for load in quiet hog; do
    "$bin/peers" run --seconds "$seconds" --load "$load" --out "$out" --bin "$bin" --impls "$impls"
done
"$bin/peers" table "$out" | tee "$out/table.md"
echo "peers: results in $out" >&2
