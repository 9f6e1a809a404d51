#!/bin/sh
# Installs the Agile-PF bundle @NAME@ (made by `apf bundle`) for @ARCH@ Linux:
#   prefix/   -> @PREFIX@ (the previous install, if any, is kept as @PREFIX@.previous)
#   systemd/  -> /etc/systemd/system, then `systemctl daemon-reload`
# It checks every file against SHA256SUMS first and installs nothing if one differs, refuses
# to replace a set that is running (stop it first: control damps the motors), and never
# starts the set or enables it at boot: that, and standing the robot up (`apf enable`), is
# the operator's decision.
#
# Usage: sudo ./install.sh [--root DIR]
#   --root DIR  install under DIR instead of / (an SD-card image, a test): files go to
#               DIR@PREFIX@ and DIR/etc/systemd/system, paths inside them stay @PREFIX@;
#               no root, architecture or systemd checks
set -eu

prefix='@PREFIX@'
arch='@ARCH@'
user='@USER@'
root=''
say() { echo "install.sh: $*" >&2; }
fail() {
    echo "install.sh: error: $*" >&2
    exit 1
}

while [ $# -gt 0 ]; do
    case "$1" in
        --root)
            [ $# -ge 2 ] || fail "--root needs a folder"
            root="$2"
            shift 2
            ;;
        --root=*)
            root="${1#--root=}"
            shift
            ;;
        -h | --help)
            sed -n '2,15p' "$0"
            exit 0
            ;;
        *) fail "unknown option '$1' (see --help)" ;;
    esac
done
if [ -n "$root" ]; then
    mkdir -p "$root"
    root="$(cd "$root" && pwd)"
    [ "$root" != / ] || root=''
fi

cd "$(dirname "$0")"
sha256sum --check --quiet --strict SHA256SUMS ||
    fail "the bundle's files do not match SHA256SUMS (a damaged or altered copy): nothing installed"

if [ -z "$root" ]; then
    [ "$(id -u)" = 0 ] || fail "run it as root (sudo $0), or stage into a folder with --root DIR"
    [ "$(uname -m)" = "$arch" ] ||
        fail "this bundle is for $arch, this machine is $(uname -m) (stage it with --root DIR)"
    if [ -n "$user" ] && ! id -u "$user" >/dev/null 2>&1; then
        fail "the units run as '$user', who does not exist here: sudo useradd --system --no-create-home --groups @GROUPS@ $user"
    fi
    if command -v systemctl >/dev/null 2>&1 && systemctl is-active --quiet apf.target; then
        fail "apf.target is running: stop it first (sudo systemctl stop apf.target; control damps the motors)"
    fi
fi

dest="$root$prefix"
units="$root/etc/systemd/system"
mkdir -p "$(dirname "$dest")" "$units"
rm -rf "$dest.new"
cp -R prefix "$dest.new"
# Nobody but root may change what root's units run.
chmod -R go-w "$dest.new"
[ -n "$root" ] || chown -R root:root "$dest.new"
if [ -e "$dest" ]; then
    rm -rf "$dest.previous"
    mv "$dest" "$dest.previous"
    say "the previous install is kept in $dest.previous"
fi
mv "$dest.new" "$dest"
for unit in systemd/*; do
    cp "$unit" "$units/"
    chmod 0644 "$units/$(basename "$unit")"
done
say "installed $dest and $(ls systemd | wc -l) units in $units"

if [ -z "$root" ] && command -v systemctl >/dev/null 2>&1; then
    systemctl daemon-reload
fi
say "next: $prefix/bin/apf doctor --manifest $prefix/@MANIFEST@"
say "then: sudo systemctl start apf.target (and 'enable' it to start at boot); the robot stays passive until the operator's apf enable"
