#!/usr/bin/env bash
# Instructions per Agile-PF policy step of the mlp engine on aarch64, counted under
# qemu-aarch64, where time means nothing but the instruction count holds. qemu translates one
# guest instruction per block (-one-insn-per-tb) and logs every block it executes (-d exec,
# nochain: no chaining, so every execution is logged); runs of the mlp_steps example with two
# step counts differ only by the extra steps, so (count(N2) - count(N1)) / (N2 - N1) is one
# step, loading and start-up cancelled out.
#
# Usage: tools/scripts/count_insns.sh [KERNEL...]   (default: neon portable)
# Needs tools/scripts/cross.sh done; builds the example for aarch64 in release.
set -euo pipefail

repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$repo"
target=aarch64-unknown-linux-gnu
kernels=("$@")
((${#kernels[@]})) || kernels=(neon portable)
n1=2
n2=7

eval "$(tools/scripts/cross.sh --env)"
cargo build --quiet --release -p inference --example mlp_steps --target "$target"
bin="${CARGO_TARGET_DIR:-$repo/target}/$target/release/examples/mlp_steps"

count() {
    qemu-aarch64 -one-insn-per-tb -d nochain,exec -D /dev/stderr "$bin" "$1" "$2" 2>&1 >/dev/null |
        grep -c '^Trace'
}

for k in "${kernels[@]}"; do
    c1=$(count "$k" "$n1")
    c2=$(count "$k" "$n2")
    echo "$k: $(((c2 - c1) / (n2 - n1))) instructions per policy step (encoder + actor; $n1 steps: $c1, $n2 steps: $c2 in all)"
done
