"""The secure fleet network with real Zenoh sessions: mutual TLS and the router's access control.

Every test makes its certificates with ``scripts/make-test-certs.sh`` in a tmp dir, starts its own
``flightd router`` process on a free loopback port with the shipped
``configs/zenoh/router-secure.json5`` (only the certificate directory and the listen endpoint
changed), connects clients with the shipped ``configs/zenoh/client-secure.json5``, and ends the
router by its pid.

A refused sample cannot be waited for, so each refusal is shown against a positive control sent
after it on the same session, with the same QoS: Zenoh delivers one session's samples of one
priority in order over a link, so once the later, allowed sample has arrived, the refused one
would have arrived before it had the router let it through.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from flightd.io.bus import Bus, zenoh_config
from tests.helpers import free_tcp_port, wait_until

REPO = Path(__file__).resolve().parent.parent
SCRIPT = REPO / "scripts" / "make-test-certs.sh"
ZENOH_CONFIGS = REPO / "configs" / "zenoh"
#: where the shipped configs expect a host's certificate directory
SHIPPED_TLS_DIR = "/etc/flightd/tls"
#: the router address in the shipped client config
SHIPPED_ROUTER = "tls/zenoh-router.fleet:7447"

needs_openssl = pytest.mark.skipif(
    shutil.which("openssl") is None, reason="openssl not installed: cannot make test certificates"
)


# ---------------------------------------------------------------------------------------------
# helpers (also used by the full-stack test at the end)


def make_certs(out_dir: Path, *names: str) -> Path:
    """Run the shipped script: a CA in ``out_dir/ca`` and ``out_dir/<name>/`` per name."""
    subprocess.run(["sh", str(SCRIPT), str(out_dir), *names], check=True, capture_output=True, timeout=60)
    return out_dir


def host_config(shipped: str, cert_dir: Path, out: Path, router: str | None = None) -> Path:
    """A copy of ``configs/zenoh/<shipped>`` reading its certificates from ``cert_dir`` and, with
    ``router``, connecting to that endpoint instead of the shipped placeholder."""
    text = (ZENOH_CONFIGS / shipped).read_text()
    assert SHIPPED_TLS_DIR in text
    text = text.replace(SHIPPED_TLS_DIR, str(cert_dir))
    if router is not None:
        assert SHIPPED_ROUTER in text
        text = text.replace(SHIPPED_ROUTER, router)
    out.write_text(text)
    return out


def tls_endpoint(port: int) -> str:
    return f"tls/127.0.0.1:{port}"


class Router:
    """``flightd router`` with the shipped secure config, listening on ``tls/127.0.0.1:<port>``."""

    def __init__(self, certs: Path, work: Path, extra_rules_json5: str = ""):
        self.port = free_tcp_port()
        self.endpoint = tls_endpoint(self.port)
        cfg = host_config("router-secure.json5", certs / "router", work / "router.json5")
        self.log_path = work / "router.log"
        self._log = open(self.log_path, "w")
        self.lines: list[str] = []
        self.popen = subprocess.Popen(
            [sys.executable, "-m", "flightd.cli", "router", "--config", str(cfg), "--listen", self.endpoint],
            stdout=subprocess.PIPE,
            stderr=self._log,
            stdin=subprocess.DEVNULL,
            text=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
        threading.Thread(target=self._pump, daemon=True).start()
        try:
            wait_until(
                lambda: any(x.startswith("READY") for x in self.lines) or self.popen.poll() is not None,
                30.0,
                0.02,
                "router READY",
            )
            if self.popen.poll() is not None:
                raise AssertionError(f"router exited {self.popen.returncode}: {self.log_path.read_text()}")
        except BaseException:
            self.close()
            raise

    def _pump(self) -> None:
        for line in self.popen.stdout:
            self.lines.append(line.rstrip("\n"))

    def close(self) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(10)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(5)
        self._log.close()


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    """The fleet's CA and certificates, plus ``rogue/``: a second CA with its own ``uav1``."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed: cannot make test certificates")
    out = tmp_path_factory.mktemp("tls")
    make_certs(out, "router", "ground", "mocap", "uav1", "uav2")
    make_certs(out / "rogue", "uav1")
    return out


@pytest.fixture
def net(certs, tmp_path):
    """``(router, open_client)``; ``open_client(name)`` opens a Bus with ``certs/<name>``'s identity."""
    router = Router(certs, tmp_path)
    buses: list[Bus] = []

    def open_client(name: str, cert_dir: Path | None = None) -> Bus:
        cfg = host_config(
            "client-secure.json5", cert_dir or certs / name, tmp_path / f"{name}.json5", router.endpoint
        )
        # no mode, no endpoints: the file's (client of the router) apply, as for flightd ctl
        bus = Bus.open(zenoh_config(None, (), (), False, str(cfg)))
        buses.append(bus)
        return bus

    try:
        yield router, open_client
    finally:
        for b in reversed(buses):
            b.close()
        router.close()


class Inbox:
    """``(key, payload)`` of every sample a subscription received, in arrival order (thread-safe)."""

    def __init__(self, bus: Bus, *key_exprs: str):
        self._lock = threading.Lock()
        self.samples: list[tuple[str, bytes]] = []
        for k in key_exprs:
            bus._owned.append(bus.session.declare_subscriber(k, self._on))

    def _on(self, sample) -> None:
        with self._lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))

    def count(self, key: str, payload: bytes | None = None) -> int:
        with self._lock:
            return sum(1 for k, p in self.samples if k == key and payload in (None, p))

    @property
    def keys(self) -> list[str]:
        with self._lock:
            return [k for k, _ in self.samples]


def refused_then_control(sender: Bus, refused: list[str], control: str, inbox: Inbox, tag: bytes) -> None:
    """Put every ``refused`` key, then ``control``, from ``sender`` (payload ``tag``) until ``control``
    has reached ``inbox`` three times; none of ``refused`` may have reached it with that payload
    (see the module docstring)."""
    pubs = [sender.session.declare_publisher(k) for k in [*refused, control]]

    def round_trip() -> bool:
        for p in pubs:
            p.put(tag)
        return inbox.count(control, tag) >= 3

    try:
        wait_until(round_trip, 15.0, 0.05, f"control sample {control} to arrive")
    finally:
        for p in pubs:
            p.undeclare()
    for k in refused:
        assert inbox.count(k, tag) == 0, f"{k} from {tag!r} was let through: {inbox.keys}"


# ---------------------------------------------------------------------------------------------
# tests


def _intruder(endpoint: str, **tls: str) -> Bus:
    """A session that opens at once and keeps retrying ``endpoint`` every 0.1-0.2 s in the
    background (so a refusal cannot hide behind ``zenoh.open`` raising)."""
    extra = {
        "connect/timeout_ms": "0",
        "connect/exit_on_failure": "false",
        "connect/retry": "{ period_init_ms: 100, period_max_ms: 200, period_increase_factor: 1 }",
    }
    extra.update({f"transport/link/tls/{k}": v for k, v in tls.items()})
    return Bus.open(zenoh_config("peer", (), [endpoint], False, extra_json5=extra))


@needs_openssl
def test_the_router_refuses_to_start_without_its_certificate(certs, tmp_path):
    cfg = host_config("router-secure.json5", tmp_path / "no-such-dir", tmp_path / "router.json5")
    argv = [sys.executable, "-m", "flightd.cli", "router", "--config", str(cfg)]
    res = subprocess.run(
        [*argv, "--listen", tls_endpoint(free_tcp_port())], capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 1 and "cannot start the Zenoh router" in res.stderr, res.stderr


@needs_openssl
def test_sessions_without_a_valid_certificate_cannot_connect(net, certs):
    router, open_client = net
    vehicle = open_client("uav1")
    inbox = Inbox(vehicle, "flightd/1/cmd")
    ca = f'"{certs / "ca" / "ca.pem"}"'
    rogue = certs / "rogue" / "uav1"
    intruders = {
        # trusts the router, shows no certificate of its own
        "no certificate": _intruder(router.endpoint, root_ca_certificate=ca),
        # the right name (uav1), signed by another CA
        "another CA": _intruder(
            router.endpoint,
            root_ca_certificate=ca,
            connect_certificate=f'"{rogue / "cert.pem"}"',
            connect_private_key=f'"{rogue / "key.pem"}"',
            enable_mtls="true",
        ),
        # no TLS at all, on the router's port
        "plain TCP": _intruder(f"tcp/127.0.0.1:{router.port}"),
    }
    try:
        ground = open_client("ground")
        gpub = ground.session.declare_publisher("flightd/1/cmd")
        ipubs = {n: b.session.declare_publisher("flightd/1/cmd") for n, b in intruders.items()}
        t0 = time.monotonic()

        def ground_got_through() -> bool:
            for p in ipubs.values():
                p.put(b"intruder")
            gpub.put(b"ground")
            # the intruders get at least 2 s of retries (10 or more attempts each)
            return inbox.count("flightd/1/cmd", b"ground") >= 3 and time.monotonic() - t0 > 2.0

        wait_until(ground_got_through, 20.0, 0.05, "the ground station's commands to arrive")
        for name, bus in intruders.items():
            info = bus.session.info
            assert list(info.routers_zid()) == [] and list(info.peers_zid()) == [], f"{name}: connected"
    finally:
        for b in intruders.values():
            b.close()
    assert inbox.count("flightd/1/cmd", b"intruder") == 0


@needs_openssl
def test_a_vehicle_cannot_publish_as_another_vehicle(net):
    _router, open_client = net
    ground = open_client("ground")
    peer = open_client("uav2")
    uav1 = open_client("uav1")
    at_ground = Inbox(ground, "flightd/*/state")
    at_peer = Inbox(peer, "flightd/*/state")
    alive_at_ground: list[str] = []
    ground._owned.append(
        ground.session.liveliness().declare_subscriber(
            "flightd/*/alive", lambda s: alive_at_ground.append(str(s.key_expr)), history=True
        )
    )
    # uav1's certificate: vehicle 2's state refused, its own passes, to the ground and to a peer
    refused_then_control(uav1, ["flightd/2/state"], "flightd/1/state", at_ground, b"uav1")
    assert at_peer.count("flightd/1/state", b"uav1") >= 1 and at_peer.count("flightd/2/state") == 0
    # the ground station cannot fake a vehicle's state either (its own subscriber sees its puts
    # inside the session; the peer vehicle must not)
    refused_then_control(ground, ["flightd/1/state"], "flightd/2/cmd", Inbox(peer, "flightd/2/cmd"), b"gnd")
    assert at_peer.count("flightd/1/state", b"gnd") == 0
    # liveliness: uav1 may hold its own token only
    uav1.declare_liveliness("flightd/2/alive")
    uav1.declare_liveliness("flightd/1/alive")
    wait_until(lambda: "flightd/1/alive" in alive_at_ground, 10.0, 0.02, "uav1's own token")
    replies = ground.session.liveliness().get("flightd/*/alive", timeout=5.0)
    alive_now = sorted(str(r.ok.key_expr) for r in replies if r.ok is not None)
    assert alive_now == ["flightd/1/alive"]
    assert "flightd/2/alive" not in alive_at_ground


@needs_openssl
def test_only_the_ground_station_sends_commands(net, certs, tmp_path):
    router, open_client = net
    uav2 = open_client("uav2")
    uav1 = open_client("uav1")
    inbox = Inbox(uav2, "flightd/2/cmd", "flightd/all/cmd", "flightd/*/state")
    # uav1 commanding vehicle 2 or the fleet is refused; its state, sent after, passes
    refused_then_control(uav1, ["flightd/2/cmd", "flightd/all/cmd"], "flightd/1/state", inbox, b"uav1")
    # the real flightd ctl: with the ground station's certificate it reaches vehicle 2 and the
    # fleet; with uav1's it finds no receiver (the router hides vehicle 2's inbox from it)
    ctl = [sys.executable, "-m", "flightd.cli", "ctl", "hold"]
    for name in ("ground", "uav1"):
        host_config("client-secure.json5", certs / name, tmp_path / f"ctl-{name}.json5", router.endpoint)
    ok = subprocess.run(
        [*ctl, "--vehicle", "2", "--zenoh-config", str(tmp_path / "ctl-ground.json5"), "--timeout", "10"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert ok.returncode == 0, ok.stderr
    wait_until(lambda: inbox.count("flightd/2/cmd") >= 1, 10.0, 0.02, "ground's command at vehicle 2")
    ok_all = subprocess.run(
        [*ctl, "--all", "--zenoh-config", str(tmp_path / "ctl-ground.json5"), "--timeout", "10"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert ok_all.returncode == 0, ok_all.stderr
    wait_until(lambda: inbox.count("flightd/all/cmd") >= 1, 10.0, 0.02, "ground's fleet command")
    n_cmd = inbox.count("flightd/2/cmd")
    bad = subprocess.run(
        [*ctl, "--vehicle", "2", "--zenoh-config", str(tmp_path / "ctl-uav1.json5"), "--timeout", "3"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 1 and "no receiver" in bad.stderr, (bad.returncode, bad.stderr)
    # and whatever it may have sent anyway did not arrive: uav1's state, sent after, does
    refused_then_control(uav1, ["flightd/2/cmd"], "flightd/1/state", inbox, b"uav1-late")
    assert inbox.count("flightd/2/cmd") == n_cmd


@needs_openssl
def test_mocap_only_from_the_mocap_host(net):
    _router, open_client = net
    uav2 = open_client("uav2")
    uav1 = open_client("uav1")
    ground = open_client("ground")
    mocap = open_client("mocap")
    inbox = Inbox(uav2, "mocap/*/pose", "flightd/*/state", "flightd/2/cmd")
    # a vehicle faking a pose (its own or another body's) is refused
    refused_then_control(uav1, ["mocap/uav2/pose", "mocap/uav1/pose"], "flightd/1/state", inbox, b"uav1")
    # so is the ground station
    refused_then_control(ground, ["mocap/uav2/pose", "mocap/target/pose"], "flightd/2/cmd", inbox, b"gnd")
    # the mocap host's poses pass
    pub = mocap.publisher("mocap/uav2/pose")
    wait_until(lambda: pub.put(b"pose") and inbox.count("mocap/uav2/pose") >= 1, 10.0, 0.05, "mocap pose")
    assert inbox.count("mocap/uav1/pose") == 0 and inbox.count("mocap/target/pose") == 0
    assert inbox.count("mocap/uav2/pose") == inbox.count("mocap/uav2/pose", b"pose")


# ---------------------------------------------------------------------------------------------
# full stack: the simulator (as the mocap host) and one daemon, both clients of the secure router


@pytest.mark.fullstack
@needs_openssl
def test_a_mission_flies_under_the_secure_configuration(certs, tmp_path):
    from flightd.io import wire
    from sim.scenario.stack import Stack

    z_d = 1.5
    router = Router(certs, tmp_path)
    cfg = {
        n: host_config("client-secure.json5", certs / n, tmp_path / f"{n}.json5", router.endpoint)
        for n in ("mocap", "uav1", "ground")
    }
    # every session is a TLS client of the router: no other listen or connect endpoint
    secure = lambda name: {"mode": "client", "listen": [], "connect": [], "config_file": str(cfg[name])}  # noqa: E731

    class SecureStack(Stack):
        def open_watch(self) -> None:
            self.bus = Bus.open(zenoh_config(None, (), (), False, str(cfg["ground"])))
            self._states = self.bus.subscribe_latest(wire.state_key_expr())
            self._status = self.bus.subscribe_latest("sim/status")

    def ctl(command: str, name: str, timeout_s: float) -> subprocess.CompletedProcess:
        argv = [sys.executable, "-m", "flightd.cli", "ctl", command, "--vehicle", "1"]
        argv += ["--zenoh-config", str(cfg[name]), "--timeout", f"{timeout_s:g}"]
        return subprocess.run(argv, capture_output=True, text=True, timeout=60)

    stack = SecureStack(
        str(tmp_path / "stack"),
        [{"flavour": "px4", "start_enu_m": [1.5, 0.0, 0.0]}],
        sim_cfg={"zenoh": secure("mocap")},
        vehicle_cfg={
            "zenoh": secure("uav1"),
            "formation": {"altitude_m": z_d},
            "mission": {"autostart": False},
        },
    )
    try:
        stack.start()
        st = stack.wait_mission(1, "ready", 90)
        assert st.healthy and not st.armed
        alive: list[tuple[str, bool]] = []
        stack.bus.subscribe_liveliness("flightd/*/alive", lambda k, a: alive.append((k, a)), loop=None)
        stack.wait(lambda: ("flightd/1/alive", True) in alive, 10, "vehicle 1's liveliness token")
        # the mocap host's certificate cannot command the vehicle
        bad = ctl("start", "mocap", 3)
        assert bad.returncode == 1 and "no receiver" in bad.stderr, bad.stderr
        ok = ctl("start", "ground", 10)
        assert ok.returncode == 0, ok.stderr
        stack.wait_mission(1, "takeoff", 30)
        st = stack.wait_mission(1, "track", 90)
        assert st.armed and st.in_air and st.flight_mode == "OFFBOARD"
        # flying on the poses that came through the router: after a 2 s settle, 3 s at altitude
        t_settled = time.monotonic() + 2.0
        zs: list[float] = []

        def sample() -> bool:
            if time.monotonic() >= t_settled:
                zs.append(float(stack.state(1).position_m[2]))
            return len(zs) >= 60

        stack.wait(sample, 30, "3 s of states in track")
        assert stack.state(1).mission_state == "track"
        assert max(abs(z - z_d) for z in zs) <= 0.15, (min(zs), max(zs))
        ok = ctl("land", "ground", 10)
        assert ok.returncode == 0, ok.stderr
        stack.wait_mission(1, ("landed", "preflight", "ready"), 90)
        assert stack.daemons[1].alive()
    finally:
        stack.close()
        router.close()
