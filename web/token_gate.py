"""A token gate in front of a browser endpoint that binds to loopback: what lets a viewer on
another machine in, and nobody else.

The gate listens where remote browsers reach it (``--listen HOST:PORT``) and forwards HTTP
requests and WebSocket connections to the loopback ``--upstream``. A browser is let in by
opening the gate's URL once with the token, ``http://HOST:PORT/?token=TOKEN``: the gate sets
an HttpOnly, SameSite=Strict cookie and redirects to the same URL without it, so the token
does not stay in the address bar or the history; later requests (and the page's WebSocket)
carry the cookie. Scripts may send ``Authorization: Bearer TOKEN`` instead. Anything else gets
401 and is logged (address, path; never the token). Tokens are compared in constant time.

    python -m web.token_gate --make-token ~/.config/exbody/viewer-token     # once: a new random token (0600)
    python -m web.token_gate --listen 192.168.1.20:8443 --upstream http://127.0.0.1:8080 \\
        --token-file ~/.config/exbody/viewer-token

The viser viewer runs one itself when given a non-loopback ``--host`` and ``--token-file``
(``python -m web.exbody_viser --host 0.0.0.0 --token-file ...``). It is plain HTTP: on a network
you do not trust, put it behind TLS (an SSH tunnel, or a TLS-terminating proxy) so that the
token and the cookie cannot be read off the wire. aiohttp serves and forwards.
"""

from __future__ import annotations

import argparse
import asyncio
import hmac
import ipaddress
import logging
import os
import secrets
import signal
import sys
import threading
from pathlib import Path

log = logging.getLogger("token_gate")

COOKIE = "exbody_token"
# Hop-by-hop headers (RFC 9110 7.6.1) are not forwarded; nor is the gate's own cookie.
HOP = {"connection", "keep-alive", "proxy-authenticate", "proxy-authorization", "te", "trailer",
       "transfer-encoding", "upgrade", "host", "content-length"}


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a name: it may resolve anywhere


def read_token(path: Path) -> str:
    try:
        token = path.read_text().strip()
    except OSError as e:
        raise SystemExit(f"cannot read the token file {path}: {e.strerror}") from None
    if len(token) < 16:
        raise SystemExit(f"{path}: the token is {len(token)} characters; at least 16 are needed "
                         f"(make one with `python -m web.token_gate --make-token {path}`)")
    return token


def make_token(path: Path) -> str:
    token = secrets.token_urlsafe(24)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    return token


class Gate:
    """The gate's aiohttp app, run on its own thread and event loop (``start``/``stop``)."""

    def __init__(self, listen_host: str, listen_port: int, upstream: str, token: str) -> None:
        self.listen_host, self.listen_port = listen_host, listen_port
        self.upstream = upstream.rstrip("/")
        self.token = token
        self.refused = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._runner = None
        self.port = listen_port

    def _allowed(self, request) -> bool:
        got = request.cookies.get(COOKIE, "")
        auth = request.headers.get("Authorization", "")
        if auth.startswith("Bearer "):
            got = auth[len("Bearer "):]
        return hmac.compare_digest(got.encode(), self.token.encode())

    async def _handle(self, request):
        from aiohttp import ClientSession, WSMsgType, web

        offered = request.query.get("token")
        if offered is not None:
            if not hmac.compare_digest(offered.encode(), self.token.encode()):
                return self._refuse(request, "a wrong token")
            # Let in: the cookie, and the same URL without the token.
            query = {k: v for k, v in request.query.items() if k != "token"}
            target = request.rel_url.with_query(query)
            resp = web.HTTPFound(str(target))
            resp.set_cookie(COOKIE, self.token, httponly=True, samesite="Strict", path="/")
            return resp
        if not self._allowed(request):
            return self._refuse(request, "no token")
        url = self.upstream + str(request.rel_url)
        headers = {k: v for k, v in request.headers.items() if k.lower() not in HOP and k.lower() != "cookie"}
        if request.headers.get("Upgrade", "").lower() == "websocket":
            wanted = [p.strip() for p in request.headers.get("Sec-WebSocket-Protocol", "").split(",") if p.strip()]
            client = web.WebSocketResponse(protocols=wanted, max_msg_size=0)
            await client.prepare(request)
            ws_headers = {k: v for k, v in headers.items() if not k.lower().startswith("sec-websocket")}
            async with ClientSession() as s:
                async with s.ws_connect("ws" + url[len("http"):], headers=ws_headers, max_msg_size=0,
                                        protocols=wanted) as upstream:
                    async def pump(src, dst):
                        async for msg in src:
                            if msg.type == WSMsgType.TEXT:
                                await dst.send_str(msg.data)
                            elif msg.type == WSMsgType.BINARY:
                                await dst.send_bytes(msg.data)
                            else:
                                break
                        await dst.close()

                    await asyncio.gather(pump(client, upstream), pump(upstream, client), return_exceptions=True)
            return client
        body = await request.read()
        async with ClientSession(auto_decompress=False) as s:
            async with s.request(request.method, url, headers=headers, data=body or None, allow_redirects=False) as up:
                out = web.StreamResponse(status=up.status,
                                         headers={k: v for k, v in up.headers.items() if k.lower() not in HOP})
                await out.prepare(request)
                async for chunk in up.content.iter_any():
                    await out.write(chunk)
                await out.write_eof()
                return out

    def _refuse(self, request, why: str):
        from aiohttp import web

        self.refused += 1
        log.warning("refused %s %s from %s: %s", request.method, request.path, request.remote, why)
        return web.Response(status=401, text="exbody viewer: this address needs the viewer token. Open the URL "
                                             "you were given (it ends in ?token=...), or ask the operator for one.\n")

    def start(self) -> "Gate":
        self._thread = threading.Thread(target=self._run, name="token-gate", daemon=True)
        self._thread.start()
        self._ready.wait(30)
        if self._error is not None:
            raise SystemExit(f"the token gate could not listen on {self.listen_host}:{self.listen_port}: {self._error}")
        return self

    def _run(self) -> None:
        from aiohttp import web

        self._loop = asyncio.new_event_loop()
        app = web.Application(client_max_size=64 * 1024 * 1024)
        app.router.add_route("*", "/{tail:.*}", self._handle)
        self._runner = web.AppRunner(app, access_log=None)
        try:
            self._loop.run_until_complete(self._runner.setup())
            site = web.TCPSite(self._runner, self.listen_host, self.listen_port)
            self._loop.run_until_complete(site.start())
            self.port = site._server.sockets[0].getsockname()[1]  # the port bound (0: any)
        except OSError as e:
            self._error = e
            self._ready.set()
            return
        self._ready.set()
        self._loop.run_forever()

    def stop(self) -> None:
        if self._loop is None:
            return
        async def down():
            await self._runner.cleanup()
        fut = asyncio.run_coroutine_threadsafe(down(), self._loop)
        try:
            fut.result(10)
        finally:
            self._loop.call_soon_threadsafe(self._loop.stop)
            if self._thread:
                self._thread.join(10)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m web.token_gate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--make-token", type=Path, metavar="FILE", help="write a new random token to FILE (0600) and exit")
    p.add_argument("--listen", default=None, metavar="HOST:PORT", help="where remote browsers reach the gate")
    p.add_argument("--upstream", default=None, metavar="URL", help="the loopback endpoint, e.g. http://127.0.0.1:8080")
    p.add_argument("--token-file", type=Path, default=None)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.make_token:
        make_token(args.make_token)
        print(f"a new viewer token is in {args.make_token} (mode 0600)")
        return 0
    if not (args.listen and args.upstream and args.token_file):
        p.error("--listen, --upstream and --token-file are needed (or --make-token FILE)")
    host, _, port = args.listen.rpartition(":")
    if not port.isdigit():
        p.error("--listen wants HOST:PORT")
    up_host = args.upstream.split("://", 1)[-1].split("/", 1)[0].rpartition(":")[0]
    if not is_loopback(up_host):
        p.error(f"--upstream {args.upstream} is not on loopback: the gate guards loopback endpoints only")
    gate = Gate(host, int(port), args.upstream, read_token(args.token_file)).start()
    print(f"token gate: http://{host}:{gate.port}/?token=<the token in {args.token_file}> -> {args.upstream}", flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    stop.wait()
    gate.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
