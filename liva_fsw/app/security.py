"""The secure remote mode: mutual TLS and zenoh access control, made for the user.

``liva-fsw gcs keys DIR`` writes, in one folder:

* ``ca.pem`` (+ ``ca.key``, keep it off the vehicle): a certificate authority of its own;
* ``vehicle.pem``/``vehicle.key``: the daemon's certificate (CN ``liva-vehicle``, the names and
  addresses it is reached by in its subjectAltName);
* ``operator.pem``/``operator.key`` (CN ``liva-operator``) and ``observer.pem``/``observer.key``
  (CN ``liva-observer``): the two identities of a ground station;
* ``vehicle.json5``: the daemon's zenoh config: TLS with client certificates required
  (``enable_mtls``), and access control with ``default_permission = "deny"``: an *observer* may
  subscribe to telemetry, ask ``cmd/status`` and see the liveliness token; an *operator* may also
  send every command; anyone else (no certificate, or one the CA did not sign) is refused by TLS
  before any zenoh message;
* ``operator.json5``/``observer.json5``: the ground station's config for each identity.

On the vehicle: ``[telemetry] secure = "DIR"`` with ``listen = ["tls/0.0.0.0:7447"]`` (and
``allow_remote = true`` to listen beyond loopback).  On the ground:
``liva-fsw gcs --secure DIR --role operator --connect tls/<vehicle>:7447 arm``.

Certificates are made with the ``cryptography`` package (ECDSA P-256, SHA-256).
"""
from __future__ import annotations

import datetime as _dt
import ipaddress
import json
import os
import socket
from pathlib import Path

ROLES = ("operator", "observer")
CN = {"vehicle": "liva-vehicle", "operator": "liva-operator", "observer": "liva-observer"}
VEHICLE_FILE = "vehicle.json5"


class SecurityError(ValueError):
    """A secure folder is missing a file or cannot be made; the message says which."""


def vehicle_config_file(folder: str | Path) -> Path:
    """The daemon's zenoh file of a secure folder (checked: every file it names is there)."""
    d = Path(folder)
    if not d.is_dir():
        raise SecurityError(f"a folder made by `liva-fsw gcs keys {d}` (it does not exist)")
    missing = [f for f in (VEHICLE_FILE, "ca.pem", "vehicle.pem", "vehicle.key") if not (d / f).is_file()]
    if missing:
        raise SecurityError(f"a folder made by `liva-fsw gcs keys` ({', '.join(missing)} missing)")
    return d / VEHICLE_FILE


def role_config_file(folder: str | Path, role: str) -> Path:
    if role not in ROLES:
        raise SecurityError(f"role {role!r}: one of {', '.join(ROLES)}")
    d = Path(folder)
    missing = [f for f in (f"{role}.json5", "ca.pem", f"{role}.pem", f"{role}.key") if not (d / f).is_file()]
    if missing:
        raise SecurityError(f"{d}: not a folder made by `liva-fsw gcs keys` ({', '.join(missing)} missing)")
    return d / f"{role}.json5"


def _tls(d: Path, who: str, side: str) -> dict:
    t = {"root_ca_certificate": str(d / "ca.pem"), "enable_mtls": True,
         f"{side}_private_key": str(d / f"{who}.key"), f"{side}_certificate": str(d / f"{who}.pem")}
    if side == "listen":     # the vehicle also connects out when told to (connect endpoints)
        t.update({"connect_private_key": str(d / f"{who}.key"), "connect_certificate": str(d / f"{who}.pem")})
    return t


def vehicle_zenoh(d: Path, vehicle_id: str) -> dict:
    """The daemon's zenoh config (mTLS + access control) for ``vehicle_id`` ("*": any vehicle)."""
    base = f"liva/{vehicle_id}"
    out_msgs = ["put", "declare_queryable", "reply", "liveliness_token"]
    return {
        "transport": {"link": {"tls": _tls(d, "vehicle", "listen")}},
        "access_control": {
            "enabled": True,
            "default_permission": "deny",
            "rules": [
                {"id": "vehicle-out", "permission": "allow", "flows": ["egress"], "messages": out_msgs,
                 "key_exprs": [f"{base}/**"]},
                {"id": "observe", "permission": "allow", "flows": ["ingress"],
                 "messages": ["declare_subscriber", "query", "liveliness_query", "declare_liveliness_subscriber"],
                 "key_exprs": [f"{base}/tm/**", f"{base}/cmd/status", f"{base}/alive"]},
                {"id": "operate", "permission": "allow", "flows": ["ingress"], "messages": ["query"],
                 "key_exprs": [f"{base}/cmd/*"]},
            ],
            "subjects": [{"id": "operator", "cert_common_names": [CN["operator"]]},
                         {"id": "observer", "cert_common_names": [CN["observer"]]}],
            "policies": [{"id": "operator", "rules": ["vehicle-out", "observe", "operate"], "subjects": ["operator"]},
                         {"id": "observer", "rules": ["vehicle-out", "observe"], "subjects": ["observer"]}],
        },
    }


def role_zenoh(d: Path, role: str) -> dict:
    return {"transport": {"link": {"tls": _tls(d, role, "connect")}}}


def _json5(doc: dict, comment: str) -> str:
    return "".join(f"// {ln}\n" for ln in comment.splitlines()) + json.dumps(doc, indent=2) + "\n"


def make_keys(folder: str | Path, *, vehicle_id: str = "*", hosts: list[str] | None = None,
              days: int = 3650, force: bool = False) -> list[Path]:
    """Write the CA, the three identities and the zenoh files into ``folder`` (see the module
    docstring); ``hosts``: names and IP addresses the vehicle is reached by (subjectAltName;
    localhost, 127.0.0.1 and this machine's name are always in).  Returns the files written."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    d = Path(folder)
    if d.exists() and not d.is_dir():
        raise SecurityError(f"{d} is a file, not a folder")
    if d.is_dir() and any(d.iterdir()) and not force:
        raise SecurityError(f"{d} is not empty (give --force to overwrite its keys)")
    d.mkdir(parents=True, exist_ok=True)
    now = _dt.datetime.now(_dt.timezone.utc) - _dt.timedelta(minutes=5)
    until = now + _dt.timedelta(days=days)
    written: list[Path] = []

    def write(name: str, data: bytes, private: bool = False) -> None:
        p = d / name
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        written.append(p)

    def key_pem(k) -> bytes:
        return k.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                               serialization.NoEncryption())

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "liva-fsw CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(now).not_valid_after(until)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    write("ca.pem", ca.public_bytes(serialization.Encoding.PEM))
    write("ca.key", key_pem(ca_key), private=True)

    names = ["localhost", "127.0.0.1", "::1", socket.gethostname()] + list(hosts or [])
    san = []
    for n in dict.fromkeys(n for n in names if n):
        try:
            san.append(x509.IPAddress(ipaddress.ip_address(n)))
        except ValueError:
            san.append(x509.DNSName(n))
    for who in ("vehicle",) + ROLES:
        k = ec.generate_private_key(ec.SECP256R1())
        usage = [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
        b = (x509.CertificateBuilder()
             .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, CN[who])]))
             .issuer_name(ca_name).public_key(k.public_key()).serial_number(x509.random_serial_number())
             .not_valid_before(now).not_valid_after(until)
             .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
             .add_extension(x509.ExtendedKeyUsage(usage), critical=False)
             .add_extension(x509.SubjectAlternativeName(san if who == "vehicle" else [x509.DNSName(CN[who])]),
                            critical=False))
        write(f"{who}.pem", b.sign(ca_key, hashes.SHA256()).public_bytes(serialization.Encoding.PEM))
        write(f"{who}.key", key_pem(k), private=True)
    ad = d.resolve()
    write(VEHICLE_FILE, _json5(vehicle_zenoh(ad, vehicle_id),
                               "liva-fsw daemon: mutual TLS + access control (liva-fsw gcs keys).\n"
                               "Use it with [telemetry] secure = \"%s\" and tls/ listen endpoints." % ad).encode())
    for role in ROLES:
        write(f"{role}.json5", _json5(role_zenoh(ad, role),
                                      f"liva-fsw ground station, {role} identity (CN {CN[role]}).\n"
                                      f"liva-fsw gcs --secure {ad} --role {role} --connect tls/<vehicle>:7447 ...").encode())
    return written
