"""Installs gperftools' tcmalloc (Debian's libtcmalloc-minimal4) into a folder, for the
library's worker processes (mulsa_drake.parallel: LD_PRELOAD).

    python scripts/fetch_tcmalloc.py .venv/lib/mulsa_native

Where it matters: glibc's malloc costs 14 % of a demonstration's CPU here (Drake's contact
solver and hydroelastic clipping allocate per step); with tcmalloc a packing demonstration
takes 0.76 times the CPU, a pouring one, a trial or a training epoch 0.77-0.91 times, with
bit-identical results (benchmarks/bench_allocator.py). Standard library only: the .deb comes from apt
(``apt-get download``, the machine's own mirror and proxy) or else from deb.debian.org,
is checked against its pinned SHA-256 and unpacked without dpkg. Idempotent. On failure it
says why and exits 0: everything runs without it, only slower (the test suite then fails
``test_worker_processes_run_with_tcmalloc``, so that nobody measures a slow machine
unknowingly).
"""

from __future__ import annotations

import hashlib
import io
import os
import platform
import subprocess
import sys
import tarfile
import tempfile
import urllib.request
from pathlib import Path

PACKAGE, VERSION = "libtcmalloc-minimal4", "2.10-1"
DEB = f"{PACKAGE}_{VERSION}_amd64.deb"
SHA256 = "464aa2e804b0d48300ad71edfe525599deed8765db4af7a8d9de60326dc8e4c7"
URLS = [f"https://deb.debian.org/debian/pool/main/g/google-perftools/{DEB}",
        f"http://deb.debian.org/debian/pool/main/g/google-perftools/{DEB}"]
MEMBER = "./usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4.5.10"
LIB = "libtcmalloc_minimal.so.4"  # the name mulsa_drake.parallel looks for


def _apt_download(tmp: Path) -> bytes | None:
    try:
        subprocess.run(["apt-get", "download", f"{PACKAGE}={VERSION}"], cwd=tmp, check=True, timeout=180,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    except (OSError, subprocess.SubprocessError):
        return None
    path = tmp / DEB
    return path.read_bytes() if path.is_file() else None


def _url_download(url: str) -> bytes | None:
    try:
        with urllib.request.urlopen(url, timeout=60) as r:
            return r.read()
    except OSError:
        return None


def _data_tar(deb: bytes) -> bytes:
    """The data.tar.* member of a .deb (an ar archive)."""
    if not deb.startswith(b"!<arch>\n"):
        raise ValueError("not an ar archive")
    pos = 8
    while pos + 60 <= len(deb):
        name, size = deb[pos:pos + 16].decode().strip().rstrip("/"), int(deb[pos + 48:pos + 58].decode().strip())
        body = deb[pos + 60:pos + 60 + size]
        if name.startswith("data.tar"):
            return body
        pos += 60 + size + (size % 2)
    raise ValueError("no data.tar member")


def install(dest: Path) -> Path | None:
    target = dest / LIB
    if target.is_file():
        return target
    if platform.system() != "Linux" or platform.machine() != "x86_64":
        print(f"fetch_tcmalloc: {platform.system()} {platform.machine()} is not x86-64 Linux: "
              "skipped (the library uses the system malloc)", file=sys.stderr)
        return None
    deb = None
    with tempfile.TemporaryDirectory() as tmp:
        for get in [lambda: _apt_download(Path(tmp))] + [lambda u=u: _url_download(u) for u in URLS]:
            got = get()
            if got is not None and hashlib.sha256(got).hexdigest() == SHA256:
                deb = got
                break
    if deb is None:
        print(f"fetch_tcmalloc: could not fetch {DEB} (apt-get download, {URLS[0]}) with SHA-256 {SHA256}: "
              "skipped; the library runs on the system malloc (9-24 % more CPU)", file=sys.stderr)
        return None
    with tarfile.open(fileobj=io.BytesIO(_data_tar(deb))) as tar:
        lib = tar.extractfile(MEMBER).read()
        copyright_ = tar.extractfile("./usr/share/doc/libtcmalloc-minimal4/copyright").read()
    dest.mkdir(parents=True, exist_ok=True)
    (dest / "libtcmalloc_minimal.copyright").write_bytes(copyright_)
    tmp_path = dest / f".{LIB}.tmp{os.getpid()}"
    tmp_path.write_bytes(lib)
    tmp_path.chmod(0o755)
    os.replace(tmp_path, target)
    print(f"fetch_tcmalloc: installed {target} (gperftools {VERSION})", file=sys.stderr)
    return target


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(f"usage: {sys.argv[0]} DEST_FOLDER")
    install(Path(sys.argv[1]))
