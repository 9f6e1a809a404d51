#!/usr/bin/env bash
# Builds the DM-MC02 firmware in release for thumbv7em-none-eabihf and prints its flash and
# RAM use. Installs the target and llvm-tools (for llvm-size) through rustup when missing.
# `.ci/run` runs it with --check (formatting and clippy -D warnings first); so can a user
# before flashing (README.md here).
set -euo pipefail
cd "$(dirname "$0")"
rustup target add thumbv7em-none-eabihf >/dev/null 2>&1 || true
rustup component add llvm-tools >/dev/null 2>&1 || true
start=$(date +%s)
if [[ "${1:-}" == "--check" ]]; then
    cargo fmt --check
    cargo clippy --release --locked -- -D warnings
fi
cargo build --release --locked
echo "firmware build: $(( $(date +%s) - start )) s"
target_dir="${CARGO_TARGET_DIR:-target}"
elf="$target_dir/thumbv7em-none-eabihf/release/dm-mc02"
size="$(rustc --print sysroot)/lib/rustlib/$(rustc -vV | sed -n 's/^host: //p')/bin/llvm-size"
if [[ -x "$size" ]]; then
    "$size" -A "$elf" | awk '
        $1 ~ /^\.(vector_table|text|rodata)$/ { flash += $2 }
        $1 == ".data" { flash += $2; ram += $2 }
        $1 ~ /^\.(bss|uninit)$/ { ram += $2 }
        { print }
        END { printf "dm-mc02: flash %d bytes of 1048576 (%.1f %%), static RAM %d bytes of 327680 AXI SRAM (%.1f %%)\n", flash, 100 * flash / 1048576, ram, 100 * ram / 327680 }'
else
    echo "llvm-size not found at $size: sizes not printed" >&2
    ls -l "$elf"
fi
