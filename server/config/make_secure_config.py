#!/usr/bin/env python3
"""Makes what a server on a shared network needs: TLS certificates, one password per role,
the server's zenoh config with access control, and a client config per role.

    python server/config/make_secure_config.py [--out DIR] [--prefix exbody]
        [--host localhost] [--ip 127.0.0.1] [--listen tls/127.0.0.1:7447] [--days 365]

Default DIR: ``~/.config/exbody/secure``. Nothing here is ever committed (keys, passwords).
Needs the ``openssl`` command. Writes, in DIR:

- ``ca.pem`` / ``ca-key.pem``: a private certificate authority (EC P-256);
- ``server.pem`` / ``server-key.pem``: the server's certificate for ``--host`` and ``--ip``;
- ``credentials.txt``: ``user:password`` lines, the server's user/password dictionary;
- ``server.json5``: listen on TLS only, user/password authentication, access control with
  ``default_permission: deny`` and three roles:
  - ``operator``: everything (motion, human and velocity sources, the control key with
    ``estop``/``release``/``shutdown``, the twin state, session info);
  - ``source``: publishes motion frames, human pose frames and velocity commands (not the
    control key), reads the twin state and session info;
  - ``viewer``: reads the twin state and session info, publishes nothing;
- ``client-<role>.json5``: a client config for that role (CA, user, password, the endpoint):
  ``exbody serve --config DIR/server.json5``, ``python motion_sources/builtin_source.py
  --zenoh-config DIR/client-source.json5``, ``python -m web.exbody_viser --config
  DIR/client-viewer.json5``.

The access rules are by key: a role that may not put on ``<prefix>/control`` cannot send any
control (viewers are read-only; their E-stop buttons need the operator config). The server
still checks that a frame's source names its key, and bounds the number of sources.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import subprocess
import sys
from pathlib import Path

ROLES = ("operator", "source", "viewer")


def run(*cmd: str, cwd: Path) -> None:
    r = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stderr.strip()}")


def make_certs(out: Path, host: str, ip: str, days: int) -> None:
    """A CA and a server certificate signed by it, names in the subjectAltName."""
    if not shutil.which("openssl"):
        raise SystemExit("the openssl command is needed (Debian: apt-get install openssl)")
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    run("openssl", "req", "-x509", *ec, "-keyout", "ca-key.pem", "-out", "ca.pem", "-days", str(days),
        "-subj", "/CN=exbody test CA", cwd=out)
    run("openssl", "req", *ec, "-keyout", "server-key.pem", "-out", "server.csr", "-subj", f"/CN={host}", cwd=out)
    (out / "server.ext").write_text(
        f"subjectAltName=DNS:{host},IP:{ip}\nbasicConstraints=CA:FALSE\n"
        "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n")
    run("openssl", "x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca-key.pem", "-CAcreateserial",
        "-out", "server.pem", "-days", str(days), "-extfile", "server.ext", cwd=out)
    for tmp in ("server.csr", "server.ext", "ca.srl"):
        (out / tmp).unlink(missing_ok=True)
    for key in ("ca-key.pem", "server-key.pem"):
        os.chmod(out / key, 0o600)


def access_control(prefix: str) -> dict:
    """Default deny; what each role may do, by key (both directions of each exchange)."""
    sources = [f"{prefix}/motion/*", f"{prefix}/human/*", f"{prefix}/cmd_vel/*"]
    control = [f"{prefix}/control"]
    state = [f"{prefix}/twin/state"]
    info = [f"{prefix}/session/info"]

    def rule(id_: str, flows: list[str], messages: list[str], keys: list[str]) -> dict:
        return {"id": id_, "permission": "allow", "flows": flows, "messages": messages, "key_exprs": keys}

    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            # A publisher's frames come in; the server's subscriptions go out so they reach it.
            rule("publish sources", ["ingress"], ["put"], sources),
            rule("route sources", ["egress"], ["declare_subscriber"], sources),
            rule("publish control", ["ingress"], ["put"], control),
            rule("route control", ["egress"], ["declare_subscriber"], control),
            rule("watch state", ["ingress"], ["declare_subscriber"], state),
            rule("send state", ["egress"], ["put"], state),
            rule("ask info", ["ingress"], ["query"], info),
            rule("answer info", ["egress"], ["reply", "declare_queryable"], info),
        ],
        "subjects": [{"id": role, "usernames": [role]} for role in ROLES],
        "policies": [
            {"id": "operators", "subjects": ["operator"], "rules": [
                "publish sources", "route sources", "publish control", "route control",
                "watch state", "send state", "ask info", "answer info"]},
            {"id": "sources", "subjects": ["source"], "rules": [
                "publish sources", "route sources", "watch state", "send state", "ask info", "answer info"]},
            {"id": "viewers", "subjects": ["viewer"], "rules": ["watch state", "send state", "ask info", "answer info"]},
        ],
    }


def server_config(out: Path, listen: str, prefix: str) -> dict:
    return {
        "mode": "peer",
        "listen": {"endpoints": [listen]},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {
                "tls": {
                    "listen_private_key": str(out / "server-key.pem"),
                    "listen_certificate": str(out / "server.pem"),
                    "root_ca_certificate": str(out / "ca.pem"),
                },
            },
            "auth": {"usrpwd": {"dictionary_file": str(out / "credentials.txt")}},
        },
        "access_control": access_control(prefix),
    }


def client_config(out: Path, endpoint: str, user: str, password: str) -> dict:
    return {
        "mode": "peer",
        "connect": {"endpoints": [endpoint]},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"tls": {"root_ca_certificate": str(out / "ca.pem"), "verify_name_on_connect": True}},
            "auth": {"usrpwd": {"user": user, "password": password}},
        },
    }


def write_json(path: Path, value: dict, private: bool = False) -> None:
    path.write_text("// Made by server/config/make_secure_config.py; never commit it.\n" + json.dumps(value, indent=2) + "\n")
    if private:
        os.chmod(path, 0o600)


def make(out: Path, prefix: str, host: str, ip: str, listen: str, days: int) -> dict[str, str]:
    """Writes everything into ``out``; returns the passwords by role."""
    out.mkdir(parents=True, exist_ok=True)
    make_certs(out, host, ip, days)
    passwords = {role: secrets.token_urlsafe(18) for role in ROLES}
    (out / "credentials.txt").write_text("".join(f"{r}:{p}\n" for r, p in passwords.items()))
    os.chmod(out / "credentials.txt", 0o600)
    write_json(out / "server.json5", server_config(out, listen, prefix))
    port = listen.rsplit(":", 1)[-1]
    for role, pw in passwords.items():
        write_json(out / f"client-{role}.json5", client_config(out, f"tls/{host}:{port}", role, pw), private=True)
    return passwords


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", type=Path, default=Path.home() / ".config" / "exbody" / "secure")
    p.add_argument("--prefix", default="exbody")
    p.add_argument("--host", default="localhost", help="the name clients connect to (in the certificate)")
    p.add_argument("--ip", default="127.0.0.1", help="the address in the certificate")
    p.add_argument("--listen", default="tls/127.0.0.1:7447", help="the server's endpoint")
    p.add_argument("--days", type=int, default=365)
    a = p.parse_args(argv)
    if not a.listen.startswith("tls/"):
        p.error("--listen must be a tls/ endpoint")
    make(a.out, a.prefix, a.host, a.ip, a.listen, a.days)
    print(f"wrote certificates, credentials and configs to {a.out}")
    print(f"  server:  exbody serve --config {a.out / 'server.json5'}")
    print(f"  source:  python motion_sources/builtin_source.py --zenoh-config {a.out / 'client-source.json5'}")
    print(f"  viewer:  python -m web.exbody_viser --config {a.out / 'client-viewer.json5'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
