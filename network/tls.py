"""TLS across machines: a test CA and server certificate, and the matching config fragments.

:func:`make_test_ca` makes a self-signed CA and a server certificate (with the ``openssl``
command; the ``cryptography`` package is not installed here); :func:`tls_listen_config` (a
router on a ``tls/`` endpoint) and :func:`tls_connect_config` (a client that trusts only that
CA) are the config fragments, to add to those of network/security.py (who may join a run).
"""

from __future__ import annotations

import dataclasses
import ipaddress
import json
import os
import subprocess
from collections.abc import Iterable
from pathlib import Path

from testudo.model.errors import EndpointError
from testudo.network.security import Fragment


@dataclasses.dataclass(frozen=True)
class TestCA:
    """A self-signed CA and a server certificate for localhost / 127.0.0.1 (and `hosts`)."""

    __test__ = False  # not a pytest test class, despite the name

    ca_certificate: Path
    server_key: Path
    server_certificate: Path


def _openssl(*args: str, cwd: Path) -> None:
    try:
        subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, text=True)
    except FileNotFoundError:
        raise EndpointError("TLS: the openssl command is not installed") from None
    except subprocess.CalledProcessError as exc:
        err = exc.stderr.strip().splitlines()[-1:] or ["?"]
        raise EndpointError(f"TLS: openssl {args[0]} failed: {err[0]}") from None


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


def make_test_ca(directory: str | Path, *, hosts: Iterable[str] = (), days: int = 30) -> TestCA:
    """Create ca.pem, server.key and server.pem in `directory` (P-256 keys, files 0600 keys).

    The server certificate names localhost and 127.0.0.1, plus `hosts` (DNS names or IPv4
    addresses) for a router reached across machines.
    """
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")
    _openssl(
        "req",
        "-x509",
        *ec,
        "-keyout",
        "ca.key",
        "-out",
        "ca.pem",
        "-days",
        str(days),
        "-subj",
        "/CN=testudo test CA",
        "-addext",
        "basicConstraints=critical,CA:TRUE",
        "-addext",
        "keyUsage=critical,keyCertSign,cRLSign",
        cwd=d,
    )
    csr = ("-keyout", "server.key", "-out", "server.csr", "-subj", "/CN=localhost")
    _openssl("req", *ec, *csr, cwd=d)
    alt = ["DNS:localhost", "IP:127.0.0.1"]
    for h in hosts:
        alt.append(f"IP:{h}" if _is_ip(h) else f"DNS:{h}")
    (d / "server.ext").write_text(
        f"subjectAltName={','.join(alt)}\nbasicConstraints=CA:FALSE\n"
        "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n"
    )
    _openssl(
        "x509",
        "-req",
        "-in",
        "server.csr",
        "-CA",
        "ca.pem",
        "-CAkey",
        "ca.key",
        "-CAcreateserial",
        "-out",
        "server.pem",
        "-days",
        str(days),
        "-extfile",
        "server.ext",
        cwd=d,
    )
    for key in ("ca.key", "server.key"):
        os.chmod(d / key, 0o600)
    return TestCA(d / "ca.pem", d / "server.key", d / "server.pem")


def tls_listen_config(ca: TestCA) -> Fragment:
    """Config fragment for a router listening on a `tls/HOST:PORT` endpoint."""
    return (
        ("transport/link/tls/listen_private_key", json.dumps(str(ca.server_key))),
        ("transport/link/tls/listen_certificate", json.dumps(str(ca.server_certificate))),
    )


def tls_connect_config(ca_certificate: str | Path) -> Fragment:
    """Config fragment for a client that trusts only `ca_certificate` on `tls/...` endpoints."""
    return (("transport/link/tls/root_ca_certificate", json.dumps(str(ca_certificate))),)
