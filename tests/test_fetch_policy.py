"""policies/tools/fetch_policy.py against a real HTTP server on 127.0.0.1 serving a fake payload
(a test entry in place of the TWIST2 one), and on the CLI (exit codes, one line, no traceback).
"""

from __future__ import annotations

import dataclasses
import hashlib
import http.server
import importlib.util
import os
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TOOL = REPO / "policies" / "tools" / "fetch_policy.py"
SHARED_TWIST2 = REPO.parent / "shared" / "data" / "policies" / "twist2"

_spec = importlib.util.spec_from_file_location("fetch_policy", TOOL)
fp = importlib.util.module_from_spec(_spec)
sys.modules["fetch_policy"] = fp
_spec.loader.exec_module(fp)

PAYLOAD = bytes(range(256)) * 1000 + b"tail"   # 256,004 bytes: several reads
LICENSE_TEXT = b"MIT License\n\nCopyright (c) test\n"
COMMIT_PREFIX = "/owner/repo/0123abcd"
FILE_PATH = "ckpts/fake.onnx"


def entry(payload: bytes = PAYLOAD) -> "fp.Policy":
    return fp.Policy(
        name="fake",
        title="fake tracker",
        filename="fake.onnx",
        sha256=hashlib.sha256(payload).hexdigest(),
        size=len(payload),
        base_url="http://127.0.0.1:9/never-used",
        url_path=FILE_PATH,
        license="MIT, test",
    )


class Server:
    """routes: path -> (status, body, Content-Length: None for len(body), -1 for none);
    records the requested paths."""

    def __init__(self):
        self.routes: dict[str, tuple[int, bytes, int | None]] = {}
        self.requests: list[str] = []
        outer = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self):
                outer.requests.append(self.path)
                status, body, length = outer.routes.get(self.path, (404, b"not found", None))
                self.send_response(status)
                if length != -1:
                    self.send_header("Content-Length", str(len(body) if length is None else length))
                self.end_headers()
                try:
                    self.wfile.write(body)
                    self.wfile.flush()
                except OSError:
                    pass
                self.close_connection = True

            def log_message(self, *args):
                pass

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.base_url = f"http://127.0.0.1:{self.httpd.server_address[1]}{COMMIT_PREFIX}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, args=(0.05,), daemon=True)
        self.thread.start()

    def serve(self, path: str, body: bytes, status: int = 200, length: int | None = None):
        self.routes[f"{COMMIT_PREFIX}/{path}"] = (status, body, length)

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def server():
    s = Server()
    yield s
    s.close()


@pytest.fixture(autouse=True)
def no_env_base_url(monkeypatch):
    monkeypatch.delenv("EXBODY_FETCH_BASE_URL", raising=False)


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]   # closed on exit: nothing listens there


def leftovers(dest: Path) -> list[str]:
    return sorted(p.name for p in dest.iterdir()) if dest.exists() else []


def run_cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    full_env = {k: v for k, v in os.environ.items() if k != "EXBODY_FETCH_BASE_URL"}
    full_env.update(env or {})
    return subprocess.run([sys.executable, str(TOOL), *args], capture_output=True, text=True,
                          timeout=60, env=full_env)


def test_good_download_lands_with_license_and_no_temp_file(server, tmp_path):
    server.serve(FILE_PATH, PAYLOAD)
    server.serve("LICENSE", LICENSE_TEXT)
    dest = tmp_path / "dest"
    path = fp.fetch(entry(), dest, tmp_path / "no_shared", base_url=server.base_url)
    assert path == dest / "fake.onnx"
    assert path.read_bytes() == PAYLOAD and not path.is_symlink()
    assert (dest / "LICENSE").read_bytes() == LICENSE_TEXT
    assert leftovers(dest) == ["LICENSE", "fake.onnx"]   # no .part file
    assert server.requests == [f"{COMMIT_PREFIX}/{FILE_PATH}", f"{COMMIT_PREFIX}/LICENSE"]


def test_progress_bar_on_a_tty(server, tmp_path, capsys):
    server.serve(FILE_PATH, PAYLOAD)
    server.serve("LICENSE", LICENSE_TEXT)
    fp.fetch(entry(), tmp_path / "dest", tmp_path / "no_shared", base_url=server.base_url, progress=True)
    err = capsys.readouterr().err
    assert "fake.onnx [" in err and "100%" in err and "0.3/0.3 MB" in err


def test_license_failure_only_warns(server, tmp_path, capsys):
    server.serve(FILE_PATH, PAYLOAD)   # no LICENSE route: 404
    dest = tmp_path / "dest"
    path = fp.fetch(entry(), dest, tmp_path / "no_shared", base_url=server.base_url)
    assert path.read_bytes() == PAYLOAD
    assert leftovers(dest) == ["fake.onnx"]
    assert "could not download the LICENSE" in capsys.readouterr().err


def test_wrong_sha_fails_naming_both_and_leaves_no_file(server, tmp_path):
    bad = bytearray(PAYLOAD)
    bad[1000] ^= 0xFF
    server.serve(FILE_PATH, bytes(bad))
    dest = tmp_path / "dest"
    with pytest.raises(fp.FetchError) as err:
        fp.fetch(entry(), dest, tmp_path / "no_shared", base_url=server.base_url)
    msg = str(err.value)
    assert err.value.code == fp.EXIT_MISMATCH
    assert "sha256 mismatch" in msg
    assert entry().sha256 in msg and hashlib.sha256(bad).hexdigest() in msg
    assert "\n" not in msg and "reference_pd" in msg
    assert leftovers(dest) == []


def test_wrong_size_fails_and_leaves_no_file(server, tmp_path):
    server.serve(FILE_PATH, PAYLOAD + b"extra")
    dest = tmp_path / "dest"
    with pytest.raises(fp.FetchError) as err:
        fp.fetch(entry(), dest, tmp_path / "no_shared", base_url=server.base_url)
    assert err.value.code == fp.EXIT_MISMATCH
    assert f"expected {len(PAYLOAD)} bytes" in str(err.value) and str(len(PAYLOAD) + 5) in str(err.value)
    assert leftovers(dest) == []


def test_overlong_body_without_content_length_fails(server, tmp_path):
    server.serve(FILE_PATH, PAYLOAD * 2, length=-1)   # read until the server closes
    dest = tmp_path / "dest"
    with pytest.raises(fp.FetchError) as err:
        fp.fetch(entry(), dest, tmp_path / "no_shared", base_url=server.base_url)
    assert err.value.code == fp.EXIT_MISMATCH
    assert f"expected {len(PAYLOAD)} bytes, got more" in str(err.value)
    assert leftovers(dest) == []


def test_truncated_response_fails_cleanly(server, tmp_path):
    # Content-Length says the full size, the body stops halfway, then the server closes.
    server.serve(FILE_PATH, PAYLOAD[: len(PAYLOAD) // 2], length=len(PAYLOAD))
    dest = tmp_path / "dest"
    with pytest.raises(fp.FetchError) as err:
        fp.fetch(entry(), dest, tmp_path / "no_shared", base_url=server.base_url)
    assert err.value.code == fp.EXIT_UNAVAILABLE
    msg = str(err.value)
    assert msg.startswith("could not download fake tracker from ")
    assert f"connection closed after {len(PAYLOAD) // 2} of {len(PAYLOAD)} bytes" in msg
    assert leftovers(dest) == []


def test_stale_destination_is_replaced(server, tmp_path):
    server.serve(FILE_PATH, PAYLOAD)
    server.serve("LICENSE", LICENSE_TEXT)
    dest = tmp_path / "dest"
    dest.mkdir()
    (dest / "fake.onnx").write_bytes(b"old version")
    fp.fetch(entry(), dest, tmp_path / "no_shared", base_url=server.base_url)
    assert (dest / "fake.onnx").read_bytes() == PAYLOAD
    assert leftovers(dest) == ["LICENSE", "fake.onnx"]


def test_existing_correct_file_is_not_downloaded_again(server, tmp_path):
    server.serve(FILE_PATH, PAYLOAD)
    server.serve("LICENSE", LICENSE_TEXT)
    dest = tmp_path / "dest"
    dest.mkdir()
    (dest / "fake.onnx").write_bytes(PAYLOAD)
    (dest / "LICENSE").write_bytes(LICENSE_TEXT)
    before = (dest / "fake.onnx").stat().st_mtime_ns
    assert fp.fetch(entry(), dest, tmp_path / "no_shared", base_url=server.base_url) == dest / "fake.onnx"
    assert server.requests == []
    assert (dest / "fake.onnx").stat().st_mtime_ns == before


def make_shared(tmp_path: Path, payload: bytes = PAYLOAD) -> Path:
    shared = tmp_path / "shared" / "data" / "policies" / "fake"
    shared.mkdir(parents=True)
    (shared / "fake.onnx").write_bytes(payload)
    (shared / "LICENSE").write_bytes(LICENSE_TEXT)
    return shared


def test_shared_copy_is_symlinked_without_network(server, tmp_path):
    shared = make_shared(tmp_path)
    dest = tmp_path / "repo" / "policies" / "third_party" / "fake"
    path = fp.fetch(entry(), dest, shared, base_url=server.base_url)
    assert path.is_symlink() and not os.path.isabs(os.readlink(path))
    assert path.resolve() == (shared / "fake.onnx").resolve()
    assert path.read_bytes() == PAYLOAD
    assert (dest / "LICENSE").read_bytes() == LICENSE_TEXT
    assert leftovers(dest) == ["LICENSE", "fake.onnx"]
    assert server.requests == []
    # offline too, and a second run finds it in place
    assert fp.fetch(entry(), dest, shared, offline=True) == path


def test_shared_copy_is_copied_where_symlinks_fail(server, tmp_path, monkeypatch):
    shared = make_shared(tmp_path)
    dest = tmp_path / "dest"

    def no_symlink(*args, **kwargs):
        raise OSError("symlinks not supported here")

    monkeypatch.setattr(fp.os, "symlink", no_symlink)
    path = fp.fetch(entry(), dest, shared, offline=True)
    assert not path.is_symlink() and path.read_bytes() == PAYLOAD
    assert (dest / "LICENSE").read_bytes() == LICENSE_TEXT
    assert leftovers(dest) == ["LICENSE", "fake.onnx"]


def test_bad_shared_copy_is_ignored_and_downloaded(server, tmp_path, capsys):
    shared = make_shared(tmp_path, payload=b"not the pinned file")
    server.serve(FILE_PATH, PAYLOAD)
    dest = tmp_path / "dest"
    path = fp.fetch(entry(), dest, shared, base_url=server.base_url)
    assert path.read_bytes() == PAYLOAD and not path.is_symlink()
    assert (dest / "LICENSE").read_bytes() == LICENSE_TEXT   # the shared LICENSE still serves
    assert server.requests == [f"{COMMIT_PREFIX}/{FILE_PATH}"]
    assert "ignoring" in capsys.readouterr().err


def test_offline_without_a_copy_fails(server, tmp_path):
    with pytest.raises(fp.FetchError) as err:
        fp.fetch(entry(), tmp_path / "dest", tmp_path / "no_shared", base_url=server.base_url, offline=True)
    assert err.value.code == fp.EXIT_UNAVAILABLE and "offline" in str(err.value)
    assert server.requests == []


def test_read_timeout_fails_cleanly(tmp_path):
    with socket.socket() as listener:   # accepts (backlog) but never answers
        listener.bind(("127.0.0.1", 0))
        listener.listen(1)
        base = f"http://127.0.0.1:{listener.getsockname()[1]}"
        with pytest.raises(fp.FetchError) as err:
            fp.fetch(entry(), tmp_path / "dest", tmp_path / "no_shared", base_url=base, timeout=0.5)
    assert err.value.code == fp.EXIT_UNAVAILABLE
    assert "timed out after 0.5 s" in str(err.value)
    assert leftovers(tmp_path / "dest") == []


# --- the CLI with the real twist2 entry (only its URL prefix redirected) ---


def assert_one_line_exit_3(proc: subprocess.CompletedProcess, url: str, reason: str, dest: Path):
    assert proc.returncode == 3, proc.stderr
    assert proc.stdout == ""
    lines = [l for l in proc.stderr.splitlines() if not l.startswith("fetch_policy: ")]
    assert lines == [
        f"could not download TWIST2 tracker from {url}: {reason}; the demo runs reference_pd instead; "
        f"put the file at {dest / 'twist2_1017_20k.onnx'} by hand to use it"
    ], proc.stderr
    assert "Traceback" not in proc.stderr
    assert leftovers(dest) == []


def test_cli_404_exits_3_with_one_line(server, tmp_path):
    dest = tmp_path / "dest"
    proc = run_cli("twist2", "--dest", str(dest), "--shared", str(tmp_path / "no_shared"),
                   "--base-url", server.base_url)
    url = f"{server.base_url}/assets/ckpts/twist2_1017_20k.onnx"
    assert_one_line_exit_3(proc, url, "HTTP 404 Not Found", dest)
    assert server.requests == [f"{COMMIT_PREFIX}/assets/ckpts/twist2_1017_20k.onnx"]


def test_cli_closed_port_exits_3_with_one_line_via_env(tmp_path):
    dest = tmp_path / "dest"
    base = f"http://127.0.0.1:{closed_port()}/x"
    proc = run_cli("twist2", "--dest", str(dest), "--shared", str(tmp_path / "no_shared"),
                   env={"EXBODY_FETCH_BASE_URL": base})
    assert_one_line_exit_3(proc, f"{base}/assets/ckpts/twist2_1017_20k.onnx", "Connection refused", dest)


def test_cli_base_url_flag_beats_env(server, tmp_path):
    dest = tmp_path / "dest"
    proc = run_cli("twist2", "--dest", str(dest), "--shared", str(tmp_path / "no_shared"),
                   "--base-url", server.base_url, env={"EXBODY_FETCH_BASE_URL": "http://127.0.0.1:9/y"})
    assert proc.returncode == 3 and server.requests, proc.stderr


def test_cli_unknown_policy_is_a_usage_error(tmp_path):
    proc = run_cli("nope", "--dest", str(tmp_path / "dest"))
    assert proc.returncode == 2 and "invalid choice" in proc.stderr


@pytest.mark.skipif(not (SHARED_TWIST2 / "twist2_1017_20k.onnx").is_file(),
                    reason="../shared/data/policies/twist2 is absent")
def test_cli_real_twist2_from_shared_offline(tmp_path):
    dest = tmp_path / "third_party" / "twist2"
    proc = run_cli("twist2", "--dest", str(dest), "--offline")
    assert proc.returncode == 0, proc.stderr
    path = dest / "twist2_1017_20k.onnx"
    assert proc.stdout.strip() == str(path)
    assert path.stat().st_size == 3_184_908
    assert (dest / "LICENSE").read_text().startswith("MIT License")
    again = run_cli("twist2", "--dest", str(dest), "--offline")
    assert again.returncode == 0 and again.stdout.strip() == str(path) and again.stderr == ""
