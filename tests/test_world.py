"""The assembled SITL world, in process: parts, endpoints, the grasp, and the CLI."""

from __future__ import annotations

import json
import math
import struct
import subprocess
import sys

import numpy as np
import pytest

from drivers.arm.dynamixel import control_table as ct
from drivers.zenoh_session import free_tcp_endpoint
from sim.scenario import ClockConfig, WorldConfig
from sim.target import PathKind, TargetPath
from sim.world import World, describe


def _cfg(**kw: object) -> WorldConfig:
    base: dict[str, object] = {
        "clock": ClockConfig(lockstep=True, wait_for_follower=False),
        "mav_port": 0,
        "mav_peer": ("127.0.0.1", 9),  # discard port: nobody listens
        "zenoh_listen": (free_tcp_endpoint(),),
    }
    base.update(kw)
    return WorldConfig(**base)  # type: ignore[arg-type]


@pytest.mark.timeout(60)
def test_full_world_runs_and_reports_endpoints() -> None:
    with World(_cfg()) as w:
        assert w.parts == {
            "zenoh": True,
            "arm": True,
            "servos": True,
            "fc": True,
            "target": True,
            "mocap": True,
        }
        ep = w.endpoints()
        json.dumps(ep)  # one JSON line for scripts
        assert ep["arm_pty"].startswith("/dev/")
        assert ep["natnet"].startswith("127.0.0.1:")
        assert ep["mavlink"]["fc_udp"].startswith("127.0.0.1:")
        assert ep["clock_key"] == "aerograsp/sim/clock"
        assert "aerograsp/mocap/v1/rigid_body/hex" in ep["mocap_keys"]
        assert "MAVLink" in describe(ep)
        p_T0 = w.target.pose()[0]
        w.run_for(1.0)
        assert w.t == pytest.approx(1.0)
        s = w.truth
        assert s is not None and s.on_ground  # disarmed FC: it sits
        assert w.fdm is not None
        assert s.mass_kg == pytest.approx(4.5, rel=1e-6)  # hex + arm point masses
        np.testing.assert_allclose(
            w.fdm.r_oc_B, w.arm.com_offset(w.chain.joint_positions()), atol=1e-9
        )
        # it drives off from rest (a seeded speed around 0.3 m/s, reached at ≤ 0.5 m/s²)
        assert 0.1 < np.linalg.norm(w.target.pose()[0] - p_T0) < 0.3 * 1.15
        assert w.emu.counters.frames_emitted >= 230  # 240 Hz
        assert w.fc.armed is False


@pytest.mark.timeout(60)
def test_world_runs_with_parts_left_out() -> None:
    cfg = _cfg(with_fc=False, with_servos=False, with_mocap=False, with_zenoh=False)
    with World(cfg) as w:
        assert not w.parts.get("fc") and not w.parts.get("servos")
        w.run_for(0.2)
        assert w.truth is not None and w.truth.on_ground
        assert w.truth.mass_kg == pytest.approx(4.5, rel=1e-6)  # stowed arm from the model
        ep = w.endpoints()
        assert ep["mavlink"] is None and ep["arm_pty"] is None and ep["clock_key"] is None


def _hold(w: World, p_ref: np.ndarray) -> None:
    """Test pilot: level attitude PD with the CoM-offset torque fed forward, small-tilt
    position PD, through the rotor table's allocation matrix (sets ``w.u``)."""
    from bridge.core.frames import euler_zyx, quat_to_rot
    from sim.fdm import RotorTable

    f = w.fdm
    s = w.truth
    assert f is not None and s is not None
    A_pinv = np.linalg.pinv(RotorTable.from_params(f.params).allocation_matrix())
    R = quat_to_rot(s.q_IB)
    g, M = f.gravity_mps2, f.mass_kg
    e = s.p_I - p_ref
    phi_d = -(0.25 * e[1] + 0.3 * s.v_I[1])
    theta_d = 0.25 * e[0] + 0.3 * s.v_I[0]
    phi, theta, psi = euler_zyx(R)
    J = np.asarray(f.params.inertia_B) + 0.1
    tau = -J * (100.0 * np.array([phi - phi_d, theta - theta_d, psi]) + 14.0 * s.omega_B)
    tau -= np.cross(f.r_oc_B, M * g * (R.T @ np.array([0.0, 0.0, 1.0])))  # CoM offset
    T_tot = M * (g + 6.0 * e[2] + 4.0 * s.v_I[2]) / max(0.5, R[2, 2])
    T = A_pinv @ np.array([T_tot, *tau])
    w.u = np.array([f.command_for_thrust(float(t)) for t in T])


def _gripper_goal(w: World, opening_m: float) -> None:
    g = w.chain.gripper
    geo = w.chain.gripper_geometry
    count = round(geo.angle_rad(opening_m) / ct.RAD_PER_COUNT) + ct.POS_ZERO
    assert g.write(ct.TORQUE_ENABLE, b"\x01") == 0
    assert g.write(ct.GOAL_POSITION, struct.pack("<i", count)) == 0


@pytest.mark.timeout(60)
def test_grasp_captures_the_cylinder_and_pulls_it_out() -> None:
    from bridge.core.arm_model import Q_READY

    # Hover open-loop 1 m up with the arm ready; the cylinder stands still under the gripper.
    p_E_B = np.array([0.28, 0.0, 0.46])  # Σ_E at Q_READY (arm_model docstring)
    p0 = (0.0, 0.0, -1.0)
    target = TargetPath(PathKind.LINE, 0.0, origin_I=(p_E_B[0], 0.0))
    cfg = _cfg(with_fc=False, with_mocap=False, p0_I=p0, target_path=target)
    with World(cfg) as w:
        for i, q in enumerate(Q_READY):
            w.chain.set_joint_state(i, float(q))
            assert w.chain.joints[i].write(ct.TORQUE_ENABLE, b"\x01") == 0  # holds q
        assert w.fdm is not None
        h_T = w.target.height_T
        p_ee_z = p0[2] + p_E_B[2]
        assert abs(p_ee_z - h_T) < 0.1
        p_ref = np.array(p0)
        w.u = np.full(6, w.fdm.hover_command())
        w.fdm.prime_motors(w.u)
        for _ in range(300):
            _hold(w, p_ref)
            w.step()
        _gripper_goal(w, 0.0)
        for _ in range(3000):
            _hold(w, p_ref)
            w.step()
            if w.captured:
                break
        assert w.captured and not w.pulled_out
        assert w.fdm.mass_kg == pytest.approx(4.5 + 0.09)
        for _ in range(100):
            _hold(w, p_ref)
            w.step()
        assert w.chain.gripper_opening_m() >= 0.06 - 1e-3  # fingers stall on the cylinder
        # climb: the holder resists, then lets go
        f_max = 0.0
        for k in range(3000):
            _hold(w, p_ref + np.array([0.0, 0.0, -min(0.3, k * 0.3e-3)]))
            w.step()
            if w.fdm._applied is not None:
                f_max = max(f_max, float(w.fdm._applied[0][2]))
            if w.pulled_out:
                break
        assert w.pulled_out
        assert f_max >= w.config.pull_out.kinetic_N  # the holder held it back (down, +D)
        assert w.fdm._applied is None
        # the cylinder rides with the gripper
        p_T, _ = w.target.pose()
        assert p_T[2] < w.target.height_T - 0.04
        _gripper_goal(w, 0.12)
        for _ in range(1000):
            _hold(w, p_ref)
            w.step()
            if w.released:
                break
        assert w.released and w.fdm.mass_kg == pytest.approx(4.5)


@pytest.mark.timeout(60)
def test_cli_prints_one_json_line_and_stops() -> None:
    ep = free_tcp_endpoint()
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "bridge.cli",
            "world",
            "--lockstep",
            "--no-wait-for-bridge",
            "--duration",
            "0.3",
            "--mav-port",
            "0",
            "--mav-peer",
            "127.0.0.1:9",
            "--zenoh-listen",
            ep,
            "--scenario",
            "figure8",
            "--profile",
            "px4-com",
        ],
        capture_output=True,
        text=True,
        timeout=50,
        check=False,
    )
    assert out.returncode == 0, out.stderr
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("{")]
    assert len(lines) == 1
    info = json.loads(lines[0])
    assert info["profile"] == "px4-com" and info["scenario"] == "figure8"
    assert info["zenoh_listen"] == [ep]
    assert "stopped at t = 0.300" in out.stdout
    assert math.isfinite(float(out.stdout.split("real-time factor")[1].strip(" )\n")))


@pytest.mark.timeout(60)
def test_limp_joints_sag_in_the_air_only() -> None:
    from bridge.core.arm_model import Q_READY

    cfg = _cfg(with_fc=False, with_mocap=False, with_target=False, p0_I=(0.0, 0.0, -3.0))
    with World(cfg) as w:
        assert w.fdm is not None
        for i, q in enumerate(Q_READY):
            w.chain.set_joint_state(i, float(q))
        w.u = np.full(6, w.fdm.hover_command())
        w.fdm.prime_motors(w.u)
        w.run_for(0.02)
        q0 = w.chain.joint_positions()
        w.run_for(0.2)  # falling slowly; the torque-less arm swings down
        dq = w.chain.joint_positions() - q0
        assert np.abs(dq).max() > 0.02
        # gravity did it: the arm's CoM went down (+z_B, the hex stays level)
        z0 = w.arm.arm_com_B(q0)[2]
        assert w.arm.arm_com_B(w.chain.joint_positions())[2] > z0 + 1e-3
    with World(_cfg(with_fc=False, with_mocap=False, with_target=False)) as w:
        q0 = w.chain.joint_positions()
        w.run_for(0.2)  # on the ground: rests on its bracket
        np.testing.assert_array_equal(w.chain.joint_positions(), q0)


@pytest.mark.timeout(60)
def test_lockstep_world_with_a_clock_follower_and_mocap_subscriber() -> None:
    """The world in its own thread, lockstep; a bridge-side event loop follows its clock over a
    real Zenoh session and receives mocap samples through its lockstep gate: 0.5 s of sim time ≈
    120 frames at 240 Hz, every one handed over by the sim time it was sent for."""
    import asyncio
    import threading

    from drivers.simclock import SimClockFollower
    from drivers.zenoh_session import open_session

    ep = free_tcp_endpoint()
    cfg = _cfg(
        clock=ClockConfig(lockstep=True, wait_for_follower=True),
        zenoh_listen=(ep,),
        with_fc=False,
        with_servos=False,
        natnet_port=None,
    )
    with World(cfg) as w:
        assert w.clock is not None
        clock = w.clock
        sent_at: dict[int, float] = {}  # mocap samples published → world time

        def run_world() -> None:
            key = "aerograsp/mocap/v1/rigid_body/hex"
            for _ in range(500):
                w.step()
                n = w.emu.published.get(key, 0)
                sent_at.setdefault(n, clock.t)

        th = threading.Thread(target=run_world, daemon=True)
        session = open_session("peer", connect=[ep])
        got: list[float] = []
        try:

            async def bridge() -> float:
                fol = SimClockFollower(session)
                await fol.start()
                loop = asyncio.get_running_loop()
                key = "aerograsp/mocap/v1/rigid_body/hex"
                fol.open_channel(key)
                session.declare_subscriber(
                    key,
                    lambda s: loop.call_soon_threadsafe(
                        fol.deliver, key, lambda: got.append(fol.now())
                    ),
                )
                th.start()
                await fol.wait_started(timeout=10.0)

                async def cycle() -> None:
                    for k in range(1, 51):  # a 100 Hz task on sim time
                        await fol.sleep_until(0.01 * k)

                await asyncio.create_task(cycle())
                while th.is_alive():
                    await asyncio.sleep(0.01)
                fol.close()
                return fol.now()

            t_end = asyncio.run(bridge())
        finally:
            session.close()  # type: ignore[no-untyped-call]
        th.join(timeout=10)
        assert w.t == pytest.approx(0.5)
        assert t_end == pytest.approx(0.5, abs=0.002)
        assert 110 <= len(got) <= 121  # 240 Hz mocap, latency ~5 ms, on sim time
        assert got == sorted(got)
        assert clock.handshakes >= 50  # one per 10 ms deadline at least
        # the k-th sample is handed over at the first hand-over after it was sent, within 20 ms
        # (the longest free run): never before it existed, never lost on the way
        for k, t_got in enumerate(got, start=1):
            assert sent_at[k] - 1e-9 <= t_got <= sent_at[k] + 0.020 + 1e-9
