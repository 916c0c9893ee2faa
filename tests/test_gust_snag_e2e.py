"""A wind gust and a tether snag during the circle (``skyleash-sitl run``, lockstep: these are
faults of the world, so simulated time is the right clock and the runs are repeatable),
against the same circle without them.

- gust: 8 m/s for 3 s (the top of the issue's 3–8 m/s, 1–3 s) toward north at mission time 6 s,
  while the quad leads (the rover follows the tether force the gust disturbs);
- snag: the tether 0.2 m shorter and 4× stiffer for 0.3 s at mission time 22 s, while the rover
  leads and the quad follows (a ≈ 30 N pull on the follower's force estimate).

Both runs fly with body drag (``quad.aero_drag_n_s2_m2`` 0.05: wind acts only through drag).
Pass: both complete; no failsafe (no companion HOLD from its first ACTIVE on, no SITL
failsafe); 6 s after each fault
the leader–follower error is back under 0.5 m (the gust drives it to ≈ 2 m; the clean run's
peak is ≈ 0.3 m, at the start and the handover) and the tension under twice the pretension.
The error does not come back to the clean run's exactly: the follower's admittance has
(almost) no spring, so the pair settles to a slightly different geometry (≈ 6 N tension instead
of 5 N) — measured and printed, not asserted.
``SKYLEASH_FAULT_DATA=DIR`` saves the series for tools/fault_figures.py.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
from test_chaos_circle_e2e import holds_and_failsafes, short_circle

from companion import scenario
from sitl.run import DEFAULT_MISSION_START_S, read_run, run_end_to_end

pytestmark = pytest.mark.e2e
DRAG = {"quad.aero_drag_n_s2_m2": 0.05}
GUST = (6.0, 3.0, 8.0, 90.0)          # mission time, duration, speed, toward (deg ENU)
SNAG = (22.0, 0.3, -0.2, 4.0)         # mission time, duration, rest length change, k factor
RECOVER_S = 6.0
RECOVERED_M = 0.5


def _faults(t0: float) -> list[str]:
    g, s = GUST, SNAG
    return ["--fault", f"gust@{t0 + g[0]}+{g[1]}:speed={g[2]},dir={g[3]}",
            "--fault", f"snag@{t0 + s[0]}+{s[1]}:dl={s[2]},k={s[3]}"]


@pytest.mark.timeout(200)
def test_gust_and_snag_during_the_circle_no_failsafe_and_the_loop_recovers(tmp_path):
    scen = short_circle(tmp_path / "circle30.toml")
    sc = scenario.load(str(scen))
    t0 = DEFAULT_MISSION_START_S
    runs = {"clean": tmp_path / "clean", "faults": tmp_path / "faults"}
    docs = {k: run_end_to_end(str(scen), out, overrides=DRAG, figures=False, progress=None,
                              serve_extra=_faults(t0) if k == "faults" else (),
                              timeout_s=180.0) for k, out in runs.items()}
    slog = (runs["faults"] / "serve.log").read_text()
    assert len(re.findall(r"fault: (gust|tether snag)", slog)) == 2, slog[-2000:]
    q0, _ = sc.quad_path.at(0.0)
    res = {k: read_run(out, sc, t0, "with_velocity_estimation", np.array([q0[0], q0[1], 0.0]))
           for k, out in runs.items()}
    t = res["clean"].t_s
    err = {}
    for k, r in res.items():
        lead, fol = r.leader_follower_xy()
        err[k] = np.linalg.norm(lead[:, 0] - fol[:, 0], axis=1)
    tension = {k: np.linalg.norm(r.force_true_n[:, 0], axis=1) for k, r in res.items()}
    dev = np.linalg.norm(res["faults"].quad_pos_m[:, 0, :2] - res["clean"].quad_pos_m[:, 0, :2],
                         axis=1)
    rms = {k: d["variants"]["with_velocity_estimation"]["rms_m"] for k, d in docs.items()}
    g_win = (t >= GUST[0]) & (t < SNAG[0])
    s_win = t >= SNAG[0]
    print(f"\nRMS clean {rms['clean']:.3f} m, with gust and snag {rms['faults']:.3f} m; gust: "
          f"quad {dev[g_win].max():.3f} m off its clean path, error peak "
          f"{err['faults'][g_win].max():.3f} m (clean {err['clean'][g_win].max():.3f}); snag: "
          f"tension peak {tension['faults'][s_win].max():.1f} N (clean "
          f"{tension['clean'][s_win].max():.1f}), error peak {err['faults'][s_win].max():.3f} m")
    d = os.environ.get("SKYLEASH_FAULT_DATA")
    if d:
        Path(d).mkdir(parents=True, exist_ok=True)
        (Path(d) / "gust_snag.json").write_text(json.dumps({
            "t": t.tolist(), "gust": GUST, "snag": SNAG, "rms_m": rms,
            **{f"err_{k}": v.tolist() for k, v in err.items()},
            **{f"tension_{k}": v.tolist() for k, v in tension.items()},
            **{f"quad_{k}": r.quad_pos_m[:, 0, :2].tolist() for k, r in res.items()},
            **{f"rover_{k}": r.rover_pos_m[:, 0].tolist() for k, r in res.items()}}))
    for k, out in runs.items():
        holds, failsafes = holds_and_failsafes(out)
        assert not holds and not failsafes, (k, holds, failsafes)
    # the faults did something: the gust moved the quad, the snag pulled hard
    assert dev[g_win].max() > 0.05
    assert tension["faults"][s_win].max() > 3 * tension["clean"][s_win].max()
    # and the loop recovered: back to the clean run's error after each
    for start, dur, nxt in ((GUST[0], GUST[1], SNAG[0]), (SNAG[0], SNAG[1], t[-1] + 1)):
        after = (t >= start + dur + RECOVER_S) & (t < nxt)
        gap = np.abs(err["faults"][after] - err["clean"][after]).max()
        print(f"{RECOVER_S} s after the fault at {start} s: error <= "
              f"{err['faults'][after].max():.3f} m (clean {err['clean'][after].max():.3f}), "
              f"within {gap:.3f} m of clean; tension <= {tension['faults'][after].max():.1f} N")
        assert err["faults"][after].max() < RECOVERED_M
        assert tension["faults"][after].max() < 2 * tension["clean"][after].max()
