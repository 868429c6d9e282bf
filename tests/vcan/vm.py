#!/usr/bin/env python3
"""Run a command where a SocketCAN ``vcan0`` interface exists.

Usage: tests/vcan/run_in_vm.sh [--] COMMAND ARGS...

If the host kernel can provide ``vcan0`` the command runs directly on the host.
Otherwise a Debian kernel that has vcan is booted under QEMU with a busybox
initramfs; the guest mounts the host's ``/`` over 9p, chroots into it, creates
``vcan0`` and runs COMMAND in the same working directory.  The command's output
is copied to our stdout and its exit status becomes ours.

Standard library only (it runs before any virtualenv exists).  See README.md
beside this file for the knobs (SDHL_VM_*) and for debugging.
"""

from __future__ import annotations

import errno
import fcntl
import gzip
import hashlib
import io
import lzma
import os
import re
import secrets
import select
import shlex
import shutil
import signal
import socket
import stat
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PROG = "run_in_vm"
HERE = Path(__file__).resolve().parent
CHECKOUT = HERE.parents[1]
CACHE = Path(os.environ.get("SDHL_VM_CACHE") or CHECKOUT / ".cache" / "vcan-vm")

# Load order from shared/DESIGN.md; dependencies found in the modules' own
# .modinfo are inserted in front of their users automatically.
MODULES = [
    "virtio",
    "virtio_ring",
    "virtio_pci_legacy_dev",
    "virtio_pci_modern_dev",
    "virtio_pci",
    "netfs",
    "fscache",
    "9pnet",
    "9pnet_virtio",
    "9p",
    "can",
    "can-raw",
    "can-dev",
    "vcan",
]
REQUIRED = {"can", "can_raw", "vcan"}  # fail loudly if these are neither built in nor loadable
BOOT_REQUIRED = {"virtio_pci", "9pnet_virtio", "9p"}  # without these the host root cannot be mounted
PASS_ENV = {
    "CI",
    "PYTHONPATH",
    "PYTHONHASHSEED",
    "PYTHONDONTWRITEBYTECODE",
    "PYTHONWARNINGS",
    "PYTHONUNBUFFERED",
    "PYTEST_ADDOPTS",
    "LANG",
    "LC_ALL",
    "LC_CTYPE",
    "TZ",
    "USER",
    "LOGNAME",
    "VIRTUAL_ENV",
    "COLUMNS",
    "NO_COLOR",
    "FORCE_COLOR",
}
PASS_ENV_PREFIXES = ("SDHL_",)
EXIT_INFRA = 125  # the VM could not run the command
EXIT_TIMEOUT = 124  # like timeout(1)

DEBUG = os.environ.get("SDHL_VM_DEBUG", "") not in ("", "0")


class VMError(Exception):
    pass


def log(msg: str) -> None:
    print(f"{PROG}: {msg}", file=sys.stderr, flush=True)


def dlog(msg: str) -> None:
    if DEBUG:
        log(msg)


def env_float(name: str, default: float) -> float:
    raw = os.environ.get(name, "")
    try:
        return float(raw) if raw else default
    except ValueError:
        raise VMError(f"{name}={raw!r} is not a number") from None


# --------------------------------------------------------------------------------------------- host vcan


def host_vcan_ready() -> bool:
    """True if vcan0 is (made) available on the host itself."""
    if os.environ.get("SDHL_VM_FORCE", "") not in ("", "0"):
        return False
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (OSError, AttributeError) as exc:
        dlog(f"host has no AF_CAN ({exc}); using the VM")
        return False
    ip = shutil.which("ip") or "/sbin/ip"
    if not Path("/sys/class/net/vcan0").exists():
        r = subprocess.run([ip, "link", "add", "dev", "vcan0", "type", "vcan"], capture_output=True, text=True)
        if r.returncode != 0:
            dlog(f"`ip link add dev vcan0 type vcan` failed: {r.stderr.strip()}; using the VM")
            return False
    if not iface_up("vcan0"):
        subprocess.run([ip, "link", "set", "dev", "vcan0", "up"], capture_output=True)
    if not iface_up("vcan0"):
        log("vcan0 exists on the host but is down and could not be brought up (need root: ip link set vcan0 up)")
        return False
    return True


def iface_up(name: str) -> bool:
    try:
        return bool(int(Path(f"/sys/class/net/{name}/flags").read_text(), 16) & 1)
    except (OSError, ValueError):
        return False


# ------------------------------------------------------------------------------------------ debian bits


def is_root() -> bool:
    return os.geteuid() == 0


def apt(args: list[str], **kw) -> subprocess.CompletedProcess:
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    dlog("$ " + shlex.join(args))
    return subprocess.run(args, env=env, capture_output=True, text=True, **kw)


_apt_updated = False


def apt_update() -> None:
    global _apt_updated
    if _apt_updated or not is_root():
        return
    log("apt-get update ...")
    r = apt(["apt-get", "update", "-qq"])
    if r.returncode != 0:
        raise VMError(f"apt-get update failed: {r.stderr.strip()[-500:]}")
    _apt_updated = True


def static_elf(path: str) -> bool:
    """True for an ELF executable without a program interpreter (statically linked)."""
    try:
        with open(path, "rb") as f:
            hdr = f.read(64)
            if hdr[:4] != b"\x7fELF" or hdr[4] != 2:
                return False
            (phoff,) = struct.unpack_from("<Q", hdr, 0x20)
            phentsize, phnum = struct.unpack_from("<HH", hdr, 0x36)
            f.seek(phoff)
            ph = f.read(phentsize * phnum)
        return all(struct.unpack_from("<I", ph, i * phentsize)[0] != 3 for i in range(phnum))  # PT_INTERP
    except OSError:
        return False


def find_busybox() -> str | None:
    for cand in ("/bin/busybox", "/usr/bin/busybox", shutil.which("busybox")):
        if cand and static_elf(cand):
            return cand
    return None


def ensure_host_tools() -> tuple[str, str]:
    """Return (qemu, busybox) paths, installing the Debian packages when missing and root."""

    def missing() -> list[str]:
        out = []
        if not shutil.which("qemu-system-x86_64"):
            out.append("qemu-system-x86")
        if not find_busybox():
            out.append("busybox-static")
        for tool in ("apt-get", "dpkg-deb"):
            if not shutil.which(tool):
                raise VMError(f"{tool} not found: the VM runner needs a Debian/Ubuntu host (apt) to fetch its kernel")
        return out

    need = missing()
    if need:
        if not is_root():
            raise VMError(f"missing tools; install them with: sudo apt-get install -y {' '.join(need)}")
        log(f"installing {' '.join(need)} ...")
        cmd = ["apt-get", "install", "-y", "-qq", "--no-install-recommends", *need]
        r = apt(cmd)
        if r.returncode != 0:  # a fresh machine may have empty package lists
            apt_update()
            r = apt(cmd)
        if r.returncode != 0:
            raise VMError(f"apt-get install {' '.join(need)} failed: {r.stderr.strip()[-500:]}")
        need = missing()
        if need:
            raise VMError(f"still missing after install: {' '.join(need)}")
    return shutil.which("qemu-system-x86_64"), find_busybox()


def version_key(name: str) -> list:
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name)]


def resolve_kernel_package() -> str:
    """Name of the current Debian linux-image-*-amd64-unsigned package."""
    for attempt in range(2):
        r = apt(["apt-cache", "depends", "linux-image-amd64"])
        m = re.search(r"Depends:\s*linux-image-(\S+?)-amd64\b", r.stdout)
        if m:
            pkg = f"linux-image-{m.group(1)}-amd64-unsigned"
            if apt(["apt-cache", "show", pkg]).returncode == 0:
                return pkg
        r = apt(["apt-cache", "search", "--names-only", r"^linux-image-[0-9.]+-[0-9]+-amd64-unsigned$"])
        names = sorted((line.split()[0] for line in r.stdout.splitlines() if line.strip()), key=version_key)
        if names:
            return names[-1]
        if attempt == 0 and is_root():
            apt_update()
        else:
            break
    raise VMError(
        "cannot find a linux-image-*-amd64-unsigned package in apt's lists"
        + ("" if is_root() else " (run apt-get update as root, or set SDHL_VM_KERNEL_PKG)")
    )


# ------------------------------------------------------------------------------------- kernel modules


def elf_section(data: bytes, wanted: str) -> bytes | None:
    if data[:4] != b"\x7fELF" or data[4] != 2:
        return None
    (shoff,) = struct.unpack_from("<Q", data, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", data, 0x3A)

    def sh(i):
        base = shoff + i * shentsize
        (name,) = struct.unpack_from("<I", data, base)
        offset, size = struct.unpack_from("<QQ", data, base + 0x18)
        return name, offset, size

    _, stroff, _ = sh(shstrndx)
    for i in range(shnum):
        name, offset, size = sh(i)
        end = data.index(b"\0", stroff + name)
        if data[stroff + name : end].decode() == wanted:
            return data[offset : offset + size]
    return None


def modinfo(data: bytes) -> dict[str, str]:
    sec = elf_section(data, ".modinfo") or b""
    out: dict[str, str] = {}
    for item in sec.split(b"\0"):
        if b"=" in item:
            k, v = item.decode(errors="replace").split("=", 1)
            out.setdefault(k, v)
    return out


def read_module(path: Path) -> bytes:
    raw = path.read_bytes()
    name = path.name
    if name.endswith(".xz"):
        return lzma.decompress(raw)
    if name.endswith(".gz"):
        return gzip.decompress(raw)
    if name.endswith(".zst"):
        zstd = shutil.which("zstd")
        if not zstd:
            raise VMError(f"{path.name} is zstd-compressed; install zstd")
        return subprocess.run([zstd, "-dc"], input=raw, capture_output=True, check=True).stdout
    return raw


def norm(mod: str) -> str:
    return mod.replace("-", "_")


def fetch_kernel(pkg: str, dest: Path) -> None:
    """Download pkg, keep vmlinuz and the modules we load, in dest (atomically)."""
    CACHE.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="fetch-", dir=CACHE))
    try:
        log(f"fetching {pkg} (one-off, ~70 MB) ...")
        cmd = ["apt-get", "download", pkg]
        if is_root():
            cmd[1:1] = ["-o", "APT::Sandbox::User=root"]
        r = apt(cmd, cwd=work)
        if r.returncode != 0:
            apt_update()
            r = apt(cmd, cwd=work)
        if r.returncode != 0:
            raise VMError(f"apt-get download {pkg} failed: {r.stderr.strip()[-500:]}")
        deb = next(work.glob("*.deb"))
        root = work / "x"
        subprocess.run(["dpkg-deb", "-x", str(deb), str(root)], check=True)
        deb.unlink()
        vmlinuz = sorted(root.glob("boot/vmlinuz-*"))
        moddirs = sorted(root.glob("lib/modules/*")) + sorted(root.glob("usr/lib/modules/*"))
        if not vmlinuz or not moddirs:
            raise VMError(f"{pkg} has no boot/vmlinuz-* or lib/modules/*")
        moddir = moddirs[0]
        builtin = set()
        for line in (moddir / "modules.builtin").read_text().splitlines():
            builtin.add(norm(line.rsplit("/", 1)[-1].split(".ko")[0]))
        files = {}
        for f in moddir.rglob("*.ko*"):
            files.setdefault(norm(f.name.split(".ko")[0]), f)

        order: list[str] = []
        status: dict[str, str] = {}

        def visit(mod: str, chain: tuple = ()) -> None:
            m = norm(mod)
            if m in status or m in chain:
                return
            if m in builtin:
                status[m] = "builtin"
                return
            if m not in files:
                status[m] = "absent"
                return
            data = read_module(files[m])
            for dep in filter(None, modinfo(data).get("depends", "").split(",")):
                visit(dep, chain + (m,))
            status[m] = "module"
            (tmp_dest / f"{m}.ko").write_bytes(data)
            order.append(m)

        tmp_dest = Path(tempfile.mkdtemp(prefix="kernel-", dir=CACHE))
        tmp_dest.chmod(0o755)
        for mod in MODULES:
            visit(mod)
        bad = sorted(m for m in REQUIRED | BOOT_REQUIRED if status.get(m) == "absent")
        if bad:
            shutil.rmtree(tmp_dest)
            raise VMError(f"{pkg} has neither built-in nor module: {', '.join(bad)}")
        shutil.copy2(vmlinuz[0], tmp_dest / "vmlinuz")
        for config in root.glob("boot/config-*"):
            shutil.copy2(config, tmp_dest / config.name)
        (tmp_dest / "modules.order").write_text("".join(f"{m}\n" for m in order))
        (tmp_dest / "modules.status").write_text("".join(f"{m} {s}\n" for m, s in status.items()))
        (tmp_dest / "release").write_text(moddir.name + "\n")
        (tmp_dest / "package").write_text(pkg + "\n")
        if dest.exists():
            shutil.rmtree(dest)
        os.replace(tmp_dest, dest)
        log(f"cached kernel {moddir.name} in {dest} ({', '.join(order)})")
    finally:
        shutil.rmtree(work, ignore_errors=True)


def extract_vmlinux(kdir: Path) -> None:
    """Decompress bzImage into an ELF vmlinux that QEMU can boot via PVH.

    Under TCG the real-mode setup and the in-guest xz decompression of vmlinuz take ~5 s; a PVH boot of
    the uncompressed ELF starts the kernel in well under a second.  Best effort: without it we boot vmlinuz.
    """
    if (kdir / "vmlinux").exists() or (kdir / "no-pvh").exists():
        return
    config = next(iter(kdir.glob("config-*")), None)
    if config is None or "CONFIG_PVH=y" not in config.read_text():
        (kdir / "no-pvh").write_text("kernel not built with CONFIG_PVH\n")
        return
    image = (kdir / "vmlinuz").read_bytes()
    elf = None
    for magic, kind in ((b"\xfd7zXZ\x00", "xz"), (b"\x1f\x8b\x08", "gz"), (b"\x28\xb5\x2f\xfd", "zst")):
        start = image.find(magic)
        while start >= 0 and elf is None:
            try:
                if kind == "xz":
                    data = lzma.LZMADecompressor().decompress(image[start:])
                elif kind == "gz":
                    data = gzip.GzipFile(fileobj=io.BytesIO(image[start:])).read()
                elif shutil.which("zstd"):
                    data = subprocess.run(["zstd", "-dc"], input=image[start:], capture_output=True).stdout
                else:
                    data = b""
                if data[:4] == b"\x7fELF":
                    elf = data
            except (lzma.LZMAError, OSError, EOFError):
                pass
            start = image.find(magic, start + 1)
        if elf:
            break
    if elf is None:
        (kdir / "no-pvh").write_text("could not decompress vmlinuz\n")
        return
    tmp = kdir / f"vmlinux.{os.getpid()}.tmp"
    tmp.write_bytes(elf)
    os.replace(tmp, kdir / "vmlinux")


def ensure_kernel() -> Path:
    kroot = CACHE / "kernel"
    pkg = os.environ.get("SDHL_VM_KERNEL_PKG", "")
    if not pkg:
        cached = sorted((p.name for p in kroot.glob("*") if (p / "vmlinuz").is_file()), key=version_key)
        pkg = cached[-1] if cached else resolve_kernel_package()
    dest = kroot / pkg
    if not (dest / "vmlinuz").is_file():
        kroot.mkdir(parents=True, exist_ok=True)
        fetch_kernel(pkg, dest)
    extract_vmlinux(dest)
    return dest


# ------------------------------------------------------------------------------------------- initramfs

INIT = r"""#!/bin/busybox sh
# PID 1 of the SDHL vcan microVM (generated by tests/vcan/vm.py; do not edit the cached copy).
/bin/busybox mkdir -p /bin /sbin /usr/bin /usr/sbin /proc /sys /dev
/bin/busybox --install -s
export PATH=/bin:/sbin:/usr/bin:/usr/sbin
mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev 2>/dev/null
exec </dev/console >/dev/console 2>&1
stty -onlcr 2>/dev/null
NONCE=; DEBUG=0; TTY=0; P9OPTS=msize=512000,cache=loose
for arg in $(cat /proc/cmdline); do
  case "$arg" in
    sdhl.nonce=*) NONCE=${arg#sdhl.nonce=} ;;
    sdhl.debug=*) DEBUG=${arg#sdhl.debug=} ;;
    sdhl.tty=*) TTY=${arg#sdhl.tty=} ;;
    sdhl.9p=*) P9OPTS=${arg#sdhl.9p=} ;;
  esac
done
dbg() { [ "$DEBUG" = 1 ] && echo "[sdhl-init $(cut -d' ' -f1 /proc/uptime)s] $*"; }
finish() {  # $1 = exit status
  sync
  echo "<<SDHL-VM-END $NONCE rc=$1>>"
  reboot -f
  sleep 5; echo b > /proc/sysrq-trigger
}
die() {
  echo "<<SDHL-VM-BEGIN $NONCE>>"
  echo "run_in_vm (guest): error: $*"
  [ "$DEBUG" = 1 ] || echo "run_in_vm (guest): rerun with SDHL_VM_DEBUG=1 to see the kernel console"
  finish 125
}
[ "$DEBUG" = 1 ] || echo 0 > /proc/sys/kernel/printk
dbg "init started"

while read -r mod req; do
  if ! insmod "/lib/modules/$mod.ko"; then
    if [ "$req" = 1 ]; then die "cannot load required kernel module $mod"; fi
    echo "run_in_vm (guest): warning: cannot load module $mod"
  fi
done < /modules.list
dbg "modules loaded: $(cut -d' ' -f1 /proc/modules | tr '\n' ' ')"
[ -d /proc/net/can ] || die "kernel has no CAN protocol after loading modules"

mkdir -p /newroot /sdhlrun /hosttmp
mount -t 9p -o "trans=virtio,version=9p2000.L,$P9OPTS" hostroot /newroot \
  || die "cannot mount the host root over 9p (tag hostroot)"
mount -t 9p -o trans=virtio,version=9p2000.L,msize=512000 sdhlrun /sdhlrun \
  || die "cannot mount the run directory over 9p (tag sdhlrun)"
dbg "9p mounted"

R=/newroot
mount -t proc proc $R/proc || die "mount proc"
mount -t sysfs sysfs $R/sys || die "mount sysfs"
mount -t devtmpfs devtmpfs $R/dev || die "mount devtmpfs"
mkdir -p $R/dev/pts $R/dev/shm
mount -t devpts -o newinstance,ptmxmode=0666 devpts $R/dev/pts
mount -t tmpfs -o mode=1777 tmpfs $R/dev/shm
# A RAM /tmp for the guest, but keep the host's /tmp entries the command needs (a checkout under /tmp).
mount --bind $R/tmp /hosttmp || die "bind host /tmp"
mount -t tmpfs -o mode=1777 tmpfs $R/tmp || die "mount tmpfs on /tmp"
while read -r name; do
  [ -n "$name" ] || continue
  if [ -d "/hosttmp/$name" ]; then
    mkdir -p "$R/tmp/$name" && mount --bind "/hosttmp/$name" "$R/tmp/$name" || die "bind /tmp/$name"
  fi
done < /sdhlrun/tmpbinds
mkdir -p $R/tmp/.sdhl-vm && mount --bind /sdhlrun $R/tmp/.sdhl-vm || die "bind the run directory"

ip link set dev lo up
if ! ip link add dev vcan0 type vcan 2>/dev/null; then
  chroot $R ip link add dev vcan0 type vcan || die "cannot create vcan0"
fi
ip link set dev vcan0 up || die "cannot bring vcan0 up"
dbg "vcan0 up; running the command"

echo "<<SDHL-VM-BEGIN $NONCE>>"
if [ "$TTY" = 1 ]; then
  chroot $R /bin/sh /tmp/.sdhl-vm/run.sh </dev/null
else
  chroot $R /bin/sh /tmp/.sdhl-vm/run.sh </dev/null 2>&1 | cat
fi
rc=$(cat /sdhlrun/status 2>/dev/null)
case "$rc" in ''|*[!0-9]*) echo "run_in_vm (guest): the command left no exit status"; rc=125 ;; esac
finish "$rc"
"""


def cpio_newc(entries: list[tuple[str, int, bytes, int]]) -> bytes:
    """entries: (name, mode, data, rdev); returns an uncompressed newc archive (no root needed for nodes)."""
    out = io.BytesIO()

    def pad(n):
        out.write(b"\0" * ((4 - n % 4) % 4))

    for ino, (name, mode, data, rdev) in enumerate(entries + [("TRAILER!!!", 0, b"", 0)], start=1):
        nb = name.encode() + b"\0"
        nlink = 2 if stat.S_ISDIR(mode) else 1
        fields = [ino, mode, 0, 0, nlink, 0, len(data), 0, 0, os.major(rdev), os.minor(rdev), len(nb), 0]
        out.write(b"070701" + b"".join(b"%08X" % f for f in fields))
        out.write(nb)
        pad(110 + len(nb))
        out.write(data)
        pad(len(data))
    return out.getvalue()


def ensure_initramfs(kdir: Path, busybox: str) -> Path:
    order = (kdir / "modules.order").read_text().split()
    D, F, X = stat.S_IFDIR | 0o755, stat.S_IFREG | 0o644, stat.S_IFREG | 0o755
    entries = [
        (d, D, b"", 0)
        for d in ("bin", "dev", "lib", "lib/modules", "proc", "sys", "newroot", "sdhlrun", "hosttmp", "tmp")
    ]
    entries += [
        ("dev/console", stat.S_IFCHR | 0o600, b"", os.makedev(5, 1)),
        ("dev/null", stat.S_IFCHR | 0o666, b"", os.makedev(1, 3)),
        ("bin/busybox", X, Path(busybox).read_bytes(), 0),
        ("init", X, INIT.encode(), 0),
        ("modules.list", F, "".join(f"{m} {int(m in REQUIRED or m in BOOT_REQUIRED)}\n" for m in order).encode(), 0),
    ]
    entries += [(f"lib/modules/{m}.ko", F, (kdir / f"{m}.ko").read_bytes(), 0) for m in order]
    blob = cpio_newc(entries)
    digest = hashlib.sha256(blob).hexdigest()[:16]
    path = kdir / f"initramfs-{digest}.cpio"
    if not path.exists():
        for old in kdir.glob("initramfs-*.cpio"):
            old.unlink(missing_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_bytes(blob)
        os.replace(tmp, path)
        dlog(f"built {path} ({len(blob) // 1024} KiB)")
    return path


# --------------------------------------------------------------------------------------------- the VM


def guest_env() -> dict[str, str]:
    extra = set(os.environ.get("SDHL_VM_ENV", "").split())
    env = {k: v for k, v in os.environ.items() if k in PASS_ENV or k in extra or k.startswith(PASS_ENV_PREFIXES)}
    env = {k: v for k, v in env.items() if not k.startswith("SDHL_VM_")}
    env["PATH"] = os.environ.get("PATH") or "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
    env["HOME"] = os.environ.get("HOME") or "/root"
    env["SDHL_REQUIRE_VCAN"] = "1"
    env["SDHL_IN_VM"] = "1"
    env["TERM"] = os.environ.get("TERM", "dumb") if sys.stdout.isatty() else "dumb"
    return env


def tmp_names(paths: list[str]) -> list[str]:
    names = set()
    for p in paths:
        parts = Path(p).parts
        if len(parts) >= 3 and parts[0] == "/" and parts[1] == "tmp":
            names.add(parts[2])
    return sorted(names)


def accel_args() -> list[str]:
    # TCG (software emulation) by default: on the build machines /dev/kvm exists but a KVM guest hangs
    # in early boot ("Probing EDD"), so KVM is opt-in (SDHL_VM_ACCEL=kvm) for machines where it works.
    accel = os.environ.get("SDHL_VM_ACCEL", "tcg")
    cpu = os.environ.get("SDHL_VM_CPU", "")
    if accel == "kvm":
        return ["-accel", "kvm", "-cpu", cpu or "host"]
    if accel == "tcg":
        return ["-accel", "tcg,thread=multi", "-cpu", cpu or "max"]
    raise VMError(f"SDHL_VM_ACCEL={accel!r}: use tcg (default) or kvm")


def run_vm(command: list[str]) -> int:
    t_start = time.monotonic()
    qemu, busybox = ensure_host_tools()
    CACHE.mkdir(parents=True, exist_ok=True)
    with open(CACHE / ".lock", "w") as lock:  # serialise cache builds between concurrent runs
        fcntl.flock(lock, fcntl.LOCK_EX)
        kdir = ensure_kernel()
        initrd = ensure_initramfs(kdir, busybox)
    cwd = os.getcwd()
    timeout = env_float("SDHL_VM_TIMEOUT", 1800.0)
    nonce = secrets.token_hex(8)
    tty = sys.stdout.isatty()

    rundir = Path(tempfile.mkdtemp(prefix="sdhl-vm-"))
    try:
        env = guest_env()
        script = [
            "#!/bin/sh",
            "# generated by tests/vcan/vm.py",
            f"cd {shlex.quote(cwd)} || {{ echo 125 > /tmp/.sdhl-vm/status; exit; }}",
            "env -i " + " ".join(shlex.quote(f"{k}={v}") for k, v in sorted(env.items())) + " " + shlex.join(command),
            "echo $? > /tmp/.sdhl-vm/status",
            "",
        ]
        (rundir / "run.sh").write_text("\n".join(script))
        exe = shutil.which(command[0]) or command[0]
        (rundir / "tmpbinds").write_text(
            "".join(
                n + "\n"
                for n in tmp_names(
                    [cwd, str(CHECKOUT), os.path.abspath(exe)] + os.environ.get("SDHL_VM_TMP_BINDS", "").split()
                )
            )
        )
        sec = "passthrough" if is_root() else "none"
        kernel = kdir / "vmlinux"
        if not kernel.exists() or os.environ.get("SDHL_VM_PVH", "1") == "0":
            kernel = kdir / "vmlinuz"
        append = (
            f"console=ttyS0 panic=-1 rdinit=/init edd=off mitigations=off random.trust_cpu=on "
            f"sdhl.nonce={nonce} sdhl.debug={int(DEBUG)} sdhl.tty={int(tty)} "
            f"sdhl.9p={os.environ.get('SDHL_VM_9P_OPTS', 'msize=512000,cache=loose')} "
            + ("loglevel=7" if DEBUG else "quiet loglevel=0")
        )
        cmd = [
            qemu,
            "-nographic",
            "-no-reboot",
            "-no-user-config",
            "-m",
            os.environ.get("SDHL_VM_MEM", "2048"),
            "-smp",
            os.environ.get("SDHL_VM_SMP", "2"),
            *accel_args(),
            "-nic",
            "none",
            "-kernel",
            str(kernel),
            "-initrd",
            str(initrd),
            "-append",
            append,
            "-virtfs",
            f"local,path=/,mount_tag=hostroot,security_model={sec},id=hostroot,multidevs=remap",
            "-virtfs",
            f"local,path={rundir},mount_tag=sdhlrun,security_model={sec},id=sdhlrun",
        ]
        dlog("$ " + shlex.join(cmd))
        dlog(f"prepared in {time.monotonic() - t_start:.2f} s; booting (timeout {timeout:.0f} s)")
        return stream_qemu(cmd, nonce, rundir, timeout, t_start)
    finally:
        shutil.rmtree(rundir, ignore_errors=True)


def die_with_parent() -> None:
    """In the QEMU child: get SIGKILL if we die, so a killed runner never leaves a VM behind."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def stream_qemu(cmd: list[str], nonce: str, rundir: Path, timeout: float, t_start: float) -> int:
    """Run QEMU, copy the command's part of the console to stdout, return the command's exit status."""
    begin = f"<<SDHL-VM-BEGIN {nonce}>>\n".encode()
    end_prefix = f"<<SDHL-VM-END {nonce} rc=".encode()
    end_re = re.compile(re.escape(end_prefix) + rb"(\d+)>>")
    out = sys.stdout.buffer
    proc = subprocess.Popen(
        cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, preexec_fn=die_with_parent
    )
    deadline = t_start + timeout
    state = "boot"  # boot -> run (between the markers) -> done
    buf = carry = b""
    pre = bytearray()  # console before the command started, shown when something went wrong
    marker_rc = None
    timed_out = False

    def kill():
        if proc.poll() is None:
            proc.kill()
        proc.wait()

    def on_signal(signum, _frame):
        kill()
        log(f"interrupted (signal {signum}); VM killed")
        os._exit(128 + signum)

    def emit(data: bytes):
        if data:
            out.write(data)
            out.flush()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    try:
        fd = proc.stdout.fileno()
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                timed_out = True
                break
            ready, _, _ = select.select([fd], [], [], min(left, 1.0))
            if not ready:
                continue
            chunk = os.read(fd, 65536)
            data = carry + chunk
            carry = b""
            if chunk and data.endswith(b"\r"):
                carry, data = b"\r", data[:-1]
            buf += data.replace(b"\r\n", b"\n")
            if state == "boot":
                i = buf.find(begin)
                if i >= 0:
                    head, buf = buf[:i], buf[i + len(begin) :]
                    state = "run"
                    dlog(f"command started {time.monotonic() - t_start:.2f} s after launch")
                else:
                    keep = min(len(buf), len(begin) - 1)
                    head, buf = buf[: len(buf) - keep], buf[len(buf) - keep :]
                pre += head
                if DEBUG:
                    emit(head)
            if state == "run":
                m = end_re.search(buf)
                if m:
                    emit(buf[: m.start()])
                    marker_rc, buf = int(m.group(1)), buf[m.end() :]
                    state = "done"
                    dlog(f"command finished {time.monotonic() - t_start:.2f} s after launch")
                else:  # hold back what may be the start of the end marker
                    i = buf.find(end_prefix)
                    if i < 0:
                        i = len(buf)
                        for k in range(min(len(end_prefix) - 1, len(buf)), 0, -1):
                            if buf.endswith(end_prefix[:k]):
                                i = len(buf) - k
                                break
                    emit(buf[:i])
                    buf = buf[i:]
            if state == "done":
                if DEBUG:
                    emit(buf)
                buf = b""
            if not chunk:
                break
    finally:
        kill()
        for s, h in old.items():
            signal.signal(s, h)
    if state == "run":  # the VM died mid-command: show what it printed
        emit(buf)
    if timed_out:
        log(f"TIMEOUT: the command did not finish within {timeout:.0f} s (SDHL_VM_TIMEOUT); VM killed")
        return EXIT_TIMEOUT
    rc = marker_rc
    try:
        rc = int((rundir / "status").read_text().strip())
    except (OSError, ValueError):
        pass
    if rc is None:
        log(f"the VM exited (qemu status {proc.returncode}) without reporting the command's exit status")
        tail = (bytes(pre) + buf).decode(errors="replace").strip().splitlines()[-25:]
        if tail and not DEBUG:
            log("last console lines (rerun with SDHL_VM_DEBUG=1 for the whole console):\n  " + "\n  ".join(tail))
        return EXIT_INFRA
    dlog(f"total {time.monotonic() - t_start:.2f} s, exit status {rc}")
    return rc


def main(argv: list[str]) -> int:
    if argv and argv[0] == "--":
        argv = argv[1:]
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__.strip(), file=sys.stderr)
        return 0 if argv else 2
    try:
        if host_vcan_ready():
            dlog("the host has vcan0; running the command directly")
            env = dict(os.environ, SDHL_REQUIRE_VCAN="1")
            try:
                os.execvpe(argv[0], argv, env)
            except OSError as exc:
                log(f"cannot run {argv[0]}: {exc}")
                return 127 if exc.errno == errno.ENOENT else 126
        return run_vm(argv)
    except VMError as exc:
        log(f"error: {exc}")
        return EXIT_INFRA
    except (OSError, subprocess.CalledProcessError) as exc:
        log(f"error: {exc}")
        return EXIT_INFRA


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
