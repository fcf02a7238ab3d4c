"""TLS for a run's router beyond loopback: certificates given by the user, or made per run.

Zenoh's TLS link does the work (mutual TLS: the router and every remote node present a
certificate of the run's CA); this module only writes the files and the config sections.  A
certificate folder holds ``ca.pem``, ``cert.pem`` and ``key.pem``.  Per-run certificates are
made with the ``cryptography`` package (``pip install 'platoon[tls]'``): a run CA, the router's
certificate (for the address it listens on) and one client certificate per external node.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
from pathlib import Path

from platoon.errors import UsageError

__all__ = ["check_folder", "client_folder", "client_tls", "make_run_pki", "router_tls"]

_FILES = ("ca.pem", "cert.pem", "key.pem")


def check_folder(folder: str | Path, flag: str = "--tls-dir") -> Path:
    """``folder`` if it holds ca.pem, cert.pem and key.pem; UsageError (one line) otherwise."""
    path = Path(folder)
    missing = [f for f in _FILES if not (path / f).is_file()]
    if missing:
        raise UsageError(f"{flag}: {path} lacks {', '.join(missing)} (it needs ca.pem, cert.pem, key.pem)")
    return path


def _section(folder: str | Path, side: str) -> dict:
    path = check_folder(folder)
    return {
        "root_ca_certificate": str(path / "ca.pem"),
        f"{side}_certificate": str(path / "cert.pem"),
        f"{side}_private_key": str(path / "key.pem"),
        "enable_mtls": True,
    }


def router_tls(folder: str | Path) -> dict:
    """The router's ``transport/link/tls`` section: its certificate, and mutual TLS on."""
    return _section(folder, "listen")


def client_tls(folder: str | Path) -> dict:
    """A node's ``transport/link/tls`` section: the run's CA and the node's own certificate."""
    return _section(folder, "connect")


def client_folder(folder: Path, node: str) -> Path:
    """The certificate folder made for external node ``node`` in a run's auth folder."""
    return folder / f"{node}.tls"


def make_run_pki(folder: Path, router_host: str, clients: list[str]) -> dict[str, Path]:
    """A run CA, the router's certificate for ``router_host`` and one per client, in ``folder``.

    Returns the certificate folders by name (``"router"`` and each client), each with ca.pem,
    cert.pem and key.pem (keys mode 0600).  Valid for two days.
    """
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import NameOID
    except ImportError:
        raise UsageError(
            "TLS certificates per run need the cryptography package: pip install 'platoon[tls]', "
            "or give --tls-dir"
        ) from None
    now = datetime.datetime.now(datetime.UTC)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=2)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "platoon run CA")])
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    ca_pem = ca.public_bytes(serialization.Encoding.PEM)

    def leaf(name: str, host: str | None) -> Path:
        key = ec.generate_private_key(ec.SECP256R1())
        builder = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(ca_name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        )
        if host is not None:
            try:
                san: x509.GeneralName = x509.IPAddress(ipaddress.ip_address(host))
            except ValueError:
                san = x509.DNSName(host)
            builder = builder.add_extension(x509.SubjectAlternativeName([san]), critical=False)
        cert = builder.sign(ca_key, hashes.SHA256())
        out = client_folder(folder, name)
        out.mkdir(parents=True, mode=0o700, exist_ok=True)
        (out / "ca.pem").write_bytes(ca_pem)
        (out / "cert.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        fd = os.open(out / "key.pem", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write(
                key.private_bytes(
                    serialization.Encoding.PEM,
                    serialization.PrivateFormat.PKCS8,
                    serialization.NoEncryption(),
                )
            )
        return out

    made = {"router": leaf("router", router_host)}
    for name in clients:
        made[name] = leaf(name, None)
    return made
