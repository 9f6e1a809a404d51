#!/usr/bin/env bash
# Fails when the repository root tracks anything outside the layout the README describes
# (a shell redirect's leftovers like `{` or `1,` were once committed there).
set -euo pipefail
cd "$(dirname "$0")/.."
allowed=(.cargo .ci .gitignore ARCHITECTURE.md Cargo.lock Cargo.toml LICENSE README.md benches rt services shm_types tests tools)
stray=()
while IFS= read -r name; do
    ok=0
    for a in "${allowed[@]}"; do
        [[ "$name" == "$a" ]] && ok=1 && break
    done
    (( ok )) || stray+=("$name")
done < <(git ls-files | cut -d/ -f1 | sort -u)
if (( ${#stray[@]} )); then
    printf 'stray entries at the repository root (not in .ci/check_root.sh allow-list):\n' >&2
    printf '  %q\n' "${stray[@]}" >&2
    exit 1
fi
echo "root: ${#allowed[@]} allowed entries, nothing stray"
