#!/bin/sh
# Installs the Agile-PF bundle @NAME@ (made by `apf bundle`) for @ARCH@ Linux:
#   prefix/   -> @PREFIX@ (the previous install, if any, is kept as @PREFIX@.previous)
#   systemd/  -> /etc/systemd/system, then `systemctl daemon-reload`
#   the set's user '@USER@' (a system account, no login) in its own group and in @GROUPS@
#   (the serial ports, the joystick); the group apf-operators, whose members may run
#   @PREFIX@/bin/apf as that user (sudo -u @USER@ @PREFIX@/bin/apf enable); udev rules that
#   name the IMU, the DM-MC02 board and the pad /dev/apf-imu, /dev/apf-board, /dev/apf-joystick
#   and let the set's user open them
# It checks every file against SHA256SUMS first and installs nothing if one differs, refuses
# to replace a set that is running (stop it first: control damps the motors), and never
# starts the set or enables it at boot: that, and standing the robot up (`apf enable`), is
# the operator's decision.
#
# Usage: sudo ./install.sh [--root DIR]
#   --root DIR  install under DIR instead of / (an SD-card image, a test): files go to
#               DIR@PREFIX@, DIR/etc/systemd/system, DIR/etc/udev/rules.d and
#               DIR/etc/sudoers.d, paths inside them stay @PREFIX@; the accounts go into
#               DIR/etc/passwd and DIR/etc/group when DIR has them (useradd --prefix), else
#               they are left to the install on the robot; no root, architecture or systemd
#               checks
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
            sed -n '2,22p' "$0"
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

# The set's user and its groups. The bus lives in that user's private folder (/run/apf), so
# only that user reaches it: operators on other accounts join apf-operators
# (sudo usermod -aG apf-operators NAME) and run the installed apf as the set's user.
operators='apf-operators'
device_groups='@GROUPS@'
accounts=''
if [ -z "$root" ] || { [ -f "$root/etc/passwd" ] && [ -f "$root/etc/group" ]; }; then
    accounts='yes'
fi
# useradd & co. on DIR's account files with --root DIR (no chroot: DIR needs no binaries).
on_root() {
    if [ -n "$root" ]; then "$@" --prefix "$root"; else "$@"; fi
}
if [ -n "$user" ] && [ -n "$accounts" ]; then
    for g in "$user" "$operators" $(echo "$device_groups" | tr ',' ' '); do
        if ! grep -q "^$g:" "$root/etc/group"; then
            on_root groupadd --system "$g"
            say "made the group $g"
        fi
    done
    if ! grep -q "^$user:" "$root/etc/passwd"; then
        on_root useradd --system --gid "$user" ${device_groups:+--groups "$device_groups"} \
            --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin "$user"
        say "made the user $user (groups: $user${device_groups:+,$device_groups})"
    elif [ -n "$device_groups" ]; then
        on_root usermod --append --groups "$device_groups" "$user"
    fi
elif [ -n "$user" ]; then
    say "no $root/etc/passwd: the user $user and its groups are left to the install on the robot"
fi
if [ -n "$user" ]; then
    mkdir -p "$root/etc/sudoers.d"
    rule="$root/etc/sudoers.d/apf-operators"
    cat >"$rule.new" <<RULE
# Installed by the Agile-PF bundle @NAME@: members of $operators run the set's commands as
# the set's user, whose private folder holds the bus, and may tell it where the set is:
# APF_RUNTIME_DIR=/run/apf APF_RUN_DIR=/run/apf/run sudo -u $user $prefix/bin/apf enable
Defaults!$prefix/bin/apf env_keep += "APF_RUNTIME_DIR APF_RUN_DIR APF_BUS"
%$operators ALL=($user) NOPASSWD: $prefix/bin/apf
RULE
    chmod 0440 "$rule.new"
    if command -v visudo >/dev/null 2>&1 && ! visudo -c -q -f "$rule.new"; then
        rm -f "$rule.new"
        fail "the sudoers rule for $operators does not parse (left out)"
    fi
    mv "$rule.new" "$rule"
fi

# Stable names for the robot's USB devices, read-write for the set's user's group.
tty_group="${user:-dialout}"
pad_group="${user:-input}"
mkdir -p "$root/etc/udev/rules.d"
cat >"$root/etc/udev/rules.d/60-apf.rules" <<RULES
# Installed by the Agile-PF bundle @NAME@: stable names for the robot's USB devices, read-write
# for the group of the set's user. Point the robot profile's [devices] at them
# (imu = "/dev/apf-imu", board = "/dev/apf-board", joystick = "/dev/apf-joystick").
# Check a device's ids with: udevadm info -a -n /dev/ttyUSB0 | grep -E 'idVendor|idProduct|serial'
# (adding its ATTRS{serial}=="..." makes a rule match that one device only).

# HI14M0 IMU. ASSUMPTION, not checked on a unit: its USB serial adapter is a Silicon Labs
# CP210x (10c4:ea60), the bridge HiPNUC's drivers and tools are for; some HiPNUC modules have
# a WCH CH340/CH341 (1a86:7523) instead: change the ids if yours has.
SUBSYSTEM=="tty", ATTRS{idVendor}=="10c4", ATTRS{idProduct}=="ea60", SYMLINK+="apf-imu", GROUP="$tty_group", MODE="0660"

# DM-MC02 lower board with this repository's firmware (services/hardware/lower_board/firmware): USB CDC
# ACM 1209:0001, product "DM-MC02 apf lower board", the firmware's own descriptor.
SUBSYSTEM=="tty", ATTRS{idVendor}=="1209", ATTRS{idProduct}=="0001", ATTRS{product}=="DM-MC02 apf lower board", SYMLINK+="apf-board", GROUP="$tty_group", MODE="0660"
# ASSUMPTION: a board on firmware that enumerates as STM32's default virtual COM port
# (0483:5740). Many STM32 gadgets share those ids, so it is left off: remove the '#' to use it.
#SUBSYSTEM=="tty", ATTRS{idVendor}=="0483", ATTRS{idProduct}=="5740", SYMLINK+="apf-board", GROUP="$tty_group", MODE="0660"

# The operator's pad. ASSUMPTION: one joystick is plugged in (any kind); with more, add the
# ATTRS{idVendor}/ATTRS{idProduct} of yours.
SUBSYSTEM=="input", KERNEL=="js[0-9]*", SYMLINK+="apf-joystick", GROUP="$pad_group", MODE="0660"
RULES
chmod 0644 "$root/etc/udev/rules.d/60-apf.rules"
say "installed $root/etc/udev/rules.d/60-apf.rules (/dev/apf-imu, /dev/apf-board, /dev/apf-joystick)"
if [ -z "$root" ] && command -v udevadm >/dev/null 2>&1; then
    udevadm control --reload && udevadm trigger --subsystem-match=tty --subsystem-match=input ||
        say "udevadm could not reload the rules: they apply from the next boot or replug"
fi

if [ -z "$root" ] && command -v systemctl >/dev/null 2>&1; then
    systemctl daemon-reload
fi
say "next: $prefix/bin/apf doctor --manifest $prefix/@MANIFEST@"
say "then: sudo systemctl start apf.target (and 'enable' it to start at boot); the robot stays passive until the operator's apf enable"
