"""A run's certificate authority and one key + certificate per role (``cic-swarm certs``), and their checks.

Roles: ``world``, ``herder-0`` … ``herder-N-1``, ``operator`` (the CLI: start, stop, monitoring), ``monitor``
(subscribe only) and ``router``. A certificate's common name *is* its role: Zenoh's access control matches it
(``cert_common_names``, :mod:`cic_swarm.security.acl`). Keys are ECDSA P-256 (PKCS#8 PEM, mode 0600);
certificates are valid for both sides of a link (server and client authentication), because every process of a
run both listens and connects.

A process checks its own files before it opens a session (:func:`load_identity`) and fails with one line
naming the file and the fix — an expired certificate, one of another authority, one of another role, a key
that does not match or that others can read. The same errors on the *remote* side are Zenoh's: the link is
refused during the TLS handshake.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import re
import stat
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from cic_swarm.errors import ConfigError
from cic_swarm.runtime.clock import WallClock
from cic_swarm.transport.keys import validate_run

__all__ = [
    "CA_CERT",
    "MANIFEST",
    "Identity",
    "RunCerts",
    "herder_role",
    "load_identity",
    "make_run_certs",
    "roles",
]

CA_CERT: Final = "ca.crt"
CA_KEY: Final = "ca.key"
MANIFEST: Final = "run.json"
"""What a certificate folder is for: ``{"run": RUN or null, "herders": N, "roles": [...]}``."""
FIXED_ROLES: Final = ("world", "operator", "monitor", "router")
_ROLE_RE: Final = re.compile(r"world|operator|monitor|router|herder-(0|[1-9][0-9]{0,4})")
MAX_DAYS: Final = 3650


def _utc_now() -> dt.datetime:
    """The wall clock's time, as an aware UTC datetime (certificates are dated in UTC)."""
    return dt.datetime.fromtimestamp(WallClock().wall(), dt.UTC)


def herder_role(i: int) -> str:
    """The role of herder ``i``: ``herder-<i>``."""
    return f"herder-{i}"


def roles(herders: int) -> list[str]:
    """Every role of a run of ``herders`` herders, in a fixed order."""
    return ["world", *(herder_role(i) for i in range(herders)), "operator", "monitor", "router"]


@dataclass(frozen=True)
class RunCerts:
    """What ``cic-swarm certs`` wrote."""

    directory: Path
    run: str | None
    herders: int
    roles: tuple[str, ...]
    not_after: dt.datetime


@dataclass(frozen=True)
class Identity:
    """One process's credentials, checked (picklable paths: they cross the spawn of a child).

    ``run`` and ``herders`` come from the folder's manifest: the access control is generated from them."""

    role: str
    ca: str
    cert: str
    key: str
    run: str | None
    herders: int


def _name(common_name: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "cic-swarm"),
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
        ]
    )


def _write(path: Path, data: bytes, mode: int) -> None:
    """Write ``data`` to a file created with ``mode`` (a key is never readable by others, not even briefly)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    os.chmod(path, mode)  # an existing file (--force) keeps its old mode through O_CREAT


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _leaf(
    role: str, ca: x509.Certificate, ca_key: ec.EllipticCurvePrivateKey, start: dt.datetime, end: dt.datetime
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = ec.generate_private_key(ec.SECP256R1())
    names: list[x509.GeneralName] = [
        x509.DNSName(role),
        x509.DNSName("localhost"),
        x509.IPAddress(ipaddress.ip_address("127.0.0.1")),
    ]
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(role))
        .issuer_name(ca.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=True,
                key_cert_sign=False,
                crl_sign=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
            critical=False,
        )
        .add_extension(x509.SubjectAlternativeName(names), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
        )
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


def _authority(
    run: str | None, start: dt.datetime, end: dt.datetime
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = ec.generate_private_key(ec.SECP256R1())
    name = _name(f"cic-swarm CA ({'run ' + run if run else 'any run'})")
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=False,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def make_run_certs(
    directory: Path,
    herders: int,
    *,
    run: str | None = None,
    days: float = 30.0,
    force: bool = False,
    now: dt.datetime | None = None,
) -> RunCerts:
    """Write a run's authority (``ca.crt``, ``ca.key``) and a key and certificate per role into ``directory``.

    Parameters
    ----------
    directory
        Created if missing. Files already there are an error unless ``force``.
    herders
        N: roles ``herder-0`` … ``herder-N-1`` are made.
    run
        The run id the access control is for (``None``: any run id).
    days
        Validity of every certificate from ``now`` (a negative value makes expired ones, for tests).
    now
        The issue time (default: the system's UTC time).

    Raises
    ------
    ConfigError
        On a bad argument, or files that would be overwritten without ``force``.
    """
    if isinstance(herders, bool) or not isinstance(herders, int) or not 1 <= herders <= 10_000:
        raise ConfigError(f"--herders must be an int in [1, 10000], got {herders!r}")
    if run is not None:
        validate_run(run)
    if not -MAX_DAYS <= days <= MAX_DAYS or days == 0:
        raise ConfigError(f"--days must be non-zero and at most {MAX_DAYS} in magnitude, got {days!r}")
    issued = now if now is not None else _utc_now()
    start, end = (issued - dt.timedelta(minutes=5), issued + dt.timedelta(days=days))
    if days < 0:
        start, end = issued + dt.timedelta(days=2 * days), issued + dt.timedelta(days=days)
    all_roles = roles(herders)
    files = [CA_CERT, CA_KEY, MANIFEST, *(f"{r}.{ext}" for r in all_roles for ext in ("crt", "key"))]
    if directory.exists() and not directory.is_dir():
        raise ConfigError(f"certs: {directory} exists and is not a directory")
    existing = [f for f in files if (directory / f).exists()]
    if existing and not force:
        raise ConfigError(
            f"certs: {directory} already holds {', '.join(existing[:3])}{' …' if len(existing) > 3 else ''}; "
            "give --force to replace them (the old certificates stop working together with the new ones)"
        )
    directory.mkdir(parents=True, exist_ok=True)
    ca_key, ca = _authority(run, start, end)
    _write(directory / CA_KEY, _key_pem(ca_key), 0o600)
    _write(directory / CA_CERT, ca.public_bytes(serialization.Encoding.PEM), 0o644)
    for role in all_roles:
        key, cert = _leaf(role, ca, ca_key, start, end)
        _write(directory / f"{role}.key", _key_pem(key), 0o600)
        _write(directory / f"{role}.crt", cert.public_bytes(serialization.Encoding.PEM), 0o644)
    manifest = {"run": run, "herders": herders, "roles": all_roles, "not_after": end.isoformat()}
    _write(directory / MANIFEST, (json.dumps(manifest, indent=2) + "\n").encode(), 0o644)
    return RunCerts(directory, run, herders, tuple(all_roles), end)


def _manifest(directory: Path) -> tuple[str | None, int]:
    path = directory / MANIFEST
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        run, herders = data["run"], data["herders"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(
            f"--tls {directory}: no readable {MANIFEST} ({exc.__class__.__name__}); make the folder with "
            f"`cic-swarm certs {directory} --herders N`"
        ) from None
    if run is not None:
        validate_run(run)
    if isinstance(herders, bool) or not isinstance(herders, int) or herders < 1:
        raise ConfigError(f"--tls {directory}: {MANIFEST} has a bad 'herders' value {herders!r}")
    return run, herders


def _load_cert(path: Path) -> x509.Certificate:
    try:
        return x509.load_pem_x509_certificate(path.read_bytes())
    except OSError as exc:
        raise ConfigError(f"certificate {path}: cannot read it ({exc.strerror or exc})") from None
    except ValueError:
        raise ConfigError(f"certificate {path}: not a PEM certificate") from None


def _common_name(cert: x509.Certificate) -> str:
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(names[0].value) if names else ""


def _check_key_file(path: Path, cert: x509.Certificate) -> None:
    try:
        mode = path.stat().st_mode
        key = serialization.load_pem_private_key(path.read_bytes(), password=None)
    except OSError as exc:
        raise ConfigError(f"key {path}: cannot read it ({exc.strerror or exc})") from None
    except (ValueError, TypeError):
        raise ConfigError(f"key {path}: not an unencrypted PEM private key") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ConfigError(
            f"key {path} is readable by others (mode {stat.S_IMODE(mode):04o}): chmod 600 {path}"
        )
    ours = key.public_key().public_bytes(
        serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    )
    theirs = cert.public_key().public_bytes(
        serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    )
    if ours != theirs:
        raise ConfigError(f"key {path} does not belong to its certificate {path.with_suffix('.crt')}")


def check_certificate(
    cert_path: Path, ca_path: Path, role: str, now: dt.datetime | None = None
) -> x509.Certificate:
    """The certificate at ``cert_path``, checked: issued by the authority at ``ca_path``, valid at ``now``,
    and of ``role`` (its common name). Raises :class:`ConfigError` saying which and what to do."""
    ca, cert = _load_cert(ca_path), _load_cert(cert_path)
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        raise ConfigError(
            f"certificate {cert_path} was not issued by the authority {ca_path} (another run's?): "
            "use the certificates of one `cic-swarm certs` folder"
        ) from None
    at = now if now is not None else _utc_now()
    for what, c in (("certificate", cert), ("authority", ca)):
        path = cert_path if c is cert else ca_path
        if at > c.not_valid_after_utc:
            raise ConfigError(
                f"{what} {path} expired on {c.not_valid_after_utc:%Y-%m-%d %H:%M} UTC: make new ones "
                "with `cic-swarm certs DIR --herders N --force`"
            )
        if at < c.not_valid_before_utc:
            raise ConfigError(
                f"{what} {path} is not valid before {c.not_valid_before_utc:%Y-%m-%d %H:%M} UTC "
                "(is this machine's clock right?)"
            )
    cn = _common_name(cert)
    if cn != role:
        raise ConfigError(f"certificate {cert_path} is for the role {cn!r}, not {role!r}")
    return cert


def load_identity(directory: Path, role: str, now: dt.datetime | None = None) -> Identity:
    """The checked credentials of ``role`` in a ``cic-swarm certs`` folder (see the module docstring).

    Raises
    ------
    ConfigError
        If the folder, the role or any file is wrong (the message names the file and the fix).
    """
    if not _ROLE_RE.fullmatch(role):
        raise ConfigError(f"unknown role {role!r}: one of world, herder-<i>, operator, monitor, router")
    if not directory.is_dir():
        raise ConfigError(f"--tls {directory}: no such folder (make it with `cic-swarm certs`)")
    run, herders = _manifest(directory)
    if role.startswith("herder-") and int(role.split("-")[1]) >= herders:
        raise ConfigError(
            f"--tls {directory}: the folder has certificates for herders 0 … {herders - 1}, not {role}"
        )
    ca, cert, key = directory / CA_CERT, directory / f"{role}.crt", directory / f"{role}.key"
    parsed = check_certificate(cert, ca, role, now)
    _check_key_file(key, parsed)
    return Identity(role, str(ca.resolve()), str(cert.resolve()), str(key.resolve()), run, herders)


def folder_roles(directory: Path) -> Sequence[str]:
    """The roles a certificate folder was made for (from its manifest)."""
    _run, herders = _manifest(directory)
    return roles(herders)
