"""sd_notify against a fake NOTIFY_SOCKET (an AF_UNIX datagram socket, as systemd listens)."""

import socket

from bridge.app.sdnotify import SdNotifier


def test_ready_watchdog_status_reach_the_socket(tmp_path, monkeypatch):
    path = str(tmp_path / "notify")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(path)
    srv.settimeout(2.0)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    n = SdNotifier()
    assert n.enabled and n.watchdog_interval_s() == 1.0
    assert n.ready("flying")
    assert srv.recv(256) == b"READY=1\nSTATUS=flying"
    assert n.watchdog()
    assert srv.recv(256) == b"WATCHDOG=1"
    assert n.stopping()
    assert srv.recv(256) == b"STOPPING=1"
    n.close()
    srv.close()


def test_abstract_socket(monkeypatch):
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind("\0aerograsp-test-notify")
    srv.settimeout(2.0)
    n = SdNotifier("@aerograsp-test-notify")
    assert n.ready()
    assert srv.recv(64) == b"READY=1"
    srv.close()


def test_no_socket_is_a_noop(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    n = SdNotifier()
    assert not n.enabled
    assert not n.ready() and not n.watchdog()
    assert n.watchdog_interval_s() is None


def test_dead_socket_counts_errors(tmp_path):
    n = SdNotifier(str(tmp_path / "nobody-listens"))
    assert not n.ready()
    assert n.errors == 1
