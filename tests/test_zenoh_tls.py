"""The lab's Zenoh security (deploy/): mutual TLS and access control, with real certificates made
by ``deploy/zenoh-certs.sh`` (openssl) on the fly, every session on 127.0.0.1, the router and
session configs loaded from the shipped ``deploy/zenoh-*.json5`` with only the certificate paths
and the endpoint moved to the test's. Multicast scouting is off throughout."""

from __future__ import annotations

import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from bridge.errors import ConfigError, LinkError
from drivers.mocap.payload import key_for
from drivers.zenoh_session import free_tcp_endpoint, make_config, open_session

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
IDENTITIES = ("router", "natnet-relay", "bridge", "operator")
SESSION_FILE = {
    "natnet-relay": "zenoh-relay.json5",
    "operator": "zenoh-operator.json5",
    "bridge": "zenoh-bridge.json5",
}
MOCAP_KEY = key_for("hex")
# [s] a sample may take to cross the router on a loaded machine: a liveness bound
ARRIVAL_S = 10.0
# [s] a refused sample is given to (not) arrive after a later allowed one did
QUIET_S = 0.5

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")


def _certs(d: Path, *names: str) -> Path:
    subprocess.run(
        ["sh", str(DEPLOY / "zenoh-certs.sh"), str(d), *names],
        check=True,
        capture_output=True,
        timeout=60,
    )
    return d


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _certs(tmp_path_factory.mktemp("pki") / "lab", *IDENTITIES)


def _tls(pki: Path, name: str, side: str) -> dict[str, Any]:
    """The TLS paths of identity ``name`` in ``pki`` (side: listen or connect)."""
    return {
        "transport/link/tls/root_ca_certificate": str(pki / "ca.pem"),
        f"transport/link/tls/{side}_certificate": str(pki / f"{name}.pem"),
        f"transport/link/tls/{side}_private_key": str(pki / f"{name}.key"),
    }


@pytest.fixture
def router(pki: Path) -> Iterator[tuple[Any, str]]:
    """The shipped router config (TLS, ACL) on a free loopback port."""
    ep = "tls/" + free_tcp_endpoint().split("/", 1)[1]
    s = open_session(
        None, [ep], None, extra=_tls(pki, "router", "listen"),
        config_file=DEPLOY / "zenoh-router.json5",
    )  # fmt: skip
    try:
        yield s, ep
    finally:
        s.close()  # type: ignore[no-untyped-call]


def _client(ep: str, name: str, pki: Path, cert_from: Path | None = None) -> Any:
    """A session with the shipped config of identity ``name``; its own certificate from
    ``cert_from`` when given (it still trusts the lab CA for the router's)."""
    extra = _tls(pki, name, "connect")
    if cert_from is not None:
        own = _tls(cert_from, name, "connect")
        del own["transport/link/tls/root_ca_certificate"]
        extra.update(own)
    return open_session("client", None, [ep], extra=extra, config_file=DEPLOY / SESSION_FILE[name])


class Inbox:
    def __init__(self, session: Any, key: str) -> None:
        self.got: list[bytes] = []
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: Any) -> None:
        with self._lock:
            self.got.append(bytes(sample.payload.to_bytes()))

    def wait_for(self, payload: bytes, timeout_s: float = ARRIVAL_S) -> bool:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            with self._lock:
                if payload in self.got:
                    return True
            time.sleep(0.01)
        return False


def _put_until_seen(pub_session: Any, key: str, inbox: Inbox, payload: bytes) -> bool:
    """Put ``payload`` until it arrives (the subscriber's declaration needs a moment to reach
    the publisher through the router)."""
    t_end = time.monotonic() + ARRIVAL_S
    while time.monotonic() < t_end:
        pub_session.put(key, payload)
        if inbox.wait_for(payload, 0.1):
            return True
    return False


@pytest.mark.timeout(120)
def test_lab_identities_connect_and_get_samples(router: tuple[Any, str], pki: Path) -> None:
    _r, ep = router
    relay, bridge, op = (_client(ep, n, pki) for n in ("natnet-relay", "bridge", "operator"))
    try:
        poses = Inbox(bridge, MOCAP_KEY)
        cmds = Inbox(bridge, "aerograsp/cmd")
        tele = Inbox(op, "aerograsp/telemetry/**")
        assert _put_until_seen(relay, MOCAP_KEY, poses, b"pose 1")
        assert _put_until_seen(op, "aerograsp/cmd", cmds, b'{"cmd": "start"}')
        assert _put_until_seen(bridge, "aerograsp/telemetry/tick", tele, b"tick 1")
    finally:
        for s in (relay, bridge, op):
            s.close()


@pytest.mark.timeout(120)
def test_a_session_without_a_lab_certificate_is_refused(
    router: tuple[Any, str], pki: Path, tmp_path: Path
) -> None:
    _r, ep = router
    rogue = _certs(tmp_path / "rogue", "natnet-relay")  # the right name, another CA
    # a client certificate from another CA (trusting the lab CA for the router's)
    with pytest.raises(LinkError):
        _client(ep, "natnet-relay", pki, cert_from=rogue).close()
    # a plain TLS client without a certificate (it trusts the router's): the router asks for one
    no_cert = {"transport/link/tls/root_ca_certificate": str(pki / "ca.pem")}
    with pytest.raises(LinkError):
        open_session("client", (), [ep], extra=no_cert).close()
    # plain TCP to the TLS port gets nowhere either
    with pytest.raises(LinkError):
        open_session("client", (), ["tcp/" + ep.split("/", 1)[1]]).close()
    # and the lab's own certificate still gets in
    _client(ep, "bridge", pki).close()


@pytest.mark.timeout(120)
def test_acl_only_the_relay_puts_poses_and_only_operators_command(
    router: tuple[Any, str], pki: Path
) -> None:
    r, ep = router
    relay, bridge, op = (_client(ep, n, pki) for n in ("natnet-relay", "bridge", "operator"))
    watcher = _client(ep, "bridge", pki)
    try:
        poses = Inbox(watcher, MOCAP_KEY)
        cmds = Inbox(watcher, "aerograsp/cmd")
        assert _put_until_seen(relay, MOCAP_KEY, poses, b"real 0")
        assert _put_until_seen(op, "aerograsp/cmd", cmds, b"start 0")
        # the bridge (or an operator) forging a pose, the bridge forging a command: refused
        bridge.put(MOCAP_KEY, b"forged by bridge")
        op.put(MOCAP_KEY, b"forged by operator")
        bridge.put("aerograsp/cmd", b"abort by bridge")
        relay.put("aerograsp/cmd", b"abort by relay")
        relay.put(MOCAP_KEY, b"real 1")
        op.put("aerograsp/cmd", b"start 1")
        assert poses.wait_for(b"real 1") and cmds.wait_for(b"start 1")
        time.sleep(QUIET_S)
        assert not {b"forged by bridge", b"forged by operator"} & set(poses.got), poses.got
        assert not {b"abort by bridge", b"abort by relay"} & set(cmds.got), cmds.got
        # the relay inside the router (its own session) streams poses too
        assert _put_until_seen(r, MOCAP_KEY, poses, b"from the router's relay")
    finally:
        for s in (relay, bridge, op, watcher):
            s.close()


def test_configs_refuse_wildcard_listeners_and_missing_certificates(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="every interface"):
        make_config(None, ["tcp/0.0.0.0:7447"], None, config_file=DEPLOY / "zenoh-router.json5")
    # the shipped router config names /etc/aerograsp/zenoh/*, absent here
    with pytest.raises(ConfigError, match="cannot read"):
        make_config(None, ["tls/127.0.0.1:7447"], None, config_file=DEPLOY / "zenoh-router.json5")
    with pytest.raises(ConfigError, match="no such file"):
        make_config(config_file=tmp_path / "none.json5")


@pytest.mark.timeout(120)
def test_natnet_relay_runs_in_the_router_from_its_config(pki: Path, tmp_path: Path) -> None:
    """``aerograsp natnet-relay --zenoh-config <router config>`` (the lab's setup; no Motive
    needed to open the router): it listens with TLS and a lab session connects to it."""
    from drivers.mocap import relay as relay_mod

    ep = "tls/" + free_tcp_endpoint().split("/", 1)[1]
    text = (DEPLOY / "zenoh-router.json5").read_text()
    text = text.replace("/etc/aerograsp/zenoh/", f"{pki}/").replace("tls/192.0.2.10:7447", ep)
    cfg = tmp_path / "zenoh-router.json5"
    cfg.write_text(text)
    args = ["--zenoh-config", str(cfg), "--server", "127.0.0.1", "--command-port", "9",
            "--stats-interval", "0", "--duration", "3"]  # fmt: skip
    rc: list[int] = []
    th = threading.Thread(target=lambda: rc.append(relay_mod.main(args)))
    th.start()
    try:
        t_end = time.monotonic() + ARRIVAL_S
        while True:
            try:
                _client(ep, "bridge", pki).close()
                break
            except LinkError:
                if time.monotonic() > t_end:
                    raise
                time.sleep(0.1)
    finally:
        th.join(timeout=30)
    assert rc == [0]
    # --zenoh-mode router is an accepted choice
    assert relay_mod._parser().parse_args(["--zenoh-mode", "router"]).zenoh_mode == "router"


@pytest.mark.timeout(120)
def test_bridge_opens_its_session_from_its_config(
    router: tuple[Any, str], pki: Path, tmp_path: Path
) -> None:
    """``[mocap] zenoh_config`` names the shipped bridge session file (certificate paths moved
    to the test's): the bridge's session, as ``aerograsp run`` opens it, gets the relay's poses."""
    from bridge.app import config as cfgmod
    from bridge.app.service import open_zenoh_session

    _r, ep = router
    session_file = tmp_path / "zenoh-bridge.json5"
    session_file.write_text(
        (DEPLOY / "zenoh-bridge.json5").read_text().replace("/etc/aerograsp/zenoh/", f"{pki}/")
    )
    cfg = cfgmod.parse(
        f'[mocap]\nmode = "client"\nconnect = ["{ep}"]\nzenoh_config = "{session_file}"\n'
    )
    bridge = open_zenoh_session(cfg)
    relay = _client(ep, "natnet-relay", pki)
    try:
        assert _put_until_seen(relay, MOCAP_KEY, Inbox(bridge, MOCAP_KEY), b"pose")
    finally:
        relay.close()
        bridge.close()
