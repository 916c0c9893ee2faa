"""Evaluation metrics of the paper (§3.2): RMS position error, phase synchronisation, transients.

* :func:`rms_error_m` — RMS of the leader–follower position error (eq. 49).
* :func:`sync_index` — phase synchronisation index of eq. 50, the mean resultant length R of
  the leader–follower relative phase taken from the Hilbert transform.
* :func:`rise_time_s`, :func:`overshoot_pct`, :func:`settling_time_s` and :func:`step_info` —
  the transient metrics of §4.4 on a step-like response.

Naming of the sync index
    The paper calls the quantity of eq. 50 "circular variance (CV)" (and, in §4.2/Table 2,
    "coefficient of variation"). It is ``|mean(exp(iΔφ))|``, in [0, 1] with 1 = in phase: in
    circular statistics that is the *mean resultant length* R, and the circular variance is
    1 − R (``/work/shared/paper/ERRATA.md``). :class:`SyncResult` therefore carries both:
    ``r`` is the paper's "CV" (compare it with Table 2 and Fig. 6c), ``circular_variance`` is
    1 − R under its statistical name.

Units and conventions
    Positions in metres, times in seconds, phases in radians. Samples are assumed uniformly
    spaced in time for the sync index (the Hilbert transform and :func:`numpy.gradient` with
    unit spacing rely on it; the phase does not depend on the sampling rate). Every function is
    pure: numpy/scipy only, no I/O, no state.

Errors versus nan
    Arguments that are malformed — wrong shapes, too few samples, options out of range, a time
    vector that is not finite and strictly increasing — raise :class:`ValueError` with a message.
    Well-formed data from which a metric cannot be computed give ``nan``, so a parameter sweep
    never aborts on one bad run: an axis whose signal has zero variance (Hilbert phase
    undefined) or contains a non-finite sample, a zero step size, a response that never
    reaches a threshold or never settles. Non-finite positions propagate through the RMS
    error as IEEE arithmetic does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
import scipy.signal

FloatArray = npt.NDArray[np.float64]
SyncVariant = Literal["mean_removed", "detrended", "velocity"]

SYNC_VARIANTS: tuple[str, ...] = ("mean_removed", "detrended", "velocity")
"""Accepted values of ``sync_index(variant=...)``; the first is the default (ERRATA, eq. 50)."""

SYNC_MIN_SAMPLES = 4
"""Fewest time samples :func:`sync_index` accepts per signal (before trimming)."""

_SHAPES_MSG = "(n,), (n, d) or (batch, n, d)"


# --------------------------------------------------------------------------------------------
# shape handling shared by the RMS error and the sync index
# --------------------------------------------------------------------------------------------


def _as_batched(name: str, x: npt.ArrayLike) -> tuple[FloatArray, int]:
    """Return ``x`` as a float64 array ``(batch, n, d)`` and the number of dimensions it had."""
    if np.iscomplexobj(x):
        raise ValueError(f"{name} must be real-valued, got a complex array")
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 1:
        out = a[None, :, None]
    elif a.ndim == 2:
        out = a[None]
    elif a.ndim == 3:
        out = a
    else:
        raise ValueError(f"{name} must have shape {_SHAPES_MSG}; got shape {a.shape}")
    if 0 in out.shape:
        raise ValueError(f"{name} must not be empty; got shape {a.shape}")
    return out, a.ndim


def _pair(
    leader: npt.ArrayLike, follower: npt.ArrayLike, min_samples: int
) -> tuple[FloatArray, FloatArray, int]:
    """Validate a leader/follower pair; return both as ``(batch, n, d)`` and the input ndim."""
    lead, ndim = _as_batched("leader", leader)
    foll, _ = _as_batched("follower", follower)
    if np.shape(leader) != np.shape(follower):
        raise ValueError(
            f"leader and follower must have the same shape; got {np.shape(leader)} "
            f"and {np.shape(follower)}"
        )
    n = lead.shape[1]
    if n < min_samples:
        raise ValueError(
            f"need at least {min_samples} time samples along the time axis; got {n} "
            f"(shape {np.shape(leader)}; expected {_SHAPES_MSG})"
        )
    return lead, foll, ndim


# --------------------------------------------------------------------------------------------
# eq. 49: RMS position error
# --------------------------------------------------------------------------------------------


def _rms_single(diff: FloatArray) -> tuple[float, FloatArray]:
    """Total and per-axis RMS of one run's error ``diff`` ``(n, d)`` [m]."""
    sq = diff * diff
    total = float(np.sqrt(np.mean(np.sum(sq, axis=1))))  # eq. 49
    per_axis = np.sqrt(np.mean(sq, axis=0))  # eq. 49, one component at a time
    return total, per_axis


def rms_error_m(
    leader_xy: npt.ArrayLike, follower_xy: npt.ArrayLike
) -> tuple[float | FloatArray, FloatArray]:
    """RMS of the leader–follower position error, eq. 49.

    ``e_p = sqrt((1/n) Σ_k ‖x_1,k − x_2,k‖²)``: the square root of the time mean of the squared
    Euclidean distance between the two robots, together with the same quantity for each
    coordinate on its own.

    Parameters
    ----------
    leader_xy : array_like, shape (n, d), (batch, n, d) or (n,)
        Leader positions [m] at n time steps, d coordinates (typically 2, x and y). A 1-D array
        is one coordinate. A leading batch axis holds independent runs of equal length (a batch
        of 1-D signals must be given as ``(batch, n, 1)``).
    follower_xy : array_like, same shape as `leader_xy`
        Follower positions [m] at the same time steps.

    Returns
    -------
    total : float or ndarray, shape (batch,)
        ``sqrt(mean_k Σ_j (x_1,kj − x_2,kj)²)`` [m]; a float for unbatched input.
    per_axis : ndarray, shape (d,) or (batch, d)
        ``sqrt(mean_k (x_1,kj − x_2,kj)²)`` for each coordinate j [m]. Always
        ``total**2 == sum(per_axis**2)`` up to rounding.

    Raises
    ------
    ValueError
        If the shapes differ, are not one of those above, or are empty, or the input is
        complex.

    Notes
    -----
    Time samples are weighted equally (the paper's sum over time steps), so a run logged at a
    non-uniform rate should be resampled first. A non-finite position makes the result nan.
    A batch is evaluated run by run, so it equals looping over the runs bit for bit.

    Examples
    --------
    >>> total, per_axis = rms_error_m([[0.0, 0.0], [1.0, 1.0]], [[3.0, 4.0], [4.0, 5.0]])
    >>> float(total), per_axis.tolist()
    (5.0, [3.0, 4.0])
    """
    lead, foll, ndim = _pair(leader_xy, follower_xy, min_samples=1)
    diff = lead - foll
    runs = [_rms_single(diff[b]) for b in range(diff.shape[0])]
    if ndim < 3:
        return runs[0]
    total = np.array([r[0] for r in runs], dtype=np.float64)
    per_axis = np.stack([r[1] for r in runs])
    return total, per_axis


# --------------------------------------------------------------------------------------------
# eq. 50: phase synchronisation index
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SyncResult:
    """Phase synchronisation of a leader–follower pair (eq. 50).

    For unbatched input the combined fields are floats and the per-axis fields have shape
    ``(d,)`` (``(1,)`` for a 1-D signal); with a batch axis they have shapes ``(batch,)`` and
    ``(batch, d)``.

    Attributes
    ----------
    r : float or ndarray
        Mean resultant length ``R = |z|`` of the relative phase, with ``z`` the mean of
        ``exp(iΔφ)`` over the kept time samples and over the axes with a defined phase, in
        [0, 1], 1 = in phase (or at any constant lag). This is the paper's "CV" (eq. 50,
        Table 2). nan when no axis has a defined phase.
    circular_variance : float or ndarray
        ``1 − r`` [dimensionless], the circular variance of Δφ in circular-statistics terms
        (0 = perfectly synchronised).
    mean_phase_lag_rad : float or ndarray
        ``angle(z)`` [rad] in (−π, π]: the circular mean of ``Δφ = φ_leader − φ_follower``.
        Positive when the follower lags the leader. Meaningless when ``r`` is close to 0.
    r_per_axis : ndarray
        R of each coordinate on its own; nan for an axis whose leader or follower signal has
        zero variance after preprocessing, or contains a non-finite sample.
    circular_variance_per_axis : ndarray
        ``1 − r_per_axis``.
    mean_phase_lag_rad_per_axis : ndarray
        Circular mean lag [rad] of each coordinate; nan where ``r_per_axis`` is nan.
    """

    r: float | FloatArray
    circular_variance: float | FloatArray
    mean_phase_lag_rad: float | FloatArray
    r_per_axis: FloatArray
    circular_variance_per_axis: FloatArray
    mean_phase_lag_rad_per_axis: FloatArray


def _preprocess(x: FloatArray, variant: str) -> FloatArray:
    """The movement signal whose Hilbert phase is taken (see :func:`sync_index`)."""
    if variant == "mean_removed":
        return x - np.mean(x)
    if variant == "detrended":
        return np.asarray(scipy.signal.detrend(x, type="linear"), dtype=np.float64)
    v = np.gradient(x)  # "velocity": unit spacing; the phase does not depend on the scale
    return v - np.mean(v)


def _phase(x: FloatArray, variant: str, degenerate_rtol: float) -> FloatArray | None:
    """Instantaneous Hilbert phase [rad] of ``x`` ``(n,)``, or None when it is undefined."""
    if not np.all(np.isfinite(x)):
        return None
    p = _preprocess(x, variant)
    if np.max(np.abs(p)) <= degenerate_rtol * np.max(np.abs(x)):
        return None  # zero variance: the analytic signal is ~0 and its angle is noise
    return np.asarray(np.angle(scipy.signal.hilbert(p)), dtype=np.float64)


def _sync_single(
    lead: FloatArray, foll: FloatArray, variant: str, k: int, degenerate_rtol: float
) -> tuple[complex, npt.NDArray[np.complex128]]:
    """Combined and per-axis mean of ``exp(iΔφ)`` for one run, ``lead``/``foll`` ``(n, d)``."""
    n, d = lead.shape
    z_axes = np.full(d, complex(np.nan, np.nan), dtype=np.complex128)
    for j in range(d):
        phi_l = _phase(np.ascontiguousarray(lead[:, j]), variant, degenerate_rtol)
        phi_f = _phase(np.ascontiguousarray(foll[:, j]), variant, degenerate_rtol)
        if phi_l is None or phi_f is None:
            continue
        dphi = (phi_l - phi_f)[k : n - k]  # drop the Hilbert edge effects
        z_axes[j] = np.mean(np.exp(1j * dphi))  # eq. 50, before the modulus
    valid = ~np.isnan(z_axes.real)
    # Combined: mean of exp(iΔφ) over time and the valid axes. Every axis keeps the same
    # samples, so this is the mean of the per-axis means.
    z = complex(np.mean(z_axes[valid])) if np.any(valid) else complex(np.nan, np.nan)
    return z, z_axes


def sync_index(
    leader: npt.ArrayLike,
    follower: npt.ArrayLike,
    *,
    variant: SyncVariant = "mean_removed",
    trim: float = 0.05,
    degenerate_rtol: float = 1e-10,
) -> SyncResult:
    """Phase synchronisation index of eq. 50 between a leader and a follower trajectory.

    ``R = |(1/n) Σ_j exp(iΔφ_j)|`` with ``Δφ = φ_leader − φ_follower`` the relative phase.
    The paper does not say how a phase is taken from a trajectory; following the mirror-game
    literature (ERRATA, eq. 50) each coordinate's phase is the angle of the analytic signal
    :func:`scipy.signal.hilbert` of the preprocessed movement signal chosen by `variant`.

    Parameters
    ----------
    leader : array_like, shape (n,), (n, d) or (batch, n, d)
        Leader movement signal (positions [m]; any unit works, the phase is scale-free), n
        uniformly spaced time samples of d coordinates, each treated as a 1-D signal. A leading
        batch axis holds independent runs (a batch of 1-D signals is ``(batch, n, 1)``).
    follower : array_like, same shape as `leader`
        Follower movement signal at the same time samples.
    variant : {"mean_removed", "detrended", "velocity"}, optional
        Signal whose phase is taken: ``"mean_removed"`` (default) the position minus its time
        mean; ``"detrended"`` the position minus its least-squares line
        (:func:`scipy.signal.detrend`, linear), for trajectories that drift; ``"velocity"`` the
        finite-difference velocity :func:`numpy.gradient` (unit spacing) minus its mean.
    trim : float, optional
        Fraction in [0, 0.5) of the samples dropped at *each* end of Δφ against the edge
        effects of the Hilbert transform: ``k = floor(trim·n)`` samples are cut from both ends
        after the phase is computed on the full signal. Default 0.05.
    degenerate_rtol : float, optional
        An axis counts as having zero variance — its phase is undefined and its result nan —
        when the preprocessed signal's peak magnitude is at most ``degenerate_rtol`` times the
        raw signal's peak magnitude (rounding residue of a constant, or of a ramp for
        ``"detrended"``/``"velocity"``). Default 1e-10.

    Returns
    -------
    SyncResult
        ``r`` (R, the paper's "CV", in [0, 1], 1 = in phase), ``circular_variance``
        (``1 − r``), ``mean_phase_lag_rad`` (circular mean of Δφ, positive when the follower
        lags), and the same three per axis. The combined value is ``z = mean over the kept time
        samples and over the axes with a defined phase of exp(iΔφ)``, ``r = |z|``,
        ``mean_phase_lag_rad = angle(z)``. It is *not* the mean of the per-axis R: two axes
        synchronised at opposite lags cancel.

    Raises
    ------
    ValueError
        If the shapes differ or are not one of those above, there are fewer than
        :data:`SYNC_MIN_SAMPLES` time samples, `trim` is outside [0, 0.5), `variant` is
        unknown, `degenerate_rtol` is negative or not finite, or the input is complex.

    Notes
    -----
    Axes whose leader or follower signal has zero variance (after preprocessing) or contains a
    non-finite sample are nan per axis and left out of the combined value, which is nan only
    when no axis is left. R is clipped to at most 1 against rounding. A batch is evaluated run
    by run, so it equals looping over the runs bit for bit. The phase relies on uniform sampling.

    Examples
    --------
    >>> t = np.linspace(0.0, 10.0, 1001)
    >>> res = sync_index(np.sin(2 * np.pi * t), np.sin(2 * np.pi * (t - 0.25)))
    >>> round(float(res.r), 3), round(float(res.mean_phase_lag_rad), 3)
    (1.0, 1.571)
    """
    if variant not in SYNC_VARIANTS:
        raise ValueError(f"variant must be one of {SYNC_VARIANTS}; got {variant!r}")
    if not (np.isfinite(trim) and 0.0 <= trim < 0.5):
        raise ValueError(f"trim must be a fraction in [0, 0.5); got {trim!r}")
    if not (np.isfinite(degenerate_rtol) and degenerate_rtol >= 0.0):
        raise ValueError(f"degenerate_rtol must be finite and >= 0; got {degenerate_rtol!r}")
    lead, foll, ndim = _pair(leader, follower, min_samples=SYNC_MIN_SAMPLES)
    k = int(np.floor(trim * lead.shape[1]))

    runs = [
        _sync_single(lead[b], foll[b], variant, k, degenerate_rtol) for b in range(lead.shape[0])
    ]
    z = np.array([run[0] for run in runs], dtype=np.complex128)
    z_axes = np.stack([run[1] for run in runs])
    r = np.minimum(np.abs(z), 1.0)
    lag = np.angle(z)
    r_axes = np.minimum(np.abs(z_axes), 1.0)
    lag_axes = np.angle(z_axes)
    if ndim < 3:
        return SyncResult(
            r=float(r[0]),
            circular_variance=1.0 - float(r[0]),
            mean_phase_lag_rad=float(lag[0]),
            r_per_axis=r_axes[0],
            circular_variance_per_axis=1.0 - r_axes[0],
            mean_phase_lag_rad_per_axis=lag_axes[0],
        )
    return SyncResult(
        r=r,
        circular_variance=1.0 - r,
        mean_phase_lag_rad=lag,
        r_per_axis=r_axes,
        circular_variance_per_axis=1.0 - r_axes,
        mean_phase_lag_rad_per_axis=lag_axes,
    )


# --------------------------------------------------------------------------------------------
# §4.4: transient metrics of a step-like response
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StepInfo:
    """Transient metrics of a step-like response (see :func:`step_info`).

    Attributes
    ----------
    rise_time_s : float
        Time [s] to go from `lo` to `hi` of the step (10–90 % by default); nan if undefined.
    overshoot_pct : float
        Peak excursion beyond the final value in the step's direction, in percent of the step
        size; 0 when there is none.
    settling_time_s : float
        Time [s] after ``t[0]`` at which the response last enters the band ``±band·|step|``
        around the final value; nan if it is outside the band at the last sample.
    y0 : float
        Initial value used (``y[0]`` unless given).
    y_final : float
        Final value used (``y[-1]`` unless given).
    """

    rise_time_s: float
    overshoot_pct: float
    settling_time_s: float
    y0: float
    y_final: float


def _step_prepare(
    t: npt.ArrayLike, y: npt.ArrayLike, y0: float | None, y_final: float | None
) -> tuple[FloatArray, FloatArray | None, float, float]:
    """Validate a response; return ``t``, the normalised response ``(y − y0)/(y_final − y0)``
    (None when it is undefined: non-finite samples or a zero step), and the y0, y_final used."""
    tt = np.asarray(t, dtype=np.float64)
    yy = np.asarray(y, dtype=np.float64)
    if tt.ndim != 1 or yy.shape != tt.shape:
        raise ValueError(
            f"t and y must be 1-D arrays of the same length; got shapes {tt.shape} and {yy.shape}"
        )
    if tt.size < 2:
        raise ValueError(f"need at least 2 samples; got {tt.size}")
    if not np.all(np.isfinite(tt)) or not np.all(np.diff(tt) > 0):
        raise ValueError("t must be finite and strictly increasing")
    for name, v in (("y0", y0), ("y_final", y_final)):
        if v is not None and not np.isfinite(v):
            raise ValueError(f"{name} must be finite when given; got {v!r}")
    start = float(yy[0]) if y0 is None else float(y0)
    final = float(yy[-1]) if y_final is None else float(y_final)
    step = final - start
    if not (np.all(np.isfinite(yy)) and np.isfinite(step)) or step == 0.0:
        return tt, None, start, final
    return tt, (yy - start) / step, start, final


def _first_crossing_s(t: FloatArray, e: FloatArray, level: float) -> float:
    """First time [s] the normalised response ``e`` reaches ``level``, linearly interpolated
    between samples; nan if it never does."""
    above = e >= level
    if not np.any(above):
        return np.nan
    i = int(np.argmax(above))
    if i == 0:
        return float(t[0])
    frac = (level - e[i - 1]) / (e[i] - e[i - 1])
    return float(t[i - 1] + frac * (t[i] - t[i - 1]))


def _check_levels(lo: float, hi: float) -> None:
    if not (np.isfinite(lo) and np.isfinite(hi) and 0.0 <= lo < hi <= 1.0):
        raise ValueError(f"need 0 <= lo < hi <= 1; got lo={lo!r}, hi={hi!r}")


def _check_band(band: float) -> None:
    if not (np.isfinite(band) and 0.0 < band < 1.0):
        raise ValueError(f"band must be a fraction in (0, 1); got {band!r}")


def rise_time_s(
    t: npt.ArrayLike,
    y: npt.ArrayLike,
    *,
    y0: float | None = None,
    y_final: float | None = None,
    lo: float = 0.1,
    hi: float = 0.9,
) -> float:
    """Rise time [s]: from the first time the response reaches `lo` of the step to the first
    time it reaches `hi` (10–90 % by default).

    Parameters
    ----------
    t : array_like, shape (n,)
        Sample times [s], finite and strictly increasing (need not be uniform), n >= 2.
    y : array_like, shape (n,)
        Response (e.g. follower position [m]) at the times `t`.
    y0 : float, optional
        Value before the step; default ``y[0]``.
    y_final : float, optional
        Value the response settles to; default ``y[-1]`` (the last sample, as MATLAB's
        ``stepinfo`` does: run the response long enough, or pass a value, e.g. the mean of the
        tail of a noisy response).
    lo, hi : float, optional
        Fractions of the step size, ``0 <= lo < hi <= 1``; defaults 0.1 and 0.9.

    Returns
    -------
    float
        ``t_hi − t_lo`` [s]. nan if the response never reaches `hi` of the step, the step size
        ``y_final − y0`` is zero, or `y` has a non-finite sample.

    Raises
    ------
    ValueError
        If `t`/`y` are not 1-D of equal length >= 2, `t` is not finite and strictly
        increasing, an explicit `y0`/`y_final` is not finite, or `lo`/`hi` are out of range.

    Notes
    -----
    The response is normalised to ``e = (y − y0)/(y_final − y0)``, so decreasing steps
    (negative step size) are handled like increasing ones. Each level crossing is the first
    sample with ``e >= level``, linearly interpolated with the sample before it.

    Examples
    --------
    >>> t = np.linspace(0.0, 20.0, 20001)
    >>> round(rise_time_s(t, 1.0 - np.exp(-t)), 4), round(float(np.log(9.0)), 4)
    (2.1972, 2.1972)
    """
    _check_levels(lo, hi)
    tt, e, _, _ = _step_prepare(t, y, y0, y_final)
    if e is None:
        return np.nan
    return _first_crossing_s(tt, e, hi) - _first_crossing_s(tt, e, lo)


def overshoot_pct(
    t: npt.ArrayLike,
    y: npt.ArrayLike,
    *,
    y0: float | None = None,
    y_final: float | None = None,
) -> float:
    """Maximum percent overshoot: peak excursion beyond the final value, in the direction of
    the step, relative to the step size.

    Parameters
    ----------
    t : array_like, shape (n,)
        Sample times [s], finite and strictly increasing, n >= 2 (only validated: the overshoot
        does not depend on time).
    y : array_like, shape (n,)
        Response at the times `t`.
    y0, y_final : float, optional
        Initial and final values; defaults ``y[0]`` and ``y[-1]`` (see :func:`rise_time_s`).

    Returns
    -------
    float
        ``100 · max(0, max_k (y_k − y_final)/(y_final − y0))`` [%]; 0 for a response that never
        passes the final value. nan for a zero step size or a non-finite sample.

    Raises
    ------
    ValueError
        As :func:`rise_time_s`.

    Notes
    -----
    The peak is the largest sample (no interpolation between samples), so sample finely enough
    to resolve it. For a decreasing step the overshoot is the excursion below the final value.

    Examples
    --------
    >>> round(overshoot_pct([0.0, 1.0, 2.0, 3.0], [0.0, 1.2, 0.9, 1.0]), 6)
    20.0
    """
    _, e, _, _ = _step_prepare(t, y, y0, y_final)
    if e is None:
        return np.nan
    return float(100.0 * max(0.0, float(np.max(e)) - 1.0))


def settling_time_s(
    t: npt.ArrayLike,
    y: npt.ArrayLike,
    *,
    y0: float | None = None,
    y_final: float | None = None,
    band: float = 0.02,
) -> float:
    """Settling time [s]: the last time the response is outside ``±band`` of the step size
    around the final value, measured from ``t[0]``.

    Parameters
    ----------
    t : array_like, shape (n,)
        Sample times [s], finite and strictly increasing, n >= 2. ``t[0]`` is taken as the
        instant of the step.
    y : array_like, shape (n,)
        Response at the times `t`.
    y0, y_final : float, optional
        Initial and final values; defaults ``y[0]`` and ``y[-1]`` (see :func:`rise_time_s`).
    band : float, optional
        Half-width of the settling band as a fraction of the step size ``|y_final − y0|``, in
        (0, 1); default 0.02 (2 %).

    Returns
    -------
    float
        ``t_s − t[0]`` [s], where ``t_s`` is the time the response enters the band for the
        last time, linearly interpolated between the last sample outside the band and the next
        one; 0 if no sample is outside. nan if the last sample is still outside the band, the
        step size is zero, or `y` has a non-finite sample.

    Raises
    ------
    ValueError
        As :func:`rise_time_s`, or `band` is outside (0, 1).

    Examples
    --------
    >>> t = np.linspace(0.0, 20.0, 20001)
    >>> round(settling_time_s(t, 1.0 - np.exp(-t)), 4), round(float(np.log(50.0)), 4)
    (3.912, 3.912)
    """
    _check_band(band)
    tt, e, _, _ = _step_prepare(t, y, y0, y_final)
    if e is None:
        return np.nan
    err = e - 1.0  # (y − y_final) / step, signed
    outside = np.flatnonzero(np.abs(err) > band)
    if outside.size == 0:
        return 0.0
    i = int(outside[-1])
    if i == tt.size - 1:
        return np.nan
    level = band if err[i] > band else -band  # the edge of the band crossed between i and i+1
    frac = (level - err[i]) / (err[i + 1] - err[i])
    return float(tt[i] + frac * (tt[i + 1] - tt[i]) - tt[0])


def step_info(
    t: npt.ArrayLike,
    y: npt.ArrayLike,
    *,
    y0: float | None = None,
    y_final: float | None = None,
    lo: float = 0.1,
    hi: float = 0.9,
    band: float = 0.02,
) -> StepInfo:
    """All transient metrics of a step-like response at once.

    Parameters
    ----------
    t : array_like, shape (n,)
        Sample times [s], finite and strictly increasing, n >= 2; ``t[0]`` is the step instant.
    y : array_like, shape (n,)
        Response at the times `t`.
    y0, y_final : float, optional
        Initial and final values; defaults ``y[0]`` and ``y[-1]``.
    lo, hi : float, optional
        Rise-time levels as fractions of the step (defaults 0.1, 0.9).
    band : float, optional
        Settling band half-width as a fraction of the step size (default 0.02).

    Returns
    -------
    StepInfo
        :func:`rise_time_s`, :func:`overshoot_pct` and :func:`settling_time_s` with these
        arguments, and the `y0`/`y_final` used.

    Raises
    ------
    ValueError
        As the three functions.
    """
    _, _, start, final = _step_prepare(t, y, y0, y_final)
    return StepInfo(
        rise_time_s=rise_time_s(t, y, y0=y0, y_final=y_final, lo=lo, hi=hi),
        overshoot_pct=overshoot_pct(t, y, y0=y0, y_final=y_final),
        settling_time_s=settling_time_s(t, y, y0=y0, y_final=y_final, band=band),
        y0=start,
        y_final=final,
    )
