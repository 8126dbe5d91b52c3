"""Secure mode: the fleet's PKI, and a real router (its own process) that checks certificates and
lets each identity put only what its role owns (docs/security.md)."""

import json
import stat
import threading

import numpy as np
import pytest
import zenoh

from orchestrator.distributed import start_router, stop_router
from swarm_common.bus import BusConfig, BusError, free_port, on_zenoh_thread, open_session, watch_liveliness
from swarm_common.security import Pki, SecurityError, access_control, agent_identity, grants, identities
from swarm_common.wire import Clock, Command, Keys, PlanMsg, Sequencer, Setpoint, State, encode

SWARM = "sec"
DRONES = ["cf1", "cf2", "cf3"]


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    pki = Pki(tmp_path_factory.mktemp("pki") / "fleet")
    pki.init(identities(DRONES))
    return pki


@pytest.fixture(scope="module")
def router(pki, tmp_path_factory):
    port = free_port()
    proc = start_router(str(pki.root), SWARM, DRONES, port, tmp_path_factory.mktemp("logs") / "router.log")
    try:
        yield port
    finally:
        stop_router(proc)


def client(pki: Pki, port: int, identity: str) -> zenoh.Session:
    return open_session(BusConfig(hub_port=port, pki=str(pki.root), identity=identity))


def test_pki_files_are_the_owners_and_name_their_identity(pki, tmp_path):
    from cryptography import x509

    assert stat.S_IMODE(pki.root.stat().st_mode) == 0o700
    for path in pki.root.iterdir():
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    cert = x509.load_pem_x509_certificate(pki.cert("agent-cf2").read_bytes())
    assert cert.subject.rfc4514_string() == "CN=agent-cf2"
    usage = x509.oid.ExtensionOID.EXTENDED_KEY_USAGE
    assert list(cert.extensions.get_extension_for_oid(usage).value) == [x509.oid.ExtendedKeyUsageOID.CLIENT_AUTH]
    router = x509.load_pem_x509_certificate(pki.cert("router").read_bytes())  # the only one that may serve
    assert list(router.extensions.get_extension_for_oid(usage).value) == [x509.oid.ExtendedKeyUsageOID.SERVER_AUTH]
    for name in identities(DRONES):
        pki.check(name)
    assert pki.init(identities(DRONES)) == []  # nothing missing, nothing made again
    with pytest.raises(SecurityError, match="missing agent-cf9.pem, agent-cf9.key.*swarm pki init"):
        pki.check("agent-cf9")
    other = Pki(tmp_path / "other")  # another fleet: a CA of the same name, its own keys
    other.init(["agent-cf1"])
    mixed = Pki(tmp_path / "mixed")
    mixed.root.mkdir()
    for src in (pki.ca, other.cert("agent-cf1"), other.key("agent-cf1")):
        (mixed.root / src.name).write_bytes(src.read_bytes())
    with pytest.raises(SecurityError, match="not issued by"):
        mixed.check("agent-cf1")


def test_a_copied_pki_without_the_ca_key_checks_but_cannot_issue(pki, tmp_path):
    host = Pki(tmp_path / "host")
    host.root.mkdir()
    for src in (pki.ca, pki.cert("agent-cf1"), pki.key("agent-cf1")):
        (host.root / src.name).write_bytes(src.read_bytes())
    assert host.ensure(["agent-cf1"]) == []
    with pytest.raises(SecurityError, match="no certificate or key for agent-cf2, sim; this folder has no ca.key"):
        host.ensure(["agent-cf1", "agent-cf2", "sim"])  # every missing one at once, and where to get them
    empty = Pki(tmp_path / "typo")
    with pytest.raises(SecurityError, match="no certificate or key for agent-cf1"):
        empty.ensure(["agent-cf1"], create_ca=False)  # a router elsewhere: no new CA here
    assert not empty.ca.exists()


def test_expired_certificate_is_refused(pki, tmp_path, monkeypatch):
    import swarm_common.security as security

    monkeypatch.setattr(security, "LEAF_DAYS", -1 / 48)  # expired half an hour ago
    old = Pki(tmp_path / "old")
    old.init(["sim"])
    with pytest.raises(SecurityError, match="not valid now"):
        old.check("sim")


def test_each_identity_owns_its_keys_only():
    keys = Keys(SWARM)
    table = grants(keys, DRONES)
    assert table[agent_identity("cf1")].put == (keys.setpoint("cf1"), keys.plan("cf1"), keys.telemetry("cf1"))
    assert table[agent_identity("cf1")].tokens == (keys.alive("controller", "cf1"),)
    cmd_holders = {name for name, g in table.items() if keys.cmd() in g.put}
    assert cmd_holders == {"orchestrator", "operator"}
    state_holders = {name for name, g in table.items() if keys.state() in g.put}
    assert state_holders == {"sim", "mocap"}
    assert {name for name, g in table.items() if keys.nearby() in g.put} == {"sim", "mocap"}  # what agents hear
    acl = access_control(SWARM, DRONES)
    assert acl["default_permission"] == "deny"
    assert {s["id"] for s in acl["subjects"]} == set(identities(DRONES))
    run_only = access_control(SWARM, DRONES, roles=["orchestrator", "sim"])  # what a decentralized run's router admits
    assert {s["id"] for s in run_only["subjects"]} == {"orchestrator", "sim", *(agent_identity(d) for d in DRONES)}
    json.dumps(acl)  # what the router is given


@pytest.mark.slow
def test_no_certificate_or_a_foreign_one_cannot_connect(pki, router, tmp_path):
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tls/localhost:{router}"]))
    conf.insert_json5("transport/link/tls", json.dumps({"root_ca_certificate": str(pki.ca)}))
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf)  # the router demands a client certificate
    plain = zenoh.Config()
    plain.insert_json5("mode", '"client"')
    plain.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{router}"]))
    with pytest.raises(zenoh.ZError):
        zenoh.open(plain)  # TCP without TLS: no session
    foreign = Pki(tmp_path / "foreign")
    foreign.init(identities(DRONES))
    with pytest.raises(BusError):
        client(foreign, router, "operator")  # a fleet-shaped PKI of another CA


class Observer:
    """A session of the fleet that records every sample and liveliness change under the swarm."""

    def __init__(self, pki: Pki, port: int) -> None:
        self.session = client(pki, port, "orchestrator")
        self.got: list[tuple[str, bytes]] = []
        self.tokens: list[str] = []
        self.cond = threading.Condition()
        keys = Keys(SWARM)
        self.sub = self.session.declare_subscriber(keys.all(), on_zenoh_thread(self._on))
        self.live = watch_liveliness(self.session, keys.alive(), self._on_token)

    def _on(self, sample) -> None:
        with self.cond:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes()))
            self.cond.notify_all()

    def _on_token(self, sample) -> None:
        with self.cond:
            self.tokens.append(str(sample.key_expr))
            self.cond.notify_all()

    def wait_for(self, key: str, timeout: float = 10.0) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: any(k == key for k, _ in self.got), timeout)

    def close(self) -> None:
        self.session.close()


@pytest.mark.slow
def test_only_the_owner_may_put_on_its_keys(pki, router):
    """Forgeries from fleet members on keys their role does not own never reach anyone; each
    sender's own put, made after its forgeries on the same link, does (so the forgeries were dropped,
    not late)."""
    keys = Keys(SWARM)
    forged = {  # identity -> (keys it must not put on, one key it owns)
        agent_identity("cf2"): ([keys.setpoint("cf1"), keys.plan("cf1"), keys.telemetry("cf1"), keys.state("cf1", "c0_0"),
                                 keys.nearby("cf1"), keys.clock(), keys.cmd("all"), keys.event("sim"), keys.mocap("cf1")],
                                keys.setpoint("cf2")),
        "sim": ([keys.cmd("all"), keys.setpoint("cf1"), keys.event("radio")], keys.clock()),
        "radio": ([keys.state("cf1", "c0_0"), keys.nearby("cf1"), keys.cmd("cf1")], keys.link("cf1")),
        "emulator": ([keys.state("cf1", "c0_0"), keys.cmd("all")], keys.mocap("cf1")),
        "mocap": ([keys.clock(), keys.cmd("all")], keys.mocap_status()),
        "central": ([keys.cmd("all"), keys.state("cf1", "c0_0")], keys.setpoint("cf3")),
        "operator": ([keys.setpoint("cf1"), keys.clock()], keys.cmd("all")),
    }
    observer = Observer(pki, router)
    try:
        for identity, (denied, own) in forged.items():
            session = client(pki, router, identity)
            try:
                for key in denied:
                    session.put(key, f"forged by {identity}".encode())
                session.put(own, f"own of {identity}".encode())
                assert observer.wait_for(own), f"{identity}'s own put on {own} did not arrive"
            finally:
                session.close()
        leaked = [(k, p) for k, p in observer.got if p.startswith(b"forged")]
        assert leaked == [], leaked
        assert sorted(observer.got) == sorted((own, f"own of {i}".encode()) for i, (_, own) in forged.items())
    finally:
        observer.close()


@pytest.mark.slow
def test_liveliness_tokens_only_for_ones_own_role(pki, router):
    """A token for another drone's controller (or another role) never appears; the forger's own
    token, declared afterwards on the same link, does."""
    keys = Keys(SWARM)
    observer = Observer(pki, router)
    forger = client(pki, router, agent_identity("cf2"))
    try:
        forger.liveliness().declare_token(keys.alive("controller", "cf1"))  # pretend cf1's agent lives
        forger.liveliness().declare_token(keys.alive("radio", "bridge"))
        forger.liveliness().declare_token(keys.alive("controller", "cf2"))
        with observer.cond:
            assert observer.cond.wait_for(lambda: keys.alive("controller", "cf2") in observer.tokens, 10)
        assert set(observer.tokens) == {keys.alive("controller", "cf2")}, observer.tokens
    finally:
        forger.close()
        observer.close()


@pytest.mark.slow
def test_secure_run_under_attack_flies_as_the_plain_run(short_scenario, pki, tmp_path):
    """A lockstep run in secure mode, while a process holding cf2's agent certificate forges cf1's
    setpoints, plans and state, the clock's end and stop commands: the trajectory is the plain run's."""
    from orchestrator.distributed import run_distributed
    from swarm_common.runrecord import load_run

    plain = run_distributed(short_scenario, seed=1, runs_root=tmp_path / "plain", progress=False)
    port, swarm_id = free_port(), "under-attack"
    keys = Keys(swarm_id)
    seq = Sequencer()
    far = np.array([0.0, 0.0, -5.0])
    forgeries = [
        (keys.setpoint("cf1"), encode(seq.stamp(Setpoint(drone="cf1", tick=3, acc=np.array([5.0, 5.0, -5.0]))))),
        (keys.plan("cf1"), encode(seq.stamp(PlanMsg(drone="cf1", tick=3, dt=0.1, states=np.tile([*far, 0, 0, 0], (20, 1)))))),
        (keys.state("cf1", "c0_0"), encode(seq.stamp(State(drone="cf1", tick=10**6, pos=far)))),
        (keys.cmd("all"), encode(seq.stamp(Command(target="all", command="stop")))),
        (keys.cmd("cf1"), encode(seq.stamp(Command(target="cf1", command="stop")))),
        (keys.clock(), encode(seq.stamp(Clock(tick=2, t=0.2, done=True)))),
    ]
    stop, fired = threading.Event(), []

    def attack():
        while not stop.is_set():
            try:
                session = client(pki, port, agent_identity("cf2"))
            except BusError:  # the run's router is not up yet
                stop.wait(0.1)
                continue
            try:
                while not stop.wait(0.02):
                    for key, payload in forgeries:
                        session.put(key, payload)
                        fired.append(key)
            finally:
                session.close()

    thread = threading.Thread(target=attack, daemon=True)
    thread.start()
    try:
        attacked = run_distributed(short_scenario, seed=1, runs_root=tmp_path / "secure", progress=False,
                                   bus=BusConfig(hub_port=port, pki=str(pki.root)), swarm_id=swarm_id)
    finally:
        stop.set()
        thread.join(10)
    assert len(fired) > 100  # the attack ran during the flight
    a, b = load_run(plain.run_dir).trajectory, load_run(attacked.run_dir).trajectory
    assert a.pos.shape == b.pos.shape and np.array_equal(a.pos, b.pos)
    assert attacked.summary.completed and load_run(attacked.run_dir).info["bad_messages"] == {}


@pytest.fixture
def short_scenario():
    from tests.test_distributed import SHORT
    from swarm_common.scenario import scenario_from_toml

    return scenario_from_toml(SHORT)


def test_pki_init_command_and_router_refusals(tmp_path, capsys):
    from orchestrator.cli import main

    assert main(["pki", "init", "--agents", "2", "--pki", str(tmp_path / "p")]) == 0
    assert "created ca, router" in capsys.readouterr().out
    assert main(["pki", "init", "--drones", "cf1,cf2", "--pki", str(tmp_path / "p")]) == 0
    assert "nothing new" in capsys.readouterr().out
    assert main(["router", "--secure", "--pki", str(tmp_path / "p"), "--swarm-id", "x", "--agents", "2",
                 "--listen", "tcp/127.0.0.1:7447"]) == 2
    assert "TLS only" in capsys.readouterr().err
    assert main(["router", "--secure", "--pki", str(tmp_path / "p"), "--agents", "2"]) == 2
    assert "--swarm-id" in capsys.readouterr().err
    assert main(["pki", "init", "--pki", str(tmp_path / "q")]) == 2
    assert "name the fleet" in capsys.readouterr().err


@pytest.mark.slow
def test_mistakes_with_secure_mode_get_hints(pki, router, capsys):
    from orchestrator.cli import main

    with pytest.raises(BusError, match="TLS only: use tls/ endpoints, not tcp/127.0.0.1:1"):
        open_session(BusConfig(connect=("tcp/127.0.0.1:1",), pki=str(pki.root), identity="operator"))
    with pytest.raises(BusError, match="add --secure and --pki"):
        open_session(BusConfig(connect=(f"tls/127.0.0.1:{router}",)))  # a plain client at a secure router
    with pytest.raises(BusError, match="is the secure router up at tls/127.0.0.1:1"):
        open_session(BusConfig(connect=("tls/127.0.0.1:1",), pki=str(pki.root), identity="operator"))
    # The emergency stop typed without --secure while a secure flight runs: it says what is missing.
    assert main(["radio", "stop", "--swarm-id", SWARM, "--hub-port", str(free_port()), "--timeout", "0.3"]) == 1
    assert "needs --secure" in capsys.readouterr().err


def test_router_refuses_a_config_file_beside_secure(tmp_path, capsys):
    from orchestrator.cli import main

    (tmp_path / "f.json5").write_text('{mode: "router"}')
    assert main(["router", "--secure", "--swarm-id", "x", "--agents", "1", "--zenoh-config",
                 str(tmp_path / "f.json5")]) == 2
    assert "does not combine with --secure" in capsys.readouterr().err
