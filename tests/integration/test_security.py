"""A locked-down router (issue 9): `cofuse certs` files, a real `cofuse router` on TLS at
127.0.0.1, real client sessions with each role's credentials. Every refusal is checked beside a
positive control — the same traffic from the role that may send it does arrive — so a test
cannot pass because nothing flows at all. And the safe defaults that a --config file cannot undo:
an empty file leaves the router on loopback without multicast, and a service a client."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import threading
from collections import defaultdict
from pathlib import Path

import json5
import psutil
import pytest
import zenoh

from cofuse.services.certs.generate import SecureFiles
from cofuse.shared import keys
from cofuse.shared.site import load_site
from cofuse.shared.messages import Estimate, encode
from cofuse.shared.zenoh_config import ZenohSettings

from .conftest import REPO, SITE_FILE, accepts, free_port, poll, wait_alive

pytestmark = pytest.mark.integration

SITE = load_site(SITE_FILE).site
DEADLINE_S = 20.0
ENOUGH = 20  # genuine samples a subscriber must see before the refusals are judged
GENUINE, FORGED = b"genuine", b"forged"


class SecureRouter:
    def __init__(self, files: SecureFiles, port: int, sessions: contextlib.ExitStack) -> None:
        self.files = files
        self.port = port
        self._sessions = sessions

    def open(self, role: str) -> zenoh.Session:
        """A session logged in as `role`, closed at the end of the test."""
        config = ZenohSettings(config_file=str(self.files.role_config(role))).to_config()
        return self._sessions.enter_context(zenoh.open(config))


@pytest.fixture
def secure(tmp_path, launch):
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    out = tmp_path / "secure"
    certs = launch("certs", "--out", out, "--connect", endpoint, "--listen", endpoint,
                   "--site", SITE)
    assert certs.wait(60) == 0, certs.output()
    files = SecureFiles(out)
    router = launch("router", "--config", files.router_config, "--site-config", SITE_FILE,
                    "--health-period", "0.5")
    if not poll(lambda: accepts(port) or router.process.poll() is not None, 20) \
            or router.process.poll() is not None:
        pytest.fail(f"the TLS router did not start:\n{router.output()}")
    with contextlib.ExitStack() as sessions:
        secure = SecureRouter(files, port, sessions)
        # The router declares its own token just after it starts listening.
        assert wait_alive(secure.open("monitor"), keys.alive(SITE, "router", "main"))
        yield secure


class Received:
    """Payloads per subscription name, from Zenoh's callback thread."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._payloads: dict[str, list[bytes]] = defaultdict(list)

    def subscribe(self, session: zenoh.Session, key: str, name: str) -> None:
        def keep(sample: zenoh.Sample) -> None:
            with self._lock:
                self._payloads[name].append(sample.payload.to_bytes())
        session.declare_subscriber(key, keep)

    def count(self, name: str, payload: bytes) -> int:
        with self._lock:
            return self._payloads[name].count(payload)


def publish_until_seen(received: Received, puts: list[tuple[zenoh.Session, str, bytes]],
                       names: list[str]) -> None:
    """Repeat every put until each subscription in `names` has seen ENOUGH genuine samples."""
    def enough() -> bool:
        for session, key, payload in puts:
            session.put(key, payload)
        return all(received.count(name, GENUINE) >= ENOUGH for name in names)
    poll(enough, DEADLINE_S, interval=0.01)


def model_replies(session: zenoh.Session) -> list[bytes]:
    return [reply.ok.payload.to_bytes() for reply in
            session.get(keys.calibration_model(SITE), timeout=2.0) if reply.ok is not None]


def answer(payload: bytes):
    def reply(query: zenoh.Query) -> None:
        query.reply(keys.calibration_model(SITE), payload)
    return reply


def test_the_role_configs_connect_and_the_router_listens_on_tls_only(secure):
    for role in ("fuser", "consumer", "gateway"):
        secure.open(role)
    router = json5.loads(secure.files.router_config.read_text())
    assert router["listen"]["endpoints"] == [f"tls/127.0.0.1:{secure.port}"]
    assert router["transport"]["link"]["protocols"] == ["tls"]


@pytest.mark.parametrize("change", ["no login", "wrong password", "plain TCP", "no CA"])
def test_a_client_without_credentials_or_tls_cannot_connect(secure, tmp_path, change):
    client = json5.loads(secure.files.role_config("fuser").read_text())
    if change == "no login":
        del client["transport"]["auth"]
    elif change == "wrong password":
        client["transport"]["auth"]["usrpwd"]["password"] += "x"
    elif change == "plain TCP":
        client["connect"]["endpoints"] = [f"tcp/127.0.0.1:{secure.port}"]
        del client["transport"]["link"]["protocols"]
    else:
        del client["transport"]["link"]["tls"]
    path = tmp_path / "client.json5"
    path.write_text(json.dumps(client))
    with pytest.raises(zenoh.ZError):
        zenoh.open(ZenohSettings(config_file=str(path)).to_config()).close()
    secure.open("fuser")  # the genuine login still works, with the router unharmed


def test_consumer_credentials_cannot_publish_readings_attitude_a_model_or_an_estimate(secure):
    fuser, reader, forger = secure.open("fuser"), secure.open("consumer"), secure.open("consumer")
    calibrate = secure.open("calibrate")
    received = Received()
    received.subscribe(fuser, keys.rss(SITE), "rss")
    received.subscribe(fuser, keys.attitude(SITE), "attitude")
    received.subscribe(fuser, keys.calibration_model(SITE), "model")
    received.subscribe(reader, keys.estimate(SITE), "estimate")
    calibrate.declare_queryable(keys.calibration_model(SITE), answer(GENUINE), complete=True)
    forger.declare_queryable(keys.calibration_model(SITE), answer(FORGED), complete=True)
    genuine = {"rss": (secure.open("gateway"), keys.rss(SITE, "cart1", "gw0")),
               "attitude": (secure.open("attitude"), keys.attitude(SITE, "cart1", "mn1a")),
               "model": (calibrate, keys.calibration_model(SITE)),
               "estimate": (secure.open("fuser"), keys.estimate(SITE, "cart1"))}
    puts = [put for session, key in genuine.values()
            for put in ((forger, key, FORGED), (session, key, GENUINE))]
    publish_until_seen(received, puts, list(genuine))
    for name in genuine:
        assert received.count(name, GENUINE) >= ENOUGH, name
        assert received.count(name, FORGED) == 0, name
    assert model_replies(fuser) == [GENUINE]


def test_gateway_credentials_cannot_read_estimates_readings_or_the_model(secure):
    gateway, reader = secure.open("gateway"), secure.open("consumer")
    fuser, calibrate = secure.open("fuser"), secure.open("calibrate")
    calibrate.declare_queryable(keys.calibration_model(SITE), answer(GENUINE), complete=True)
    received = Received()
    received.subscribe(gateway, keys.estimate(SITE), "gateway estimate")
    received.subscribe(gateway, keys.rss(SITE), "gateway rss")
    received.subscribe(reader, keys.estimate(SITE), "estimate")
    received.subscribe(fuser, keys.rss(SITE), "rss")
    puts = [(fuser, keys.estimate(SITE, "cart1"), GENUINE),
            (secure.open("gateway"), keys.rss(SITE, "cart1", "gw1"), GENUINE)]
    publish_until_seen(received, puts, ["estimate", "rss"])
    assert received.count("estimate", GENUINE) >= ENOUGH
    assert received.count("rss", GENUINE) >= ENOUGH
    assert received.count("gateway estimate", GENUINE) == 0
    assert received.count("gateway rss", GENUINE) == 0
    assert model_replies(gateway) == []
    assert model_replies(fuser) == [GENUINE]


def test_a_role_declares_only_its_own_services_liveliness(secure):
    monitor = secure.open("monitor")
    tokens = [secure.open(role).liveliness().declare_token(keys.alive(SITE, "fuse", instance))
              for role, instance in (("fuser", "main"), ("consumer", "forged"),
                                     ("gateway", "forged2"))]
    assert len(tokens) == 3  # kept: a dropped token is undeclared
    assert wait_alive(monitor, keys.alive(SITE, "fuse", "main"))
    alive = {str(reply.ok.key_expr) for reply in
             monitor.liveliness().get(keys.alive(SITE), timeout=2.0) if reply.ok is not None}
    assert alive == {keys.alive(SITE, "router", "main"), keys.alive(SITE, "fuse", "main")}


def test_the_consumer_example_reads_estimates_with_the_consumer_login(secure, tmp_path):
    fuser = secure.open("fuser")
    estimate = encode(Estimate(t_ns=1, formation="cart1", position=[1.0, 2.0],
                               velocity=[0.0, 0.0], covariance=[0.0] * 16, covariance_dim=4,
                               node=["mn1a"], node_position=[[1.0, 2.0]], readings_used=3,
                               readings_rejected=0))
    output = tmp_path / "consumer.out"
    with open(output, "wb") as out:
        consumer = subprocess.Popen(
            [sys.executable, REPO / "examples" / "consumer.py", "--config",
             secure.files.role_config("consumer"), "--site", SITE, "--duration", "60"],
            stdout=out, stderr=subprocess.STDOUT)
    try:
        def printed() -> bool:
            fuser.put(keys.estimate(SITE, "cart1"), estimate)
            return output.read_text().count("cart1 host=(1.00, 2.00)") >= 3
        assert poll(printed, DEADLINE_S, interval=0.05), output.read_text()
    finally:
        consumer.kill()
        consumer.wait(10)


def sockets(pid: int) -> tuple[set[tuple[str, int]], int]:
    """(the TCP addresses process `pid` listens on, how many UDP sockets it has)."""
    connections = psutil.Process(pid).net_connections("inet")
    listening = {(c.laddr.ip, c.laddr.port) for c in connections if c.status == psutil.CONN_LISTEN}
    return listening, sum(c.type == psutil.socket.SOCK_DGRAM for c in connections)


@pytest.fixture
def empty_config(tmp_path) -> Path:
    path = tmp_path / "empty.json5"
    path.write_text("{}\n")
    return path


def test_a_router_given_an_empty_config_listens_only_on_loopback_without_multicast(
        launch, empty_config):
    """Issue 9 (6): with an empty --config the router listened on every interface and turned
    multicast scouting on (a UDP socket on 224.0.0.224:7446)."""
    port = free_port()
    router = launch("router", "--config", empty_config, "--listen", f"tcp/127.0.0.1:{port}",
                    "--site-config", SITE_FILE)
    assert poll(lambda: accepts(port) or router.process.poll() is not None, 20)
    config = ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",)).to_config()
    with zenoh.open(config) as session:
        assert wait_alive(session, keys.alive(SITE, "router", "main"))
        assert sockets(router.pid) == ({("127.0.0.1", port)}, 0)
    assert "widens" not in router.output()


def test_a_service_given_a_config_file_stays_a_client(router, session, launch, empty_config):
    """Issue 9 (6): a service given a config file became a peer listening on every interface."""
    fuse = launch("fuse", "--config", empty_config, "--connect", router.endpoint,
                  "--site-config", SITE_FILE)
    assert wait_alive(session, keys.alive(SITE, "fuse", "main")), fuse.output()
    assert sockets(fuse.pid) == (set(), 0)
    connections = psutil.Process(fuse.pid).net_connections("inet")
    assert {c.raddr.port for c in connections if c.raddr} == {router.port}


def test_a_bad_config_file_stops_a_service_with_exit_2_naming_it(launch, tmp_path):
    path = tmp_path / "bad.json5"
    path.write_text("{ mode: 'server' }")
    fuse = launch("fuse", "--config", path, "--site-config", SITE_FILE)
    assert fuse.wait(60) == 2, fuse.output()
    assert f"{path}: `mode` must be one of client, peer, router" in fuse.output()
