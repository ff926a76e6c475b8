"""The secure profile: mutual TLS, user/password authentication and access control on the bus.

`zenpref certs DIR` makes a CA and one certificate, key and password per identity (`router`,
`learner`, `reward`, `oracle`, `actor`). With `--secure DIR` every link is TLS with client
certificates checked against that CA, every session also authenticates with its identity's
user name and password, and the router (the launcher, or `zenpref router`) enforces the
access-control table below: the trusted roles may do anything; an `actor` may publish
trajectories, metrics and its liveliness, and read the policy weights, the flow, the control
topic and the run's config, and nothing else. A peer without a certificate from the CA, or
with a wrong password, cannot open a session at all.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Any

IDENTITIES = ("router", "learner", "reward", "oracle", "actor")
TRUSTED = ("router", "learner", "reward", "oracle")
CREDENTIALS = "credentials.txt"  # the router's user:password dictionary


class SecurityError(ValueError):
    """A secure profile that cannot be used (missing files, unknown identity)."""


@dataclass(frozen=True)
class Secure:
    """Where the certificates are, and whose they are for this session."""

    directory: str
    identity: str

    def file(self, suffix: str) -> str:
        return str(Path(self.directory) / f"{self.identity}{suffix}")

    def check(self, router: bool = False) -> None:
        if self.identity not in IDENTITIES:
            raise SecurityError(f"identity {self.identity!r} not in {IDENTITIES}")
        needed = [Path(self.directory) / "ca.pem", Path(self.file("-cert.pem")), Path(self.file("-key.pem"))]
        needed.append(Path(self.file(".password")))
        if router:
            needed.append(Path(self.directory) / CREDENTIALS)
        missing = [str(p) for p in needed if not p.exists()]
        if missing:
            raise SecurityError(f"secure profile incomplete, missing {missing}; make it with `zenpref certs`")

    def password(self) -> str:
        return Path(self.file(".password")).read_text().strip()


def zenoh_settings(secure: Secure, router: bool) -> dict[str, Any]:
    """The Zenoh config entries (path -> value) of the secure profile for one session."""
    secure.check(router)
    ca = str(Path(secure.directory) / "ca.pem")
    cert, key = secure.file("-cert.pem"), secure.file("-key.pem")
    tls = {
        "root_ca_certificate": ca,
        "enable_mtls": True,
        "listen_certificate": cert,
        "listen_private_key": key,
        "connect_certificate": cert,
        "connect_private_key": key,
        # Names are checked against the CA's certificates, not DNS: the CA is the run's own.
        "verify_name_on_connect": False,
    }
    usrpwd: dict[str, str] = {"user": secure.identity, "password": secure.password()}
    if router:
        usrpwd["dictionary_file"] = str(Path(secure.directory) / CREDENTIALS)
    out: dict[str, Any] = {"transport/link/tls": tls, "transport/auth/usrpwd": usrpwd}
    if router:
        out["access_control"] = access_control()
    return out


ALL_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
]


def access_control() -> dict[str, Any]:
    """Deny by default; trusted roles everything; an actor only what its work needs."""
    run = "zenpref/*"

    def rule(rule_id: str, messages: list[str], flows: list[str], keys: list[str]) -> dict[str, Any]:
        return {"id": rule_id, "messages": messages, "flows": flows, "permission": "allow", "key_exprs": keys}

    reads = [f"{run}/weights/policy", f"{run}/flow", f"{run}/control", f"{run}/config"]
    rules = [
        rule("trusted", ALL_MESSAGES, ["ingress", "egress"], ["**"]),
        rule("actor-publish", ["put"], ["ingress"], [f"{run}/traj/*"]),
        rule("actor-metrics", ["put"], ["ingress"], [f"{run}/metrics/actor"]),
        rule("actor-alive", ["liveliness_token"], ["ingress"], [f"{run}/alive/actor/*"]),
        rule("actor-subscribe", ["declare_subscriber", "query"], ["ingress"], reads),
        rule("actor-receive", ["put", "reply", "declare_queryable"], ["egress"], reads),
        # The subscriptions an actor must hear of to send its data at all (a client sends a
        # put only where it knows a subscriber): those of its own topics, wildcards included.
        rule("actor-routes", ["declare_subscriber"], ["egress"], [f"{run}/traj/*", f"{run}/metrics/*"]),
    ]
    subjects = [
        {"id": identity, "cert_common_names": [identity], "usernames": [identity]} for identity in IDENTITIES
    ]
    policies = [
        {"rules": ["trusted"], "subjects": list(TRUSTED)},
        {"rules": [r["id"] for r in rules if r["id"].startswith("actor-")], "subjects": ["actor"]},
    ]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def make_certs(out: Path, hosts: tuple[str, ...] = ("localhost", "127.0.0.1"), days: int = 365) -> list[Path]:
    """A CA and, per identity, a certificate (CN = identity), key and password; and the
    router's credentials file. Keys and passwords are written readable by the owner only."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    out.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc)
    valid = (now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days))
    written: list[Path] = []

    def private(path: Path, data: bytes) -> None:
        path.write_bytes(data)
        os.chmod(path, 0o600)
        written.append(path)

    def key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
        return key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "zenpref-ca")])
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(valid[0])
        .not_valid_after(valid[1])
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    (out / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    written.append(out / "ca.pem")
    private(out / "ca-key.pem", key_pem(ca_key))  # keep it off the machines that run roles
    names: list[x509.GeneralName] = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    credentials = []
    for identity in IDENTITIES:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, identity)]))
            .issuer_name(ca_name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(valid[0])
            .not_valid_after(valid[1])
            .add_extension(x509.SubjectAlternativeName(names), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .sign(ca_key, hashes.SHA256())
        )
        (out / f"{identity}-cert.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        written.append(out / f"{identity}-cert.pem")
        private(out / f"{identity}-key.pem", key_pem(key))
        password = secrets.token_urlsafe(24)
        private(out / f"{identity}.password", password.encode() + b"\n")
        credentials.append(f"{identity}:{password}")
    private(out / CREDENTIALS, ("\n".join(credentials) + "\n").encode())
    return written
