#!/usr/bin/env python3
"""Puts a third-party policy ONNX (never committed) where the demo looks for it.

    fetch_policy.py twist2 [--dest DIR] [--shared DIR] [--base-url URL] [--offline]

Default destination: `policies/third_party/<name>/` (git-ignored). In order:

  1. the destination already holds the file with the right sha256: nothing to do;
  2. the shared data folder (`../shared/data/policies/<name>/`, or `--shared DIR`) holds it
     with the right sha256: symlink it (copy where symlinks fail), and its LICENSE;
  3. otherwise download it from the upstream commit it is pinned to (`--base-url URL` or
     `EXBODY_FETCH_BASE_URL` replace the upstream prefix), into a temporary file next to
     the destination, check size and sha256, then rename it into place; then its LICENSE
     (a LICENSE that fails to download only warns). `--offline` stops before this step.

Prints the path on stdout and exits 0 when the file is in place. Exit 3: the file is not
available (offline, HTTP error, connection closed early, timeout); exit 4: the download
completed but its size or sha256 is not the pinned one. Either way one line on stderr.
Standard library only.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import http.client
import os
import shutil
import socket
import sys
import tempfile
import urllib.error
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SHARED_ROOT = REPO.parent / "shared"
TIMEOUT_S = 30.0
CHUNK = 64 * 1024
EXIT_UNAVAILABLE = 3
EXIT_MISMATCH = 4


@dataclasses.dataclass(frozen=True)
class Policy:
    name: str          # CLI name, and the folder under policies/third_party/
    title: str         # for messages
    filename: str
    sha256: str
    size: int          # bytes
    base_url: str      # upstream prefix, pinned to a commit
    url_path: str      # file path under base_url
    license: str       # for messages
    license_path: str = "LICENSE"   # under base_url; written as LICENSE next to the file
    shared_subdir: str = ""         # under ../shared; default data/policies/<name>
    fallback: str = "the demo runs reference_pd instead"

    @property
    def shared_dir(self) -> Path:
        return SHARED_ROOT / (self.shared_subdir or f"data/policies/{self.name}")

    @property
    def default_dest(self) -> Path:
        return REPO / "policies" / "third_party" / self.name


POLICIES = {
    p.name: p
    for p in [
        Policy(
            name="twist2",
            title="TWIST2 tracker",
            filename="twist2_1017_20k.onnx",
            sha256="2d1fb3a31e4e967f70ecfefc3ad1e7b2ac491677068b89f60b565a94e7735061",
            size=3_184_908,
            base_url="https://raw.githubusercontent.com/amazon-far/TWIST2/"
            "d5c7108e9ef82d1b8770e5b692f27a1294f3aa8a",
            url_path="assets/ckpts/twist2_1017_20k.onnx",
            license="MIT, copyright Yanjie Ze",
        ),
    ]
}


class FetchError(Exception):
    """One line for the user, and the exit code."""

    def __init__(self, message: str, code: int = EXIT_UNAVAILABLE):
        super().__init__(message)
        self.code = code


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(CHUNK), b""):
            h.update(block)
    return h.hexdigest()


def is_good(path: Path, entry: Policy) -> bool:
    """The file (or what a symlink points at) exists with the pinned size and sha256."""
    try:
        return path.is_file() and path.stat().st_size == entry.size and sha256_of(path) == entry.sha256
    except OSError:
        return False


def warn(msg: str) -> None:
    print(f"fetch_policy: {msg}", file=sys.stderr)


def _temp_path(dest_dir: Path, name: str) -> Path:
    fd, tmp = tempfile.mkstemp(dir=dest_dir, prefix=f".{name}.", suffix=".part")
    os.close(fd)
    return Path(tmp)


def place_from_shared(src: Path, target: Path) -> str:
    """Symlinks `src` to `target` (relative link), or copies it where symlinks fail.
    Atomic: the link or copy is made under a temporary name, then renamed over `target`."""
    tmp = _temp_path(target.parent, target.name)
    try:
        try:
            tmp.unlink()
            link = os.path.relpath(os.path.realpath(src), os.path.realpath(target.parent))
            os.symlink(link, tmp)
            how = "linked"
        except (OSError, NotImplementedError):
            shutil.copyfile(src, tmp)
            how = "copied"
        os.replace(tmp, target)
        return how
    finally:
        if os.path.lexists(tmp):
            tmp.unlink()


def _reason(exc: BaseException, timeout: float) -> str:
    if isinstance(exc, urllib.error.HTTPError):
        return f"HTTP {exc.code} {exc.reason}".rstrip()
    if isinstance(exc, urllib.error.URLError):
        if not isinstance(exc.reason, BaseException):
            return str(exc.reason)
        exc = exc.reason
    if isinstance(exc, (socket.timeout, TimeoutError)):
        return f"timed out after {timeout:g} s"
    if isinstance(exc, http.client.IncompleteRead):
        return f"connection closed after {len(exc.partial)} bytes"
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    return str(exc) or type(exc).__name__


class Progress:
    """A text bar on stderr, only when stderr is a terminal."""

    def __init__(self, label: str, total: int, enabled: bool | None = None):
        self.label, self.total = label, max(total, 1)
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self.last = -1

    def update(self, done: int) -> None:
        if not self.enabled:
            return
        pct = min(100, done * 100 // self.total)
        if pct == self.last:
            return
        self.last = pct
        filled = pct * 30 // 100
        sys.stderr.write(
            f"\r{self.label} [{'#' * filled}{'.' * (30 - filled)}] {pct:3d}% "
            f"{done / 1e6:.1f}/{self.total / 1e6:.1f} MB"
        )
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled and self.last >= 0:
            sys.stderr.write("\n")
            sys.stderr.flush()


def download(url: str, target: Path, timeout: float, expect_size: int | None = None,
             label: str = "", progress: bool | None = None) -> tuple[int, str]:
    """Downloads `url` to a temporary file next to `target`, renamed over `target` only when
    complete (every byte Content-Length announced; no more than `expect_size`). Returns
    (size, sha256). Raises OSError / urllib / http.client errors on transport failure, and
    FetchError(EXIT_MISMATCH) when the announced or received size exceeds or differs from
    `expect_size`."""
    tmp = _temp_path(target.parent, target.name)
    try:
        req = urllib.request.Request(url, headers={"User-Agent": "exbody-fetch-policy"})
        with urllib.request.urlopen(req, timeout=timeout) as resp, open(tmp, "wb") as out:
            length = resp.headers.get("Content-Length")
            length = int(length) if length and length.isdigit() else None
            if length is not None and expect_size is not None and length != expect_size:
                raise FetchError(f"size mismatch: expected {expect_size} bytes, the server announces {length}",
                                 EXIT_MISMATCH)
            bar = Progress(label or target.name, length or expect_size or 0, progress)
            h, done = hashlib.sha256(), 0
            try:
                while True:
                    block = resp.read(CHUNK)
                    if not block:
                        break
                    done += len(block)
                    if expect_size is not None and done > expect_size:
                        raise FetchError(f"size mismatch: expected {expect_size} bytes, got more", EXIT_MISMATCH)
                    h.update(block)
                    out.write(block)
                    bar.update(done)
            finally:
                bar.close()
            if length is not None and done < length:
                raise ConnectionError(f"connection closed after {done} of {length} bytes")
        os.replace(tmp, target)
        return done, h.hexdigest()
    finally:
        if tmp.exists():
            tmp.unlink()


def ensure_license(entry: Policy, dest_dir: Path, shared_dir: Path, base_url: str,
                   offline: bool, timeout: float) -> None:
    """LICENSE next to the file: from the shared folder, else downloaded. Warns only."""
    target = dest_dir / "LICENSE"
    if target.is_file():
        return
    src = shared_dir / "LICENSE"
    if src.is_file():
        place_from_shared(src, target)
        return
    url = f"{base_url.rstrip('/')}/{entry.license_path}"
    if offline:
        warn(f"no LICENSE next to {entry.filename} (offline); it is {entry.license}: {url}")
        return
    try:
        download(url, target, timeout, progress=False)
    except (OSError, urllib.error.URLError, http.client.HTTPException, FetchError) as exc:
        warn(f"could not download the LICENSE from {url}: {_reason(exc, timeout)}; "
             f"the {entry.title} is {entry.license}")


def fetch(entry: Policy, dest_dir: Path | None = None, shared_dir: Path | None = None,
          base_url: str | None = None, offline: bool = False, timeout: float = TIMEOUT_S,
          progress: bool | None = None) -> Path:
    """Makes `dest_dir/entry.filename` the pinned file (see the module doc); returns its path.
    Raises FetchError with the line to print."""
    dest_dir = Path(dest_dir) if dest_dir is not None else entry.default_dest
    shared_dir = Path(shared_dir) if shared_dir is not None else entry.shared_dir
    base_url = base_url or os.environ.get("EXBODY_FETCH_BASE_URL") or entry.base_url
    target = dest_dir / entry.filename
    hint = f"{entry.fallback}; put the file at {target} by hand to use it"

    # 1. already in place
    if is_good(target, entry):
        ensure_license(entry, dest_dir, shared_dir, base_url, offline, timeout)
        return target
    try:
        dest_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise FetchError(f"cannot create {dest_dir}: {_reason(exc, timeout)}; {hint}")

    # 2. the shared data folder
    src = shared_dir / entry.filename
    if is_good(src, entry):
        try:
            how = place_from_shared(src, target)
        except OSError as exc:
            raise FetchError(f"cannot place {src} at {target}: {_reason(exc, timeout)}; {hint}")
        if not is_good(target, entry):
            raise FetchError(f"{target} does not match after it was {how} from {src}; {hint}")
        warn(f"{how} {target} from {src}")
        ensure_license(entry, dest_dir, shared_dir, base_url, offline, timeout)
        return target
    if src.exists():
        warn(f"ignoring {src}: its size or sha256 is not the pinned one")

    if offline:
        raise FetchError(f"{entry.title} not found at {target} nor in {shared_dir} (offline); {hint}")

    # 3. download
    url = f"{base_url.rstrip('/')}/{entry.url_path}"
    warn(f"downloading {entry.title} ({entry.size / 1e6:.1f} MB, {entry.license}) from {url}")
    try:
        size, digest = download(url, target, timeout, expect_size=entry.size,
                                label=entry.filename, progress=progress)
    except FetchError as exc:
        raise FetchError(f"downloaded {entry.title} from {url} is wrong: {exc}; {hint}", exc.code)
    except (OSError, urllib.error.URLError, http.client.HTTPException) as exc:
        raise FetchError(f"could not download {entry.title} from {url}: {_reason(exc, timeout)}; {hint}")
    if size != entry.size or digest != entry.sha256:
        target.unlink()
        what = (f"size mismatch: expected {entry.size} bytes, got {size}" if size != entry.size
                else f"sha256 mismatch: expected {entry.sha256}, got {digest}")
        raise FetchError(f"downloaded {entry.title} from {url} is wrong ({what}), deleted; {hint}",
                         EXIT_MISMATCH)
    ensure_license(entry, dest_dir, shared_dir, base_url, offline, timeout)
    return target


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("policy", choices=sorted(POLICIES))
    ap.add_argument("--dest", type=Path, help="folder to put it in (default policies/third_party/<policy>)")
    ap.add_argument("--shared", type=Path, help="folder that may hold it (default ../shared/data/policies/<policy>)")
    ap.add_argument("--base-url", help="replaces the upstream URL prefix (also EXBODY_FETCH_BASE_URL)")
    ap.add_argument("--offline", action="store_true", help="no download: only steps 1 and 2")
    ap.add_argument("--timeout", type=float, default=TIMEOUT_S, help="connect/read timeout, seconds (30)")
    args = ap.parse_args(argv)
    try:
        path = fetch(POLICIES[args.policy], args.dest, args.shared, args.base_url, args.offline, args.timeout)
    except FetchError as exc:
        print(exc, file=sys.stderr)
        return exc.code
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
