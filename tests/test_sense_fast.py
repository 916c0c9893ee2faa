"""The SITL's per-tick fast paths on Python floats give the numpy references' bits.

sitl/sense.py ``quad_telemetry_1`` / ``rover_telemetry_1`` against ``quad_telemetry`` /
``rover_telemetry``, sitl/host.py ``WorldHost.truth`` against ``world.tether_force_on_quad_n``
and ``np.linalg.norm``, and sitl/mavlink_autopilot.py ``Snapshot.from_telemetry`` against
``Snapshot.from_telemetry_reference``: every value compared as bits (``tobytes``), over states
from hover to far off it, with and without sensor noise, including exact zeros (where the
sign of a zero is the question).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core.params import SensorNoiseParams, TetherParams, WorldParams
from companion.core.telemetry import QuadTelemetry
from sitl import autopilot, sense, world
from sitl.host import WorldHost
from sitl.loop import N_NOISE_QUAD, N_NOISE_ROVER
from sitl.mavlink_autopilot import Snapshot, _rot_to_quat, _rot_to_quat_rows

PROPS = settings(deadline=None, max_examples=300)

NOISE = SensorNoiseParams(attitude_rad=0.005, rate_rad_s=0.02, position_m=0.02,
                          velocity_m_s=0.05, thrust_frac=0.02, rover_position_m=0.03,
                          rover_heading_rad=0.01)
MODELS = {False: world.build(WorldParams()), True: world.build(WorldParams(noise=NOISE))}

# a component: mostly ordinary magnitudes, sometimes an exact (signed) zero or a large one
component = st.one_of(st.floats(-4.0, 4.0, allow_nan=False), st.sampled_from([0.0, -0.0]),
                      st.floats(-1e3, 1e3, allow_nan=False))
angle = st.one_of(st.floats(-4.0, 4.0, allow_nan=False), st.sampled_from([0.0, -0.0]))
rows = st.lists(component, min_size=world.N_WORLD, max_size=world.N_WORLD)
setpoints = st.lists(component, min_size=7, max_size=7)
draws = st.lists(st.floats(-5.0, 5.0, allow_nan=False), min_size=N_NOISE_QUAD + N_NOISE_ROVER,
                 max_size=N_NOISE_QUAD + N_NOISE_ROVER)


def _bits(*arrays: object) -> list[bytes]:
    return [np.asarray(a, dtype=np.float64).tobytes() for a in arrays]


def _same(a: object, b: object) -> None:
    for f in dataclasses.fields(a):  # type: ignore[arg-type]
        assert _bits(getattr(a, f.name)) == _bits(getattr(b, f.name)), f.name
        assert np.shape(getattr(a, f.name)) == np.shape(getattr(b, f.name)), f.name


@PROPS
@given(rows, setpoints, draws, st.booleans())
def test_telemetry_on_floats_is_numpys(row: list[float], sp: list[float], d: list[float],
                                       noisy: bool) -> None:
    wm = MODELS[noisy]
    c = sense.batch1(wm)
    assert c is not None
    x, nd = np.array([row]), np.array([d]) if noisy else None
    ref_q = sense.quad_telemetry(x, np.array([sp]), wm, None if nd is None else nd[:, :13])
    ref_r = sense.rover_telemetry(x, wm, None if nd is None else nd[:, 13:])
    fast_q = sense.quad_telemetry_1(row, sp, c, d[:13] if noisy else None)
    fast_r = sense.rover_telemetry_1(row, c, d[13:] if noisy else None)
    _same(ref_q, fast_q)
    _same(ref_r, fast_r)


small = st.floats(-0.5, 0.5, allow_nan=False)


@PROPS
@given(st.lists(small, min_size=world.N_WORLD, max_size=world.N_WORLD),
       st.lists(small, min_size=7, max_size=7), st.floats(-4.0, 4.0))
def test_thrust_command_on_floats_is_numpys(dx: list[float], sp: list[float],
                                            yaw: float) -> None:
    """Near hover, where the thrust is not clipped: the LQR-I thrust row (a 15-term sum whose
    order shows in the last bits) and the yaw wrap, against autopilot.wrench_command."""
    wm = MODELS[False]
    c = sense.batch1(wm)
    assert c is not None
    x = world.initial_state(wm, 1) + np.array([dx])
    x[0, 4] += yaw
    s = np.array([sp]) + np.array([[0.0, 0.0, x[0, 10], 0.0, 0.0, 0.0, -yaw]])
    ref = autopilot.wrench_command(x[:, :12], x[:, world.INTEG], s, wm.gains, wm.params.quad)
    assert _bits(sense.collective_thrust_n_1(x[0].tolist(), s[0].tolist(), c)) == _bits(ref[0, 0])
    assert 0.0 < sense.thrust_norm_1(x[0].tolist(), s[0].tolist(), c) < 1.0


def test_thrust_clip_and_batched_models() -> None:
    """Far below and above the thrust range the clip bites (0 and 1), and a batched model has
    no float form (the host keeps numpy for it)."""
    wm = MODELS[False]
    c = sense.batch1(wm)
    assert c is not None
    row = world.initial_state(wm, 1)[0].tolist()
    for dz, want in ((+1e3, 1.0), (-1e3, 0.0)):   # setpoint far above / below
        sp = [0.0, 0.0, row[10] + dz, 0.0, 0.0, 0.0, 0.0]
        assert sense.thrust_norm_1(row, sp, c) == want
        ref = sense.quad_telemetry(np.array([row]), np.array([sp]), wm).thrust_norm[0]
        assert ref == want
    batched = world.build(WorldParams(noise=SensorNoiseParams(position_m=np.array([0.0, 0.1]))))
    assert sense.batch1(batched) is None


HOSTS = [WorldHost(WorldParams(tether=TetherParams(rest_length_m=l0)), np.zeros(3), np.zeros(3))
         for l0 in (0.5, 3.0, 10.0)]


@PROPS
@given(rows, st.sampled_from(range(len(HOSTS))))
def test_truth_on_floats_is_numpys(row: list[float], which: int) -> None:
    host = HOSTS[which]
    host.x = np.array([row])
    tr = host.truth()
    qp = host.x[0, world.QUAD_POS]
    rp = world.rover_attach_m(host.x)[0]
    assert _bits(tr.tether_force_on_quad_n) == _bits(world.tether_force_on_quad_n(host.x,
                                                                                  host.model)[0])
    assert _bits(tr.tether_length_m) == _bits(float(np.linalg.norm(qp - rp)))
    assert _bits(tr.rover_pose, tr.quad_pos_m) == _bits(
        host.x[0, world.ROVER.start:world.ROVER.start + 3], qp)


def test_truth_coincident_ends() -> None:
    """Quad on the rover: length 0, no direction, no force (the reference's where-branch)."""
    host = WorldHost(WorldParams(), np.zeros(3), np.zeros(3))
    host.x[0, :] = 0.0
    tr = host.truth()
    assert _bits(tr.tether_force_on_quad_n) == _bits(world.tether_force_on_quad_n(host.x,
                                                                                  host.model)[0])
    assert tr.tether_length_m == 0.0


vec3 = st.lists(component, min_size=3, max_size=3)


@PROPS
@given(st.lists(angle, min_size=3, max_size=3), vec3, vec3, vec3, vec3, vec3,
       st.floats(0.0, 1.0), st.one_of(st.none(), vec3), st.sampled_from([0.02, 0.0, 0.013]))
def test_snapshot_on_floats_is_numpys(att: list[float], rates: list[float], pos: list[float],
                                      vel: list[float], home: list[float], _unused: list[float],
                                      thrust: float, prev: list[float] | None,
                                      dt: float) -> None:
    tel = QuadTelemetry(att_rad=np.array([att]), rates_rad_s=np.array([rates]),
                        pos_m=np.array([pos]), vel_m_s=np.array([vel]),
                        thrust_norm=np.array([thrust]))
    pv = None if prev is None else np.array(prev)
    args = (1.5, tel, np.array(home), pv, dt, 9.81)
    _same(Snapshot.from_telemetry_reference(*args), Snapshot.from_telemetry(*args))


@PROPS
@given(st.lists(angle, min_size=3, max_size=3))
def test_quaternion_on_floats_is_numpys(att: list[float]) -> None:
    """Every branch of Shepperd's method (the angles reach each diagonal's maximum)."""
    from companion.core import model as m
    r = m.rotation_zyx(*(np.array(a) for a in att))
    assert _bits(_rot_to_quat_rows(r.tolist())) == _bits(_rot_to_quat(r))


@PROPS
@given(st.floats(-10.0, 10.0), st.floats(0.0, 0.05), st.lists(st.floats(-1e-9, 1e-9),
                                                              min_size=4, max_size=4))
def test_rover_odometry_payload_is_the_references(yaw: float, heading_sigma: float,
                                                  jitter: list[float]) -> None:
    """RoverCore._odometry (covariances rebuilt only when wz's variance changes, the
    quaternion on floats) encodes the bytes the reference functions give, tick after tick
    with the stamps' differences jittered in their last bits."""
    from protocols import frames, ros2
    from sitl.rover_node import RoverCore, RoverNodeParams, odom_covariances
    core = RoverCore(HOSTS[0], RoverNodeParams(heading_sigma_rad=heading_sigma))
    for k, j in enumerate(jitter):
        now = 0.02 * (k + 1) + j
        prev = core._prev_yaw
        out = core._odometry(now, 7, np.array([1.0, -2.0]), yaw + 0.1 * k, 0.4)
        dt = 0.02 if prev is None else now - prev[0]
        wz = 0.0 if prev is None else frames.wrap_pi(yaw + 0.1 * k - prev[1]) / dt
        pose_cov, twist_cov = odom_covariances(core.params, dt)
        ref = ros2.OdometryMsg(
            stamp_ns=7, frame_id=core.params.odom_frame_id,
            child_frame_id=core.params.base_frame_id, position_enu_m=(1.0, -2.0, 0.0),
            orientation_enu_flu_wxyz=ros2.quat_wxyz(frames.yaw_enu_to_quat_enu_flu(
                yaw + 0.1 * k)),
            linear_flu_m_s=(0.4, 0.0, 0.0), angular_flu_rad_s=(0.0, 0.0, wz),
            pose_covariance=pose_cov, twist_covariance=twist_cov)
        assert out.payload == ros2.encode_odometry(ref)
