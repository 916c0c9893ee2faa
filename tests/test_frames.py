"""Frame conversions ENU/FLU ↔ NED/FRD against hand values and scipy's Rotation as oracle.

Tolerances: 1e-12 absolute on unit-scale vectors and angles (a few ulps of float64 after one
or two products); round trips of pure permutations/sign flips are exact.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import array_shapes, arrays
from scipy.spatial.transform import Rotation

from protocols import frames

TOL = 1e-12
PROPS = settings(deadline=None, max_examples=200)

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)
angles = st.floats(min_value=-50.0, max_value=50.0, allow_nan=False, allow_infinity=False)
vec_batches = arrays(
    np.float64, array_shapes(min_dims=1, max_dims=3).map(lambda s: (*s, 3)), elements=finite
)


@st.composite
def quats(draw: st.DrawFn) -> np.ndarray:
    """Random rotation quaternions (w, x, y, z), not all unit: the norm must be preserved."""
    q = np.array(draw(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4)))
    n = np.linalg.norm(q)
    if n < 1e-3:
        q = np.array([1.0, 0.0, 0.0, 0.0])
        n = 1.0
    return q / n * draw(st.floats(0.5, 2.0))


def angle_diff(a: float | np.ndarray, b: float | np.ndarray) -> np.ndarray:
    return np.abs(frames.wrap_pi(np.asarray(a) - np.asarray(b)))


def rotate(q_wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Oracle rotation of v by q through scipy (which is scalar-last)."""
    w, x, y, z = q_wxyz
    return Rotation.from_quat([x, y, z, w]).apply(v)


# --- world and body vectors ------------------------------------------------------------------


def test_enu_to_ned_axes() -> None:
    east, north, up = np.eye(3)
    np.testing.assert_array_equal(frames.enu_to_ned(east), [0.0, 1.0, 0.0])  # NED y is east
    np.testing.assert_array_equal(frames.enu_to_ned(north), [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(frames.enu_to_ned(up), [0.0, 0.0, -1.0])
    np.testing.assert_array_equal(frames.ned_to_enu([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])


def test_flu_to_frd_axes() -> None:
    forward, left, up = np.eye(3)
    np.testing.assert_array_equal(frames.flu_to_frd(forward), [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(frames.flu_to_frd(left), [0.0, -1.0, 0.0])  # left = -right
    np.testing.assert_array_equal(frames.flu_to_frd(up), [0.0, 0.0, -1.0])
    # A CCW yaw rate (FLU +z) is a negative FRD yaw rate.
    np.testing.assert_array_equal(frames.flu_to_frd([0.0, 0.0, 0.3]), [0.0, 0.0, -0.3])
    np.testing.assert_array_equal(frames.frd_to_flu([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])


@PROPS
@given(vec_batches)
def test_vector_round_trips_are_exact(v: np.ndarray) -> None:
    np.testing.assert_array_equal(frames.ned_to_enu(frames.enu_to_ned(v)), v)
    np.testing.assert_array_equal(frames.enu_to_ned(frames.ned_to_enu(v)), v)
    np.testing.assert_array_equal(frames.frd_to_flu(frames.flu_to_frd(v)), v)
    np.testing.assert_array_equal(frames.flu_to_frd(frames.frd_to_flu(v)), v)


@PROPS
@given(vec_batches)
def test_vector_batch_equals_rows(v: np.ndarray) -> None:
    flat = v.reshape(-1, 3)
    for fn in (frames.enu_to_ned, frames.ned_to_enu, frames.flu_to_frd, frames.frd_to_flu):
        batch = fn(v)
        assert batch.shape == v.shape
        rows = np.array([fn(row) for row in flat]).reshape(v.shape)
        np.testing.assert_array_equal(batch, rows)


def test_conversions_return_new_arrays() -> None:
    v = np.array([1.0, 2.0, 3.0])
    out = frames.enu_to_ned(v)
    out[:] = 0.0
    np.testing.assert_array_equal(v, [1.0, 2.0, 3.0])


@pytest.mark.parametrize(
    "fn",
    [frames.enu_to_ned, frames.ned_to_enu, frames.flu_to_frd, frames.frd_to_flu],
)
@pytest.mark.parametrize("bad", [1.0, [1.0, 2.0], np.zeros((2, 4))])
def test_vectors_must_have_last_axis_3(fn, bad) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        fn(bad)


# --- yaw -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("yaw_enu", "yaw_ned"),
    [
        (0.0, math.pi / 2),  # east
        (math.pi / 2, 0.0),  # north
        (math.pi, -math.pi / 2),  # west
        (-math.pi / 2, -math.pi),  # south: π wraps to -π
        (math.pi / 4, math.pi / 4),  # north-east is the fixed point
        (3 * math.pi / 4, -math.pi / 4),  # north-west
    ],
)
def test_yaw_compass_points(yaw_enu: float, yaw_ned: float) -> None:
    assert frames.yaw_enu_to_ned(yaw_enu) == pytest.approx(yaw_ned, abs=TOL)
    assert angle_diff(frames.yaw_ned_to_enu(yaw_ned), yaw_enu) < TOL


@PROPS
@given(angles)
def test_yaw_agrees_with_heading_vector(yaw_enu: float) -> None:
    """Oracle: the heading unit vector converted with enu_to_ned points at the NED yaw."""
    heading_ned = frames.enu_to_ned([math.cos(yaw_enu), math.sin(yaw_enu), 0.0])
    yaw_ned_oracle = math.atan2(heading_ned[1], heading_ned[0])  # from north toward east
    assert angle_diff(frames.yaw_enu_to_ned(yaw_enu), yaw_ned_oracle) < TOL


@PROPS
@given(angles)
def test_yaw_round_trip_and_range(yaw: float) -> None:
    for fn, inv in (
        (frames.yaw_enu_to_ned, frames.yaw_ned_to_enu),
        (frames.yaw_ned_to_enu, frames.yaw_enu_to_ned),
    ):
        out = fn(yaw)
        assert isinstance(out, float)
        assert -math.pi <= out < math.pi
        assert angle_diff(inv(out), yaw) < TOL


@PROPS
@given(arrays(np.float64, array_shapes(max_dims=2), elements=angles))
def test_yaw_vectorised_equals_scalar(yaw: np.ndarray) -> None:
    out = frames.yaw_enu_to_ned(yaw)
    assert out.shape == yaw.shape
    np.testing.assert_array_equal(
        out.reshape(-1), [frames.yaw_enu_to_ned(float(y)) for y in yaw.reshape(-1)]
    )


@PROPS
@given(st.floats(min_value=-1e4, max_value=1e4, allow_nan=False))
def test_wrap_pi(angle: float) -> None:
    w = frames.wrap_pi(angle)
    assert -math.pi <= w < math.pi
    assert math.isclose(math.cos(w), math.cos(angle), abs_tol=1e-9)
    assert math.isclose(math.sin(w), math.sin(angle), abs_tol=1e-9)


def test_wrap_pi_edges() -> None:
    assert frames.wrap_pi(math.pi) == -math.pi
    assert frames.wrap_pi(-math.pi) == -math.pi
    below = np.nextafter(-math.pi, -4.0)  # just below -π wraps to just below +π, never to +π
    assert -math.pi <= frames.wrap_pi(below) < math.pi
    np.testing.assert_allclose(
        frames.wrap_pi([0.0, 2 * math.pi, 7.0]), [0.0, 0.0, 7.0 - 2 * math.pi], atol=TOL
    )


# --- quaternions -----------------------------------------------------------------------------


def test_quat_multiply_matches_scipy() -> None:
    rng = np.random.default_rng(7)
    p, q = Rotation.random(2, random_state=rng).as_quat()  # scalar last
    p_wxyz, q_wxyz = np.roll(p, 1), np.roll(q, 1)
    expected = (Rotation.from_quat(p) * Rotation.from_quat(q)).as_quat()
    got = frames.quat_multiply(p_wxyz, q_wxyz)
    # Same rotation up to the quaternion sign.
    assert (
        min(np.abs(got - np.roll(expected, 1)).max(), np.abs(got + np.roll(expected, 1)).max())
        < TOL
    )


def test_identity_orientation_maps_to_the_frame_change() -> None:
    """A rover facing east, level: in NED/FRD its x points east, y south, z down."""
    q_ned_frd = frames.quat_enu_flu_to_ned_frd([1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(rotate(q_ned_frd, [1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], atol=TOL)
    np.testing.assert_allclose(rotate(q_ned_frd, [0.0, 1.0, 0.0]), [-1.0, 0.0, 0.0], atol=TOL)
    np.testing.assert_allclose(rotate(q_ned_frd, [0.0, 0.0, 1.0]), [0.0, 0.0, 1.0], atol=TOL)


@PROPS
@given(quats(), st.lists(st.floats(-10.0, 10.0), min_size=3, max_size=3))
def test_quat_conversion_agrees_with_vector_conversions(
    q_enu_flu: np.ndarray, v_frd: list[float]
) -> None:
    """Oracle: rotating an FRD vector with q_ned_frd equals FRD→FLU, rotate with q_enu_flu,
    ENU→NED."""
    unit = q_enu_flu / np.linalg.norm(q_enu_flu)
    q_ned_frd = frames.quat_enu_flu_to_ned_frd(unit)
    expected = frames.enu_to_ned(rotate(unit, frames.frd_to_flu(v_frd)))
    np.testing.assert_allclose(rotate(q_ned_frd, np.array(v_frd)), expected, atol=1e-9)


@PROPS
@given(quats())
def test_quat_round_trip_is_exact_up_to_rounding(q: np.ndarray) -> None:
    there = frames.quat_enu_flu_to_ned_frd(q)
    assert np.linalg.norm(there) == pytest.approx(np.linalg.norm(q), rel=1e-12)
    np.testing.assert_allclose(frames.quat_ned_frd_to_enu_flu(there), q, atol=TOL)  # same sign
    np.testing.assert_allclose(
        frames.quat_enu_flu_to_ned_frd(frames.quat_ned_frd_to_enu_flu(q)), q, atol=TOL
    )


def test_quat_batch_equals_rows() -> None:
    q = np.roll(
        Rotation.random(12, random_state=np.random.default_rng(3)).as_quat(), 1, axis=-1
    ).reshape(3, 4, 4)
    batch = frames.quat_enu_flu_to_ned_frd(q)
    assert batch.shape == (3, 4, 4)
    rows = np.array([frames.quat_enu_flu_to_ned_frd(r) for r in q.reshape(-1, 4)]).reshape(q.shape)
    np.testing.assert_allclose(batch, rows, atol=0.0)


@pytest.mark.parametrize(
    "fn",
    [
        frames.quat_enu_flu_to_ned_frd,
        frames.quat_ned_frd_to_enu_flu,
        frames.quat_enu_flu_to_yaw_enu,
    ],
)
def test_quaternions_must_have_last_axis_4(fn) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=r"\(w, x, y, z\)"):
        fn([1.0, 0.0, 0.0])


# --- yaw ↔ quaternion ------------------------------------------------------------------------


@PROPS
@given(angles)
def test_yaw_quat_round_trip(yaw_enu: float) -> None:
    q = frames.yaw_enu_to_quat_enu_flu(yaw_enu)
    assert q.shape == (4,)
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=TOL)
    assert angle_diff(frames.quat_enu_flu_to_yaw_enu(q), yaw_enu) < TOL
    # Oracle: the body x axis points along (cos ψ, sin ψ, 0) in ENU.
    np.testing.assert_allclose(
        rotate(q, [1.0, 0.0, 0.0]), [math.cos(yaw_enu), math.sin(yaw_enu), 0.0], atol=TOL
    )


@PROPS
@given(angles)
def test_yaw_quat_commutes_with_frame_change(yaw_enu: float) -> None:
    """ENU yaw → q_enu_flu → q_ned_frd has the NED yaw yaw_enu_to_ned(ψ) (scipy ZYX Euler)."""
    q_ned = frames.quat_enu_flu_to_ned_frd(frames.yaw_enu_to_quat_enu_flu(yaw_enu))
    w, x, y, z = q_ned
    yaw_ned, pitch, roll = Rotation.from_quat([x, y, z, w]).as_euler("ZYX")
    assert angle_diff(yaw_ned, frames.yaw_enu_to_ned(yaw_enu)) < 1e-9
    assert abs(pitch) < 1e-9
    assert abs(roll) < 1e-9


@PROPS
@given(quats())
def test_yaw_from_quat_is_heading_of_body_x(q: np.ndarray) -> None:
    """Oracle: the horizontal direction of the rotated body x axis (any quaternion norm)."""
    x_enu = rotate(q / np.linalg.norm(q), [1.0, 0.0, 0.0])
    assume(math.hypot(x_enu[0], x_enu[1]) > 1e-3)  # yaw is undefined pointing straight up/down
    yaw_oracle = math.atan2(x_enu[1], x_enu[0])
    assert angle_diff(frames.quat_enu_flu_to_yaw_enu(q), yaw_oracle) < 1e-9


@PROPS
@given(quats())
def test_yaw_from_a_float_tuple_is_the_array_path_bit_for_bit(q: np.ndarray) -> None:
    """A (w, x, y, z) tuple of Python floats (a decoded Odometry's) takes the float path:
    the same bits as the numpy path, returned as a Python float."""
    t = tuple(float(c) for c in q)
    fast = frames.quat_enu_flu_to_yaw_enu(t)
    ref = frames.quat_enu_flu_to_yaw_enu(np.array(t))
    assert type(fast) is float and (fast == ref or (math.isnan(fast) and math.isnan(ref)))


def test_yaw_quat_vectorised() -> None:
    yaw = np.linspace(-3.0, 3.0, 7).reshape(7, 1)
    q = frames.yaw_enu_to_quat_enu_flu(yaw)
    assert q.shape == (7, 1, 4)
    back = frames.quat_enu_flu_to_yaw_enu(q)
    assert isinstance(back, np.ndarray)
    np.testing.assert_allclose(back, yaw, atol=TOL)
