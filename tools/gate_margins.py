"""How close the shipped scenarios come to the semantic gate's envelope (protocols/gate.py).

Runs every scenario and variant in-process (sitl.loop, 2 s pre-roll) and prints, per run, the
largest distance from the quad's setpoint to the rover (the tether bound), the largest
horizontal distance of a setpoint from the origin (the fence), the setpoint altitude band, the
largest setpoint speeds and the largest rover command (before the rover's own clamp). The
figures are in docs/reliability.md §2. Usage: ``python tools/gate_margins.py``.
"""

from __future__ import annotations

import numpy as np

from companion import scenario
from protocols.gate import Envelope
from sitl import experiments, loop


def main() -> int:
    env = Envelope()
    print(f"envelope: tether {env.max_tether_m} m, fence {env.geofence_radius_m} m, altitude "
          f"[{env.min_alt_m}, {env.max_alt_m}] m, v_h {env.max_horizontal_speed_m_s} m/s, "
          f"rover {env.rover_max_linear_m_s} m/s / {env.rover_max_angular_rad_s} rad/s")
    for name in sorted(scenario.BUILTINS):
        sc = scenario.load(name)
        for v in sc.variants:
            wp, cp = experiments.configure(sc, {}, v)
            r = loop.run(sc, wp, cp, record=("quad_setpoint", "rover_pos_m", "rover_cmd"),
                         pre_roll_s=2.0)
            sp, rv, cmd = r.quad_setpoint[:, 0], r.rover_pos_m[:, 0], r.rover_cmd[:, 0]
            tether = np.sqrt(((sp[:, :2] - rv) ** 2).sum(-1) + sp[:, 2] ** 2).max()
            fence = np.hypot(*sp[:, :2].T).max()
            print(f"{name:16s} {v:28s} tether {tether:.2f} m; |xy| {fence:.1f} m; z "
                  f"[{sp[:, 2].min():.2f}, {sp[:, 2].max():.2f}] m; v_h "
                  f"{np.hypot(*sp[:, 3:5].T).max():.2f} m/s, |v_z| {np.abs(sp[:, 5]).max():.2f} "
                  f"m/s; rover |V| {np.abs(cmd[:, 0]).max():.2f} m/s, |w| "
                  f"{np.abs(cmd[:, 1]).max():.2f} rad/s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
