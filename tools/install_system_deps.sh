#!/bin/sh
# Install the Debian packages the real-vcan0 test needs when this machine's
# kernel has no SocketCAN: it then boots a Debian kernel (which has vcan as a
# module) under QEMU with virtme-ng (tools/vm.py, tests/test_vcan_vm.py).
#
#   qemu-system-x86   qemu-system-x86_64 (runs under TCG: no KVM needed)
#   linux-image-amd64 a kernel with /lib/modules/<ver>/.../vcan.ko
#   busybox-static    vng builds an initramfs with a static busybox (the Debian
#                     kernel has 9p/virtio as modules); without it:
#                     "virtme-run: initramfs is needed, and no busybox was found"
#   kmod, iproute2    modprobe and ip, used in the guest (the host's, shared)
#   can-utils         candump, for traces
# virtme-ng itself comes from PyPI: pip install -e '.[test]'.
#
# Idempotent: checks what is there first and does nothing (quickly) when all
# is present. Exits 0 with a message, installing nothing, when not root or
# without apt-get (the vcan test then skips, saying why).
# Usage: sudo tools/install_system_deps.sh [--check]   (--check: report only)
set -u

say() { echo "install_system_deps: $*"; }

check_only=0
[ "${1:-}" = "--check" ] && check_only=1

case "$(uname -m)" in
    x86_64|amd64) ;;
    *) say "the vcan0 VM is set up for x86_64 hosts (this is $(uname -m)); nothing to do"; exit 0 ;;
esac

have() { command -v "$1" >/dev/null 2>&1 || [ -x "/usr/sbin/$1" ] || [ -x "/sbin/$1" ]; }

kernel_with_vcan() {
    for img in /boot/vmlinuz-*; do
        [ -e "$img" ] || continue
        ver=${img#/boot/vmlinuz-}
        for ko in /lib/modules/"$ver"/kernel/drivers/net/can/vcan.ko*; do
            [ -e "$ko" ] && { echo "$img"; return 0; }
        done
    done
    return 1
}

static_busybox() {
    for bb in $(command -v busybox-static busybox.static busybox 2>/dev/null) /bin/busybox; do
        [ -x "$bb" ] || continue
        if ldd "$bb" 2>&1 | grep -q "not a dynamic executable"; then echo "$bb"; return 0; fi
    done
    return 1
}

# -- what is missing ---------------------------------------------------------
. /etc/os-release 2>/dev/null || ID=unknown
if [ "${ID:-}" = ubuntu ]; then kernel_pkg=linux-image-generic; else kernel_pkg=linux-image-amd64; fi

missing=""
have qemu-system-x86_64 || missing="$missing qemu-system-x86"
kernel_with_vcan >/dev/null || missing="$missing $kernel_pkg"
static_busybox >/dev/null || missing="$missing busybox-static"
have modprobe || missing="$missing kmod"
have ip || missing="$missing iproute2"
have candump || missing="$missing can-utils"

vng_note=""
if ! command -v vng >/dev/null 2>&1; then
    vng_note=" (vng not found: pip install -e '.[test]' installs virtme-ng)"
fi

if [ -z "$missing" ]; then
    say "all present: qemu-system-x86_64, kernel $(kernel_with_vcan), busybox $(static_busybox), modprobe, ip, candump; nothing to do$vng_note"
    exit 0
fi
say "missing Debian packages:$missing"
if [ "$check_only" = 1 ]; then
    say "--check: not installing$vng_note"
    exit 0
fi
if [ "$(id -u)" != 0 ]; then
    say "not root: not installing; run: sudo $0   (until then the vcan0 VM test skips)$vng_note"
    exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
    say "no apt-get on this machine: install the equivalents of:$missing by hand (until then the vcan0 VM test skips)$vng_note"
    exit 0
fi

# -- install -----------------------------------------------------------------
export DEBIAN_FRONTEND=noninteractive
# vng builds its own initramfs: skip the kernel package's (saves ~30 s).
export INITRD=No
say "apt-get update"
apt-get update -qq || { say "apt-get update failed"; exit 1; }
say "apt-get install --no-install-recommends$missing"
# shellcheck disable=SC2086
apt-get install -y -qq --no-install-recommends $missing || { say "apt-get install failed"; exit 1; }

still=""
have qemu-system-x86_64 || still="$still qemu-system-x86_64"
kernel_with_vcan >/dev/null || still="$still kernel-with-vcan"
static_busybox >/dev/null || still="$still static-busybox"
have candump || still="$still candump"
if [ -n "$still" ]; then
    say "installed, but still missing:$still"
    exit 1
fi
say "done: kernel $(kernel_with_vcan), busybox $(static_busybox)$vng_note"
exit 0
