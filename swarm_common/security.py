"""Secure mode (docs/security.md): who may say what on the bus, enforced by the transport.

Every process holds a certificate whose common name is its identity (``agent-cf1``, ``sim``,
``radio``, ...), signed by the fleet's own CA. In secure mode every link is TLS with mutual
authentication, all processes are clients of one router, and the router's Zenoh access control
(generated here from the wire contract's keys) lets each identity put only on what its role owns.
Nothing in a payload grants anything.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
from dataclasses import dataclass, field
from pathlib import Path

from swarm_common.wire import Keys

DEFAULT_PKI = Path(os.environ.get("SWARM_PKI_DIR") or Path.home() / ".config" / "predictive-swarm" / "pki")
CA_NAME = "swarm-ca"
LEAF_DAYS = 365
CA_DAYS = 3650
BACKDATE = datetime.timedelta(days=1)  # certificates hold on hosts whose clocks are up to a day behind the CA's
# The processes' identities besides the agents: each role's certificate common name.
ROLES = ("router", "orchestrator", "operator", "sim", "mocap", "emulator", "radio", "central")
ROUTER_HOSTS = ("localhost", "127.0.0.1", "::1")  # names the router's certificate always holds


class SecurityError(ValueError):
    """A PKI that is missing, incomplete or invalid, or a secure setting that cannot work."""


def agent_identity(drone: str) -> str:
    """The identity (certificate common name) of drone ``drone``'s agent."""
    return f"agent-{drone}"


def identities(drones: list[str]) -> list[str]:
    """Every identity a swarm of ``drones`` needs: the roles and one agent per drone."""
    return [*ROLES, *(agent_identity(d) for d in drones)]


@dataclass(frozen=True)
class Grant:
    """What one identity may publish: puts and liveliness tokens, as key expressions."""

    put: tuple[str, ...] = ()
    tokens: tuple[str, ...] = ()


def grants(keys: Keys, drones: list[str]) -> dict[str, Grant]:
    """The one table of authority on the bus: for each identity, the keys its role owns.

    Everyone in the fleet may subscribe to everything of the swarm; only these puts are let in.
    """
    out = {
        "orchestrator": Grant(put=(keys.cmd(),), tokens=(keys.alive("orchestrator"),)),
        "operator": Grant(put=(keys.cmd(),)),
        "sim": Grant(put=(keys.state(), keys.nearby(), keys.clock(), keys.event("sim")), tokens=(keys.alive("sim"),)),
        "mocap": Grant(put=(keys.state(), keys.nearby(), keys.mocap_status(), keys.event("mocap")),
                       tokens=(keys.alive("mocap"),)),
        "emulator": Grant(put=(keys.mocap(), keys.event("emulator")), tokens=(keys.alive("emulator"),)),
        "radio": Grant(put=(keys.link(), keys.event("radio")), tokens=(keys.alive("radio"),)),
        "central": Grant(put=(keys.setpoint(), keys.plan(), keys.telemetry()), tokens=(keys.alive("controller"),)),
        "router": Grant(),
    }
    for d in drones:
        out[agent_identity(d)] = Grant(put=(keys.setpoint(d), keys.plan(d), keys.telemetry(d)),
                                       tokens=(keys.alive("controller", d),))
    return out


READ = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
DELIVER = ["put", "declare_subscriber", "declare_liveliness_subscriber", "liveliness_token",
           "liveliness_query", "reply"]


def access_control(swarm_id: str, drones: list[str], roles: list[str] | None = None) -> dict:
    """The router's Zenoh ``access_control`` section: deny by default; each identity may put (and
    hold liveliness tokens) on its own keys only; all may subscribe to and receive the swarm's keys.
    ``roles``: only these roles (and the drones' agents) are let in at all (default: every role)."""
    keys = Keys(swarm_id)
    admitted = set(ROLES if roles is None else roles) | {agent_identity(d) for d in drones}
    everything = [keys.all()]
    rules = [
        {"id": "read", "messages": READ, "flows": ["ingress"], "permission": "allow", "key_exprs": everything},
        {"id": "deliver", "messages": DELIVER, "flows": ["egress"], "permission": "allow", "key_exprs": everything},
    ]
    subjects, policies = [], []
    for name, grant in grants(keys, drones).items():
        if name not in admitted:
            continue
        own = []
        if grant.put:
            rules.append({"id": f"put-{name}", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
                          "key_exprs": list(grant.put)})
            own.append(f"put-{name}")
        if grant.tokens:
            rules.append({"id": f"token-{name}", "messages": ["liveliness_token"], "flows": ["ingress"],
                          "permission": "allow", "key_exprs": list(grant.tokens)})
            own.append(f"token-{name}")
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append({"id": f"policy-{name}", "rules": ["read", "deliver", *own], "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


@dataclass(frozen=True)
class Pki:
    """A fleet's key material in one folder: ``ca.pem`` (+ ``ca.key`` where certificates are
    issued), and ``<identity>.pem`` / ``<identity>.key`` per process. Files readable by their owner only."""

    root: Path = field(default_factory=lambda: DEFAULT_PKI)

    @property
    def ca(self) -> Path:
        return self.root / "ca.pem"

    def cert(self, identity: str) -> Path:
        return self.root / f"{identity}.pem"

    def key(self, identity: str) -> Path:
        return self.root / f"{identity}.key"

    def check(self, identity: str) -> None:
        """SecurityError unless the CA and ``identity``'s certificate and key are present, valid now,
        and the certificate is the CA's and names ``identity``."""
        from cryptography import x509
        from cryptography.exceptions import InvalidSignature

        missing = [p for p in (self.ca, self.cert(identity), self.key(identity)) if not p.is_file()]
        if missing:
            raise SecurityError(f"PKI {self.root}: missing {', '.join(p.name for p in missing)}; {self._remedy()}")
        try:
            ca = x509.load_pem_x509_certificate(self.ca.read_bytes())
            cert = x509.load_pem_x509_certificate(self.cert(identity).read_bytes())
        except ValueError as exc:
            raise SecurityError(f"PKI {self.root}: unreadable certificate for {identity}: {exc}") from None
        now = datetime.datetime.now(datetime.timezone.utc)
        try:
            cert.verify_directly_issued_by(ca)
        except (ValueError, TypeError, InvalidSignature):
            raise SecurityError(f"{self.cert(identity)} was not issued by {self.ca} (another fleet's CA?); "
                                "issue it again with `swarm pki init --renew`") from None
        if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
            early = now < cert.not_valid_before_utc
            raise SecurityError(
                f"{self.cert(identity)} is not valid now: valid {cert.not_valid_before_utc:%Y-%m-%d %H:%M} to "
                f"{cert.not_valid_after_utc:%Y-%m-%d %H:%M} UTC, and this host's clock says {now:%Y-%m-%d %H:%M} UTC; "
                + ("this host's clock is behind the CA host's by more than a day: set it right (NTP)"
                   if early else "renew it with `swarm pki init --renew`"))
        if _common_name(cert) != identity:
            raise SecurityError(f"{self.cert(identity)} names {_common_name(cert)!r}, not {identity!r}")

    def init(self, names: list[str], router_hosts: tuple[str, ...] = (), renew: bool = False) -> list[str]:
        """Create the CA if there is none, and a key and certificate for each of ``names`` that has
        none (every one with ``renew``); the names created. The router's certificate also holds
        ``router_hosts`` (the names or addresses other machines reach it by)."""
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

        self.root.mkdir(parents=True, exist_ok=True)
        os.chmod(self.root, 0o700)
        now = datetime.datetime.now(datetime.timezone.utc)
        ca_key_file = self.root / "ca.key"
        if self.ca.exists() and not ca_key_file.exists():
            raise SecurityError(f"PKI {self.root}: ca.pem without ca.key: certificates are issued on the machine "
                                "that holds the CA key; copy the new files from there")
        created = []
        if not self.ca.exists():
            ca_key = ec.generate_private_key(ec.SECP256R1())
            name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, CA_NAME)])
            ca = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(ca_key.public_key())
                  .serial_number(x509.random_serial_number())
                  .not_valid_before(now - BACKDATE)
                  .not_valid_after(now + datetime.timedelta(days=CA_DAYS))
                  .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
                  .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                               content_commitment=False, key_encipherment=False,
                                               data_encipherment=False, key_agreement=False,
                                               encipher_only=False, decipher_only=False), critical=True)
                  .sign(ca_key, hashes.SHA256()))
            _write(ca_key_file, _key_pem(ca_key))
            _write(self.ca, _cert_pem(ca))
            created.append("ca")
        from cryptography.hazmat.primitives import serialization

        ca_key = serialization.load_pem_private_key(ca_key_file.read_bytes(), password=None)
        ca = x509.load_pem_x509_certificate(self.ca.read_bytes())
        for identity in names:
            if not renew and self.cert(identity).exists() and self.key(identity).exists():
                continue
            key = ec.generate_private_key(ec.SECP256R1())
            # Only the router serves: no other certificate can pose as it to a client, whatever the
            # host name that client connects to.
            router = identity == "router"
            usage = [ExtendedKeyUsageOID.SERVER_AUTH] if router else [ExtendedKeyUsageOID.CLIENT_AUTH]
            cert = (x509.CertificateBuilder()
                    .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, identity)]))
                    .issuer_name(ca.subject).public_key(key.public_key())
                    .serial_number(x509.random_serial_number())
                    .not_valid_before(now - BACKDATE)
                    .not_valid_after(now + datetime.timedelta(days=LEAF_DAYS))
                    .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                    .add_extension(x509.ExtendedKeyUsage(usage), critical=False))
            if router:
                names = [_san(h) for h in dict.fromkeys((*ROUTER_HOSTS, *router_hosts))]
                cert = cert.add_extension(x509.SubjectAlternativeName(names), critical=False)
            cert = cert.sign(ca_key, hashes.SHA256())
            _write(self.key(identity), _key_pem(key))
            _write(self.cert(identity), _cert_pem(cert))
            created.append(identity)
        return created

    def _remedy(self) -> str:
        if (self.root / "ca.key").exists():
            return f"create them with `swarm pki init --pki {self.root} --agents N` (or --crazyflies FILE)"
        if not self.ca.exists():
            return (f"on the machine with the fleet's CA run `swarm pki init --agents N` (or --crazyflies FILE), then "
                    f"copy ca.pem and this process's .pem and .key into {self.root}; on a first machine, "
                    f"`swarm pki init --pki {self.root} --agents N` creates the CA here")
        return ("this folder has no ca.key: issue them with `swarm pki init` on the machine that holds it, "
                "and copy them here")

    def ensure(self, needed: list[str], fleet: list[str] | None = None, create_ca: bool = True) -> list[str]:
        """Make sure the identities in ``needed`` are present and valid; the names created. Where
        this folder can issue certificates (it holds the CA key), the missing ones of ``fleet``
        (default: ``needed``) are issued first; a folder without any CA gets a new one only with
        ``create_ca``. Every problem is reported at once."""
        can_issue = (self.root / "ca.key").exists() or (create_ca and not self.ca.exists())
        created = self.init(list(dict.fromkeys([*(fleet or []), *needed]))) if can_issue else []
        problems = []
        for name in needed:
            try:
                self.check(name)
            except SecurityError as exc:
                problems.append((name, str(exc)))
        missing = [name for name, text in problems if "missing" in text]
        if missing:
            raise SecurityError(f"PKI {self.root}: no certificate or key for {', '.join(missing)}; {self._remedy()}")
        if problems:
            raise SecurityError("; ".join(text for _, text in problems))
        return created

    def export(self, identity: str, dest: Path) -> "Pki":
        """A folder of its own for one process: ``ca.pem`` and ``identity``'s certificate and key,
        nothing else (no CA key, no other identity's key)."""
        self.check(identity)
        dest.mkdir(parents=True, exist_ok=True)
        os.chmod(dest, 0o700)
        for src in (self.ca, self.cert(identity), self.key(identity)):
            _write(dest / src.name, src.read_bytes())
        return Pki(dest)

    def tls(self, identity: str) -> dict:
        """Zenoh's ``transport/link/tls`` section for ``identity``: its key and certificate on both
        sides of a link, the fleet CA as the only root, mutual authentication."""
        self.check(identity)
        key, cert = str(self.key(identity).resolve()), str(self.cert(identity).resolve())
        return {"root_ca_certificate": str(self.ca.resolve()), "enable_mtls": True,
                "listen_private_key": key, "listen_certificate": cert,
                "connect_private_key": key, "connect_certificate": cert, "verify_name_on_connect": True}


def _common_name(cert) -> str:
    from cryptography.x509.oid import NameOID

    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(attrs[0].value) if attrs else ""


def _san(host: str):
    from cryptography import x509

    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def _key_pem(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _cert_pem(cert) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)


def _write(path: Path, data: bytes) -> None:
    """Write a file readable and writable by its owner only (replacing any old one)."""
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)
