"""The issue-9 headline: the circle flown over a MAVLink link with 20 % loss and 1–200 ms
jitter (both directions; sitl/chaos.py), against the same circle over a clean link.

Why real time. In lockstep (``skyleash-sitl run``'s default) the SITL waits for the
companion's answer to every tick: wall-clock delay is invisible and a lost answer stalls the
world for its 1 s lockstep timeout. Delay and loss mean on the wire what they mean on a vehicle
only when the world runs on the wall clock: ``serve --realtime`` and the companion at its fixed
50 Hz. A real-time run is not repeatable (the processes' scheduling enters), and on these 2
shared cores the load of other jobs shifts it, so the clean and the lossy run fly *at the
same time*, side by side: both see the same machine. The circle is the built-in one shortened
to 30 s (one role switch at 15 s), mission time 0 at 15 s of the SITL's clock.

Pass: both complete the mission; no failsafe fires (no companion HOLD, no SITL failsafe);
RMS within 20 % of the clean run's — the issue's goal (measured x1.07–1.14; it was x1.3–2.9
before the companion's ESO ran on its samples' clock and its clock was projected from the
fastest sample: docs/reliability.md §5).

``SKYLEASH_SEED=N`` replays other loss/jitter draws; ``SKYLEASH_FAULT_DATA=DIR`` saves both runs'
trajectories for tools/fault_figures.py.
"""

from __future__ import annotations

import json
import os
import re
import threading
from pathlib import Path

import numpy as np
import pytest

from companion import scenario
from sitl.chaos import ChaosConfig
from sitl.run import read_run, run_end_to_end

pytestmark = pytest.mark.e2e
SEED = int(os.environ.get("SKYLEASH_SEED", "7"))
MISSION_START_S = 15.0
DURATION_S = 30.0
LINK = ChaosConfig(loss=0.2, delay_s=0.001, jitter_s=0.199)
GOAL = 1.20
"""The issue's bound on RMS(lossy) / RMS(clean); measured 1.07–1.14 for this 30 s circle on
this machine (docs/reliability.md §5)."""


def short_circle(path: Path) -> Path:
    src = (Path(scenario.__file__).parent / "scenarios" / "circle.toml").read_text()
    text = (src.replace("duration_s = 100.0", f"duration_s = {DURATION_S}")
            .replace("switch_times_s = [50.0]", f"switch_times_s = [{DURATION_S / 2}]")
            .replace('name = "circle"', 'name = "circle-30s"'))
    assert text != src
    path.write_text(text)
    return path


def holds_and_failsafes(out: Path) -> tuple[list[str], list[str]]:
    """The companion's HOLDs from its first ACTIVE on (a hold during the takeoff, e.g. from
    the SITL's 1 s first tick on a loaded machine, is no failsafe of the mission) and the
    SITL's failsafes."""
    clog = (out / "companion.log").read_text(errors="replace")
    slog = (out / "serve.log").read_text(errors="replace")
    first = clog.find("to=ACTIVE")
    assert first >= 0, "never ACTIVE"
    return (re.findall(r"to=HOLD cause=\w+ reason='[^']*'", clog[first:]),
            re.findall(r"Failsafe activated[^\n]*", slog))


def _save(name: str, runs: dict[str, Path], scen: Path, docs: dict[str, dict]) -> None:
    d = os.environ.get("SKYLEASH_FAULT_DATA")
    if not d:
        return
    sc = scenario.load(str(scen))
    q0, _ = sc.quad_path.at(0.0)
    doc = {}
    for k, out in runs.items():
        r = read_run(out, sc, MISSION_START_S, "with_velocity_estimation",
                     np.array([q0[0], q0[1], 0.0]))
        lead, fol = r.leader_follower_xy()
        doc[k] = {"t": r.t_s.tolist(), "leader": lead[:, 0].tolist(),
                  "follower": fol[:, 0].tolist(), "quad": r.quad_pos_m[:, 0, :2].tolist(),
                  "rover": r.rover_pos_m[:, 0].tolist(),
                  "rms_m": docs[k]["variants"]["with_velocity_estimation"]["rms_m"],
                  "chaos": docs[k].get("chaos")}
    Path(d).mkdir(parents=True, exist_ok=True)
    (Path(d) / f"{name}.json").write_text(json.dumps(doc))


@pytest.mark.timeout(240)
def test_circle_under_20pct_loss_and_jitter_completes_without_failsafe(tmp_path):
    print(f"\nseed {SEED}; link {LINK}")
    scen = short_circle(tmp_path / "circle30.toml")
    runs = {"clean": tmp_path / "clean", "lossy": tmp_path / "lossy"}
    docs: dict[str, dict] = {}
    errors: dict[str, BaseException] = {}

    def fly(name: str) -> None:
        try:
            docs[name] = run_end_to_end(
                str(scen), runs[name], realtime=True, mission_start_s=MISSION_START_S,
                chaos=(LINK, LINK, SEED) if name == "lossy" else None, figures=False,
                progress=None, timeout_s=200.0)
        except BaseException as e:  # reported below, with the other run's outcome
            errors[name] = e

    threads = [threading.Thread(target=fly, args=(n,)) for n in runs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    rms = {k: d["variants"]["with_velocity_estimation"]["rms_m"] for k, d in docs.items()}
    ratio = rms["lossy"] / rms["clean"]
    ch = docs["lossy"]["chaos"]
    print(f"RMS clean {rms['clean']:.3f} m, 20 % loss + 1–200 ms jitter {rms['lossy']:.3f} m "
          f"(x{ratio:.2f}); proxy fwd {ch['fwd']}, back {ch['back']}")
    _save("circle_chaos", runs, scen, docs)
    for k, out in runs.items():
        holds, failsafes = holds_and_failsafes(out)
        assert not holds and not failsafes, (k, holds, failsafes)
    # the proxy did what it was told: ~20 % of each direction lost, every datagram delayed
    for d in ("fwd", "back"):
        n = ch[d]["received"]
        assert n > 1000 and abs(ch[d]["loss"] / n - 0.2) < 0.03
        assert ch[d]["delayed"] == ch[d]["forwarded"]
    assert ratio < GOAL, f"RMS x{ratio:.2f} of the clean run's (goal x{GOAL})"
