"""Every parameter of the vehicles, the tether, the emulated autopilot and the companion core.

One place, frozen dataclasses, SI units in the field names. Defaults are the paper's Table 1 and
§3.1 values; where the paper is silent the default is a documented choice (see each field).

A field may hold a float or, for a batch of runs, a ``numpy`` array of shape ``(batch,)``;
:func:`stack` builds such a batched copy from a list of scalar parameter sets. Validation
(``__post_init__``) applies element-wise, so an impossible value anywhere in a batch is refused.
Sweeps use :func:`dataclasses.replace`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt

Scalar = float | npt.NDArray[np.float64]
"""A scalar parameter, or an array of shape ``(batch,)`` of them."""

T = TypeVar("T")


class ParameterError(ValueError):
    """An impossible parameter value (the user's input, named in the message)."""


def _check(name: str, value: Any, *, positive: bool = False, nonneg: bool = False) -> None:
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ParameterError(f"{name} must be finite, got {value!r}")
    if positive and not np.all(arr > 0):
        raise ParameterError(f"{name} must be > 0, got {value!r}")
    if nonneg and not np.all(arr >= 0):
        raise ParameterError(f"{name} must be >= 0, got {value!r}")


def _validate_fields(obj: Any, positive: Sequence[str] = (), nonneg: Sequence[str] = ()) -> None:
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, bool | str) or v is None:
            continue
        if isinstance(v, float | int | np.ndarray | np.floating):
            _check(type(obj).__name__ + "." + f.name, v,
                   positive=f.name in positive, nonneg=f.name in nonneg)


@dataclasses.dataclass(frozen=True)
class QuadParams:
    """Rigid-body quadcopter, '+' configuration (paper Table 1).

    Rotor numbering (body frame x forward, y left, z up): 1 at +x (front), 2 at −y (right),
    3 at −x (rear), 4 at +y (left); rotors 1 and 3 spin opposite to 2 and 4.
    """

    mass_kg: Scalar = 1.0
    """m, mass of the quadcopter [kg] (Table 1)."""
    gravity_m_s2: Scalar = 9.81
    """g [m/s²] (Table 1)."""
    arm_length_m: Scalar = 0.35
    """l, distance from the centre of gravity to a rotor axis [m] (Table 1)."""
    thrust_coeff_n_s2: Scalar = 0.001
    """b, rotor thrust = b·ω² [N·s²/rad²] (Table 1, "trust coefficient")."""
    drag_coeff_n_m_s2: Scalar = 0.001
    """d, rotor reaction torque = d·ω² [N·m·s²/rad²] (Table 1)."""
    inertia_x_kg_m2: Scalar = 0.1402
    """I_x [kg·m²] (Table 1)."""
    inertia_y_kg_m2: Scalar = 0.1402
    """I_y [kg·m²] (Table 1)."""
    inertia_z_kg_m2: Scalar = 0.1402
    """I_z [kg·m²] (Table 1)."""
    aero_drag_n_s2_m2: Scalar = 0.0
    """Quadratic body drag, F = −c·|v_air|·v_air [N·s²/m²]. 0: the paper's assumption (4),
    aerodynamic drag neglected. Wind acts on the quad only through this term."""

    def __post_init__(self) -> None:
        _validate_fields(self, positive=[f.name for f in dataclasses.fields(self)
                                         if f.name != "aero_drag_n_s2_m2"],
                         nonneg=["aero_drag_n_s2_m2"])

    @property
    def hover_thrust_n(self) -> Scalar:
        """U_1 at hover with no tether force, m·g [N] (eq. 10)."""
        return self.mass_kg * self.gravity_m_s2


@dataclasses.dataclass(frozen=True)
class MotorParams:
    """Rotor speed dynamics: first-order lag towards the commanded speed, with limits.

    The paper says "six DOF equations of motion for the quadcopter with motor dynamics" but gives
    no motor constants; these are documented choices for a 1 kg class quad.
    """

    time_constant_s: Scalar = 0.02
    """τ_m of ω̇ = (ω_cmd − ω)/τ_m [s]; 20 ms is typical of a 1 kg quad's ESC + motor."""
    max_speed_rad_s: Scalar = 80.0
    """ω_max [rad/s]. With b = 0.001, 4·b·ω_max² = 25.6 N: thrust-to-weight 2.6, enough for
    hover plus the tether pretension with margin for manoeuvres."""
    min_speed_rad_s: Scalar = 0.0
    """ω_min [rad/s]."""

    def __post_init__(self) -> None:
        _validate_fields(self, positive=["time_constant_s", "max_speed_rad_s"],
                         nonneg=["min_speed_rad_s"])
        if not np.all(np.asarray(self.min_speed_rad_s) < np.asarray(self.max_speed_rad_s)):
            raise ParameterError("MotorParams.min_speed_rad_s must be < max_speed_rad_s")


@dataclasses.dataclass(frozen=True)
class LqrParams:
    """Weights of the emulated autopilot's LQR-with-integral position loop (eqs. 19–25).

    The paper gives ``Q = [1 … 1]`` (ten ones, for a 15-state augmented model) and
    ``R = 0.1·I``; we read Q as the identity of the augmented size, 12 + 3 = 15 (reading notes,
    §3.1). ``q_scale`` multiplies that identity and ``r_scale`` is R's diagonal.
    """

    q_scale: Scalar = 1.0
    """Diagonal of Q (identity of size 15 times this) [-]."""
    r_scale: Scalar = 0.1
    """Diagonal of R (4×4) [-] (§3.1)."""

    def __post_init__(self) -> None:
        _validate_fields(self, positive=["q_scale", "r_scale"])


@dataclasses.dataclass(frozen=True)
class RoverParams:
    """Differential-drive ground robot (eqs. 36–38) and its inner P loops (§2.2, §3.1)."""

    half_track_m: Scalar = 0.2
    """L, distance from the centre of gravity to a wheel centre; the wheels are 2L apart [m]
    (Table 1)."""
    max_wheel_speed_m_s: Scalar = 2.0
    """Limit on each wheel's ground speed |V_r|, |V_l| [m/s] (a documented choice, a typical
    small UGV)."""
    speed_gain_1_s: Scalar = 2.0
    """P gain of the speed loop, V̇ = k·(V_cmd − V) [1/s] (§3.1 "gain of 2")."""
    heading_gain_1_s: Scalar = 2.0
    """P gain of the heading loop, ω_cmd = k·wrap(Θ_ref − Θ) [1/s] (§3.1 "gain of 2")."""
    max_speed_m_s: Scalar = 1.5
    """Limit on the commanded linear speed |V| [m/s]."""
    max_turn_rate_rad_s: Scalar = 2.0
    """Limit on the commanded turn rate |ω| [rad/s]."""
    mass_kg: Scalar = 10.0
    """m_2 [kg]; used only when the rover is set to feel the tether's pull."""

    def __post_init__(self) -> None:
        _validate_fields(self, positive=[f.name for f in dataclasses.fields(self)])


def tether_stiffness_n_m(young_modulus_pa: float = 194.10e6, diameter_m: float = 1e-3,
                         length_m: float = 6.0) -> float:
    """k_c = E·A_c/l_c with A_c = π(d_c/2)² (§3.1): ≈ 25.4 N/m for the paper's values."""
    area_m2 = math.pi * (diameter_m / 2.0) ** 2
    return young_modulus_pa * area_m2 / length_m


@dataclasses.dataclass(frozen=True)
class TetherParams:
    """Massless, taut-only linear spring between the two attachment points (eq. 39)."""

    stiffness_n_m: Scalar = dataclasses.field(default_factory=tether_stiffness_n_m)
    """k_c [N/m], from E = 194.10 MPa, d_c = 1 mm, l_c = 6 m (§3.1): 25.41 N/m."""
    rest_length_m: Scalar = 6.0
    """l_0, unstretched length [m] (§3.1 l_c = 6 m)."""
    rover_feels_pull: bool = False
    """The paper assumes the tether moves the quad and not the rover (§2.1). True lets the
    tether's force act on the rover's speed loop through its mass."""

    def __post_init__(self) -> None:
        _validate_fields(self, positive=["stiffness_n_m", "rest_length_m"])


@dataclasses.dataclass(frozen=True)
class AdmittanceParams:
    """Virtual mass-spring-damper of the follower (eqs. 40–41), per horizontal axis."""

    mass_kg: Scalar = 0.1
    """m_v [kg] (§3.1 nominal 0.1 kg)."""
    damping_n_s_m: Scalar = 3.0
    """b_v (c_v) [N·s/m] (§3.1 nominal 3 N·s/m)."""
    stiffness_n_m: Scalar = 0.0002
    """k_v [N/m] (§3.1 nominal 0.0002 N/m)."""

    def __post_init__(self) -> None:
        _validate_fields(self, positive=["mass_kg"], nonneg=["damping_n_s_m", "stiffness_n_m"])


def stack(items: Sequence[T]) -> T:
    """A batched copy of equal-typed frozen dataclasses: each numeric field that differs across
    ``items`` becomes an array of shape ``(len(items),)``; one that is the same everywhere stays
    a scalar. Non-numeric fields (bool, str) must agree across the batch."""
    if not items:
        raise ParameterError("stack() needs at least one parameter set")
    first = items[0]
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(first):  # type: ignore[arg-type]
        vals = [getattr(it, f.name) for it in items]
        if isinstance(vals[0], bool | str) or vals[0] is None:
            if any(v != vals[0] for v in vals):
                raise ParameterError(f"{f.name} must be the same across a batch")
            kwargs[f.name] = vals[0]
        elif dataclasses.is_dataclass(vals[0]):
            kwargs[f.name] = stack(vals)
        elif all(np.array_equal(v, vals[0]) for v in vals):
            kwargs[f.name] = vals[0]   # the same everywhere: keep it scalar (cheaper, exact)
        else:
            kwargs[f.name] = np.asarray(vals, dtype=float)
    return type(first)(**kwargs)


def unstack(item: T, index: int) -> T:
    """Element ``index`` of a batched parameter set, as a scalar set (inverse of :func:`stack`)."""
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(item):  # type: ignore[arg-type]
        v = getattr(item, f.name)
        if isinstance(v, np.ndarray):
            kwargs[f.name] = float(v.reshape(-1)[index]) if v.size > 1 else float(v.reshape(-1)[0])
        elif dataclasses.is_dataclass(v):
            kwargs[f.name] = unstack(v, index)
        else:
            kwargs[f.name] = v
    return type(item)(**kwargs)


def col(value: Scalar) -> npt.NDArray[np.float64]:
    """A parameter shaped to broadcast against ``(batch, n)`` arrays: ``(batch, 1)`` or ``(1,)``."""
    arr = np.asarray(value, dtype=float)
    return arr.reshape(-1, 1) if arr.ndim else arr.reshape(1)


def vec(value: Scalar) -> npt.NDArray[np.float64]:
    """A parameter shaped to broadcast against ``(batch,)`` arrays: ``(batch,)`` or ``(1,)``."""
    return np.asarray(value, dtype=float).reshape(-1)


@dataclasses.dataclass(frozen=True)
class SensorNoiseParams:
    """White Gaussian noise on the telemetry the companion receives (SITL only; 0 = off, the
    paper's noise-free simulation). Standard deviations per component."""

    attitude_rad: Scalar = 0.0
    """On Φ, Θ, Ψ [rad] (a real EKF2 attitude is ~0.005 rad)."""
    rate_rad_s: Scalar = 0.0
    """On the body rates [rad/s]."""
    position_m: Scalar = 0.0
    """On the local position [m] (RTK ~0.02 m)."""
    velocity_m_s: Scalar = 0.0
    """On the local velocity [m/s]."""
    thrust_frac: Scalar = 0.0
    """Relative error on the reported collective thrust [-]."""
    rover_position_m: Scalar = 0.0
    """On the rover's odometry position [m]."""
    rover_heading_rad: Scalar = 0.0
    """On the rover's odometry heading [rad]."""

    def __post_init__(self) -> None:
        _validate_fields(self, nonneg=[f.name for f in dataclasses.fields(self)])

    @functools.cached_property
    def enabled(self) -> bool:
        """Any noise at all (computed once: the parameters are frozen; sense reads it for
        every sample)."""
        return any(np.any(np.asarray(getattr(self, f.name)) > 0)
                   for f in dataclasses.fields(self))


@dataclasses.dataclass(frozen=True)
class WindParams:
    """Wind acting on the quad through :attr:`QuadParams.aero_drag_n_s2_m2` (SITL only; off by
    default as in the paper): a steady vector plus first-order Gauss–Markov gusts per axis."""

    steady_x_m_s: Scalar = 0.0
    """Steady wind towards +x (east) [m/s]."""
    steady_y_m_s: Scalar = 0.0
    """Steady wind towards +y (north) [m/s]."""
    gust_std_m_s: Scalar = 0.0
    """Stationary standard deviation of the gust per horizontal axis [m/s]."""
    gust_time_constant_s: Scalar = 2.0
    """Correlation time of the gusts [s]."""

    def __post_init__(self) -> None:
        _validate_fields(self, positive=["gust_time_constant_s"], nonneg=["gust_std_m_s"])

    @functools.cached_property
    def enabled(self) -> bool:
        """Any wind at all (computed once: the parameters are frozen)."""
        return bool(np.any(np.asarray(self.steady_x_m_s) != 0)
                    or np.any(np.asarray(self.steady_y_m_s) != 0)
                    or np.any(np.asarray(self.gust_std_m_s) > 0))


@dataclasses.dataclass(frozen=True)
class WorldParams:
    """Everything the simulated world needs: both vehicles, the tether, the autopilot's loop,
    sensor noise and wind, and the physics step."""

    quad: QuadParams = dataclasses.field(default_factory=QuadParams)
    motor: MotorParams = dataclasses.field(default_factory=MotorParams)
    lqr: LqrParams = dataclasses.field(default_factory=LqrParams)
    rover: RoverParams = dataclasses.field(default_factory=RoverParams)
    tether: TetherParams = dataclasses.field(default_factory=TetherParams)
    noise: SensorNoiseParams = dataclasses.field(default_factory=SensorNoiseParams)
    wind: WindParams = dataclasses.field(default_factory=WindParams)
    physics_dt_s: float = 0.004
    """Fixed RK4 step [s]. Halving it to 2 ms moves a 60 s tethered trajectory by ~40 µm
    (tests/test_world.py::test_step_halving); 4 ms keeps a 50 Hz control tick at 5 steps."""

    def __post_init__(self) -> None:
        _check("WorldParams.physics_dt_s", self.physics_dt_s, positive=True)
        if self.wind.enabled and not np.all(np.asarray(self.quad.aero_drag_n_s2_m2) > 0):
            raise ParameterError("wind is set but QuadParams.aero_drag_n_s2_m2 is 0: the wind "
                                 "would have no effect; set a drag coefficient (e.g. 0.05)")


def replace_dotted(obj: T, dotted: str, value: Any) -> T:
    """``obj`` with the field at ``dotted`` (``"admittance.mass_kg"``) set to ``value``, through
    nested frozen dataclasses. Numbers are coerced to float for float fields; bool fields take
    only bools. ParameterError names an unknown key or a wrong type (and validation errors pass
    through)."""
    head, _, rest = dotted.partition(".")
    if not dataclasses.is_dataclass(obj) or head not in {f.name for f in
                                                         dataclasses.fields(obj)}:
        raise ParameterError(f"unknown parameter {dotted!r} on {type(obj).__name__}")
    if rest:
        new: Any = replace_dotted(getattr(obj, head), rest, value)
        return dataclasses.replace(obj, **{head: new})  # type: ignore[type-var]
    current = getattr(obj, head)
    if isinstance(current, bool) and not isinstance(value, bool):
        raise ParameterError(f"{dotted} expects true/false, got {value!r}")
    if isinstance(current, float | int) and not isinstance(current, bool):
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise ParameterError(f"{dotted} expects a number, got {value!r}")
        value = float(value)
    return dataclasses.replace(obj, **{head: value})  # type: ignore[type-var]
