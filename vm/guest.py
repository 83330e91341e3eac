"""Run a command inside a small virtual machine that has a real vcan0.

The build and CI machines have no kernel SocketCAN (AF_CAN is missing); a
QEMU guest with the host's stock Debian kernel has it.  The guest's root is
a small initramfs (busybox + the modules it needs, ``vm/init``); it mounts
the host's whole root filesystem over virtio-9p, creates vcan0 and chroots
into the host's root to run the command with the host's Python and the
project's ``.venv``, in the current directory.

Steps of ``run``, in order:
  1. Find the kernel (newest /boot/vmlinuz-* whose modules have vcan),
     unpack it into an ELF vmlinux that QEMU boots directly (PVH entry: no
     BIOS set-up, no decompression in the guest, ~5 s faster under TCG),
     and build the initramfs for it unless the cache (``.cache/vm/``)
     already holds one for the same kernel, busybox, modules and init
     script (``build``).  Modules are resolved with their dependencies by
     ``modinfo`` and unpacked if compressed; nothing binary is committed.
  2. Write ``cmd.sh`` (cwd, environment, the command) into a fresh run
     directory under ``.cache/vm/runs/`` -- on the host's root, which the
     guest sees at the same path.  Its path goes to the guest on the kernel
     command line (``press.run=DIR``).
  3. Boot QEMU (TCG by default: a KVM guest hung at boot on these machines),
     stream the guest's console to stdout, and time the boot (until init's
     ``@@press-vm start`` line) and the command.
  4. The guest writes the command's exit status into DIR/status and prints
     ``@@press-vm status=N``; the file wins, the console line is the
     fallback.  A guest that does not power off within ``--timeout`` seconds
     is killed, with a message and status 124.  No status at all: 125.

Exit status of ``run``: the command's status in the guest.

    python vm/guest.py run [--smp N] [--timeout S] -- CMD ARGS...
    python vm/guest.py build           # just build (or find) the initramfs; prints its path
"""

from __future__ import annotations

import argparse
import glob
import hashlib
import io
import lzma
import os
import re
import shlex
import shutil
import signal
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path
import gzip
import struct
import zlib

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
CACHE = REPO / ".cache" / "vm"
INIT = HERE / "init"
# Top-level modules; their dependencies are found with modinfo.
MODULES = ("virtio_pci", "9pnet_virtio", "9p", "can_raw", "vcan")
BUILD_VERSION = "1"          # bump when the layout of the initramfs changes
KEEP_RUNS = 5                # run directories kept under .cache/vm/runs
SENTINEL = re.compile(r"@@press-vm status=(\d+)")
ANSI = re.compile(r"\x1b(\[[0-9;?]*[A-Za-z]|c)")     # SeaBIOS clears the screen
STATUS_TIMEOUT, STATUS_NONE = 124, 125


class VmError(RuntimeError):
    pass


# -- step 1: kernel and initramfs ---------------------------------------------------

def _modinfo(kver: str, field: str, name: str) -> str:
    r = subprocess.run(["modinfo", "-k", kver, "-F" if field != "filename" else "-n",
                        *([field] if field != "filename" else []), name],
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise VmError(f"modinfo -k {kver} {name}: {r.stderr.strip() or 'not found'} "
                      f"(is the package linux-image-amd64 installed?)")
    return r.stdout.strip()


def find_kernel(kver: str | None = None) -> tuple[str, Path]:
    """(version, vmlinuz) of the given or the newest installed kernel with a vcan module."""
    cands = [kver] if kver else [Path(p).name[len("vmlinuz-"):] for p in glob.glob("/boot/vmlinuz-*")]

    def key(v: str):
        return [int(x) if x.isdigit() else x for x in re.split(r"(\d+)", v)]

    for v in sorted(cands, key=key, reverse=True):
        vmlinuz = Path(f"/boot/vmlinuz-{v}")
        if vmlinuz.exists() and glob.glob(f"/lib/modules/{v}/kernel/drivers/net/can/vcan.ko*"):
            return v, vmlinuz
    raise VmError("no kernel in /boot with a vcan module under /lib/modules (install linux-image-amd64; "
                  "`make test-vcan` does it with apt-get)" + (f"; asked for {kver}" if kver else ""))


def module_files(kver: str) -> list[tuple[str, Path]]:
    """[(name, file)] in load order (dependencies first); built-in modules are left out."""
    order: list[tuple[str, Path]] = []
    seen: set[str] = set()

    def visit(name: str) -> None:
        norm = name.replace("-", "_")
        if norm in seen:
            return
        seen.add(norm)
        fn = _modinfo(kver, "filename", name)
        if fn == "(builtin)" or not fn.startswith("/"):
            return
        for dep in filter(None, _modinfo(kver, "depends", name).split(",")):
            visit(dep)
        order.append((Path(fn).name.split(".ko")[0], Path(fn)))

    for m in MODULES:
        visit(m)
    return order


def _unpack_module(path: Path) -> bytes:
    data = path.read_bytes()
    if path.name.endswith(".ko.xz"):
        return lzma.decompress(data)
    if path.name.endswith(".ko.zst"):
        return subprocess.run(["zstd", "-dc", str(path)], check=True, capture_output=True).stdout
    if path.name.endswith(".ko.gz"):
        return gzip.decompress(data)
    return data


def _busybox() -> Path:
    for p in ("/bin/busybox", "/usr/bin/busybox", shutil.which("busybox") or ""):
        if p and Path(p).exists():
            out = subprocess.run(["file", "-L", p], capture_output=True, text=True).stdout \
                if shutil.which("file") else "statically linked"
            if "statically linked" in out or "static-pie" in out:
                return Path(p)
    raise VmError("no static busybox (install busybox-static)")


_COMPRESSED = ((b"\xfd7zXZ\x00", "xz"), (b"\x28\xb5\x2f\xfd", "zstd"), (b"\x1f\x8b\x08", "gzip"))
XEN_ELFNOTE_PHYS32_ENTRY = 18


def _has_pvh_note(elf: bytes) -> bool:
    """Whether an ELF64 vmlinux has the PVH entry note QEMU needs to boot it directly."""
    if elf[:4] != b"\x7fELF" or elf[4] != 2:
        return False
    phoff, = struct.unpack_from("<Q", elf, 0x20)
    phentsize, phnum = struct.unpack_from("<HH", elf, 0x36)
    for i in range(phnum):
        p_type, _, p_offset, _, _, p_filesz = struct.unpack_from("<IIQQQQ", elf, phoff + i * phentsize)
        if p_type != 4:                                  # PT_NOTE
            continue
        off, end = p_offset, p_offset + p_filesz
        while off + 12 <= end:
            namesz, descsz, ntype = struct.unpack_from("<III", elf, off)
            name = elf[off + 12: off + 12 + namesz].rstrip(b"\0")
            if name == b"Xen" and ntype == XEN_ELFNOTE_PHYS32_ENTRY:
                return True
            off += 12 + (namesz + 3) // 4 * 4 + (descsz + 3) // 4 * 4
    return False


def uncompressed_kernel(vmlinuz: Path, cache: Path, log=print) -> Path:
    """The kernel as an uncompressed ELF vmlinux with a PVH entry, cached: QEMU
    boots it directly, without SeaBIOS's real-mode set-up and the in-guest
    decompression (xz under TCG: some 5 s of the boot).  Falls back to
    vmlinuz itself when the image cannot be unpacked or has no PVH note."""
    st = vmlinuz.stat()
    out = cache / f"vmlinux-{vmlinuz.name[len('vmlinuz-'):]}-{st.st_size}-{st.st_mtime_ns}"
    if out.exists():
        return out
    data = vmlinuz.read_bytes()
    for magic, kind in _COMPRESSED:
        at = data.find(magic)
        if at < 0:
            continue
        try:
            if kind == "xz":
                elf = lzma.LZMADecompressor(format=lzma.FORMAT_XZ).decompress(data[at:])
            elif kind == "gzip":
                elf = zlib.decompressobj(31).decompress(data[at:])
            else:
                elf = subprocess.run(["zstd", "-dcq"], input=data[at:], capture_output=True).stdout
        except Exception:  # noqa: BLE001 - whatever fails here, boot the compressed image
            continue
        if _has_pvh_note(elf):
            cache.mkdir(parents=True, exist_ok=True)
            for old in cache.glob(f"vmlinux-{vmlinuz.name[len('vmlinuz-'):]}-*"):
                old.unlink()
            tmp = out.with_suffix(".tmp")
            tmp.write_bytes(elf)
            tmp.rename(out)
            log(f"vm: unpacked {vmlinuz} ({kind}) into {out} for a direct PVH boot")
            return out
    log(f"vm: {vmlinuz} has no unpackable PVH kernel inside: booting it through the BIOS")
    return vmlinuz


class _Cpio:
    """A newc ("070701") cpio archive, the format the kernel unpacks as initramfs."""

    def __init__(self) -> None:
        self.buf = io.BytesIO()
        self.ino = 1

    def _entry(self, name: str, mode: int, data: bytes = b"") -> None:
        nb = name.encode() + b"\0"
        hdr = "070701" + "".join(f"{v:08X}" for v in (
            self.ino, mode, 0, 0, 2 if stat.S_ISDIR(mode) else 1, 0, len(data), 0, 0, 0, 0, len(nb), 0))
        self.ino += 1
        self.buf.write(hdr.encode() + nb)
        self.buf.write(b"\0" * (-(110 + len(nb)) % 4))
        self.buf.write(data)
        self.buf.write(b"\0" * (-len(data) % 4))

    def dir(self, name: str) -> None:
        self._entry(name, stat.S_IFDIR | 0o755)

    def file(self, name: str, data: bytes, perm: int = 0o644) -> None:
        self._entry(name, stat.S_IFREG | perm, data)

    def close(self) -> bytes:
        self._entry("TRAILER!!!", 0)
        return self.buf.getvalue()


def build(kver: str | None = None, cache: Path = CACHE, log=print) -> tuple[str, Path, Path]:
    """(kernel version, vmlinuz, initramfs path): the cached initramfs, built if missing."""
    kver, vmlinuz = find_kernel(kver)
    vmlinuz = uncompressed_kernel(vmlinuz, cache, log)
    mods = module_files(kver)
    busybox = _busybox()
    h = hashlib.sha256(BUILD_VERSION.encode() + kver.encode() + INIT.read_bytes() + busybox.read_bytes())
    for name, p in mods:
        st = p.stat()
        h.update(f"{name}:{p}:{st.st_size}:{st.st_mtime_ns}".encode())
    out = cache / f"initramfs-{kver}-{h.hexdigest()[:12]}.cpio"
    if out.exists():
        return kver, vmlinuz, out
    t0 = time.monotonic()
    a = _Cpio()
    for d in ("bin", "sbin", "dev", "proc", "sys", "mnt", "tmp", "lib", "lib/modules"):
        a.dir(d)
    a.file("bin/busybox", busybox.read_bytes(), 0o755)
    a.file("init", INIT.read_bytes(), 0o755)
    for name, p in mods:
        a.file(f"lib/modules/{name}.ko", _unpack_module(p))
    a.file("modules.order", ("\n".join(n for n, _ in mods) + "\n").encode())
    cache.mkdir(parents=True, exist_ok=True)
    for old in cache.glob(f"initramfs-{kver}-*.cpio"):
        old.unlink()
    tmp = out.with_suffix(".tmp")
    tmp.write_bytes(a.close())
    tmp.rename(out)
    log(f"vm: built {out} ({out.stat().st_size / 1e6:.1f} MB, kernel {kver}, {len(mods)} modules: "
        f"{' '.join(n for n, _ in mods)}) in {time.monotonic() - t0:.1f} s")
    return kver, vmlinuz, out


# -- step 2: the command ----------------------------------------------------------------

PASS_ENV = ("PYTEST_ADDOPTS", "CI", "VCAN_FIGURES", "VCAN_CHANNEL", "CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG")


def _run_dir(cache: Path) -> Path:
    runs = cache / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    for old in sorted(runs.iterdir())[:-(KEEP_RUNS - 1) or None]:
        shutil.rmtree(old, ignore_errors=True)
    d = runs / f"{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    d.mkdir()
    return d


def write_command(run_dir: Path, argv: list[str], cwd: Path) -> Path:
    path = os.pathsep.join(["/usr/local/sbin", "/usr/local/bin", "/usr/sbin", "/usr/bin", "/sbin", "/bin"])
    env = {"PATH": path, "HOME": os.environ.get("HOME", "/root"), "LANG": "C.UTF-8", "TERM": "dumb",
           "TMPDIR": "/dev/shm", "PYTHONUNBUFFERED": "1", "PRESS_VM": "1"}
    env.update({k: os.environ[k] for k in PASS_ENV if k in os.environ})
    lines = ["# written by vm/guest.py; run by the guest's init in a chroot on the host's root",
             f"cd {shlex.quote(str(cwd))} || exit 98"]
    lines += [f"export {k}={shlex.quote(v)}" for k, v in env.items()]
    lines.append("exec " + " ".join(shlex.quote(a) for a in argv))
    p = run_dir / "cmd.sh"
    p.write_text("\n".join(lines) + "\n")
    return p


# -- step 3/4: boot, watch, collect ---------------------------------------------------------

def qemu_argv(vmlinuz: Path, initrd: Path, run_dir: Path, *, smp: int, mem_mb: int, accel: str,
              cpu: str | None = None, append: str = "") -> list[str]:
    qemu = shutil.which("qemu-system-x86_64")
    if not qemu:
        raise VmError("qemu-system-x86_64 not found (install qemu-system-x86)")
    model = "passthrough" if os.geteuid() == 0 else "none"
    cpu = cpu or ("max" if accel == "tcg" else "host")
    return [qemu, "-accel", accel, "-cpu", cpu, "-m", str(mem_mb),
            "-smp", str(smp), "-nographic", "-no-reboot", "-nic", "none",
            "-kernel", str(vmlinuz), "-initrd", str(initrd),
            "-append", f"console=ttyS0 panic=-1 quiet {append} press.run={run_dir}".replace("  ", " "),
            "-virtfs", f"local,path=/,mount_tag=hostroot,security_model={model},id=hostroot,multidevs=remap"]


def run(argv: list[str], *, smp: int = 1, mem_mb: int = 2048, accel: str = "tcg", timeout_s: float = 600.0,
        kver: str | None = None, cpu: str | None = None, append: str = "", cwd: Path | None = None,
        out=sys.stdout) -> int:
    """Run argv in the guest; returns its exit status (see the module docstring)."""
    t0 = time.monotonic()
    kver, vmlinuz, initrd = build(kver, log=lambda s: print(s, file=out, flush=True))
    run_dir = _run_dir(CACHE)
    write_command(run_dir, argv, (cwd or Path.cwd()).resolve())
    qargv = qemu_argv(vmlinuz, initrd, run_dir, smp=smp, mem_mb=mem_mb, accel=accel, cpu=cpu, append=append)
    print(f"vm: booting {vmlinuz.name} ({accel}, {smp} vCPU, {mem_mb} MB); run dir {run_dir}", file=out, flush=True)
    console = open(run_dir / "console.log", "w")
    t_boot = time.monotonic()
    proc = subprocess.Popen(qargv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True)
    marks: dict[str, float] = {}
    sentinel: list[int] = []

    def pump() -> None:
        for raw in iter(proc.stdout.readline, b""):
            line = ANSI.sub("", raw.decode(errors="replace")).replace("\r", "").rstrip("\n")
            console.write(line + "\n")
            console.flush()
            if "@@press-vm start" in line:
                marks["start"] = time.monotonic()
            elif "@@press-vm end" in line:
                marks["end"] = time.monotonic()
            m = SENTINEL.search(line)
            if m:
                sentinel.append(int(m.group(1)))
            print(line, file=out, flush=True)

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    timed_out = False
    try:
        proc.wait(timeout=max(1.0, timeout_s - (time.monotonic() - t0)))
    except subprocess.TimeoutExpired:
        timed_out = True
    except KeyboardInterrupt:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        raise
    if timed_out:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    reader.join(timeout=5.0)
    console.close()
    t_end = time.monotonic()
    status_file = run_dir / "status"
    status: int | None = None
    if status_file.exists():
        try:
            status = int(status_file.read_text().strip())
        except ValueError:
            status = None
    if status is None and sentinel:
        status = sentinel[-1]
    boot = f"{marks['start'] - t_boot:.1f} s" if "start" in marks else "did not finish"
    cmd = f"{marks.get('end', t_end) - marks['start']:.1f} s" if "start" in marks else "-"
    if timed_out:
        print(f"vm: TIMEOUT: the guest did not power off within {timeout_s:g} s and was killed "
              f"(boot {boot}; console in {run_dir / 'console.log'})", file=out, flush=True)
        return STATUS_TIMEOUT
    if status is None:
        print(f"vm: the guest ended (qemu status {proc.returncode}) without reporting the command's status "
              f"(boot {boot}; console in {run_dir / 'console.log'})", file=out, flush=True)
        return STATUS_NONE
    print(f"vm: guest exit status {status} (boot {boot}, command {cmd}, total {t_end - t0:.1f} s)",
          file=out, flush=True)
    return status


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="vm/guest.py", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="build (or find in the cache) the initramfs; print its path")
    b.add_argument("--kernel", default=None, help="kernel version (default: the newest with vcan)")
    r = sub.add_parser("run", help="boot the guest and run a command in it (after --)")
    r.add_argument("--kernel", default=None, help="kernel version (default: the newest with vcan)")
    r.add_argument("--smp", type=int, default=int(os.environ.get("VM_SMP", "1")), help="vCPUs (default 1)")
    r.add_argument("--mem", type=int, default=2048, help="guest memory, MB (default %(default)s)")
    r.add_argument("--accel", default=os.environ.get("VM_ACCEL", "tcg"),
                   help="tcg (default) or kvm (a KVM guest hangs after the kernel's real-mode set-up on this "
                        "project's machines)")
    r.add_argument("--cpu", default=os.environ.get("VM_CPU"), help="QEMU CPU model (default: max for tcg)")
    r.add_argument("--append", default=os.environ.get("VM_APPEND", ""), help="more kernel command line")
    r.add_argument("--timeout", type=float, default=float(os.environ.get("VM_TIMEOUT", 600.0)),
                   help="kill the guest after this many seconds in all (default %(default)s)")
    r.add_argument("command", nargs=argparse.REMAINDER, help="-- CMD ARGS...")
    a = ap.parse_args(argv)
    try:
        if a.cmd == "build":
            kver, vmlinuz, initrd = build(a.kernel, log=lambda s: print(s, file=sys.stderr))
            print(initrd)
            return 0
        cmd = a.command[1:] if a.command[:1] == ["--"] else a.command
        if not cmd:
            ap.error("run: no command (give it after --)")
        return run(cmd, smp=a.smp, mem_mb=a.mem, accel=a.accel, timeout_s=a.timeout, kver=a.kernel, cpu=a.cpu,
                   append=a.append)
    except VmError as exc:
        print(f"vm: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
