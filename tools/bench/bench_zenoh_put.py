"""Micro-benchmark of one Zenoh put from Python, as the loop's processes make it every tick (the
rover node's odometry, the companion's cmd_vel): two peer sessions in two processes on
127.0.0.1 over TCP, a RELIABLE / DROP / DATA publisher like ``sitl.rover_node``'s, a
700-byte payload (an Odometry's CDR size), 0.7 ms between puts (a lockstep tick's rhythm).
With Zenoh's transmit batching on (its default, and skyleash's) and off
(``transport/link/tx/queue/batching/enabled=false``), interleaved, in one run.

µs per ``Publisher.put`` call (median, p90 over ``--puts`` puts per round, ``--rounds``
rounds per setting).

    python tools/bench/bench_zenoh_put.py [--out tools/bench/results/zenoh_put.json]

The loop benchmark (``bench_loop.py``) decides what is used: batching off measured no faster
there (README), so it stays on.
"""

from __future__ import annotations

import argparse
import json
import platform
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from tools.bench import write_result  # noqa: E402

OUT = Path(__file__).resolve().parent / "results" / "zenoh_put.json"
PAYLOAD_BYTES = 700
GAP_S = 0.0007
SETTINGS = {"batching on": [], "batching off": [("transport/link/tx/queue/batching/enabled",
                                                  "false")]}


def _config(port: int, listen: bool, extra: list[tuple[str, str]]):   # type: ignore[no-untyped-def]
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints" if listen else "connect/endpoints",
                   json.dumps([f"tcp/127.0.0.1:{port}"]))
    for key, value in extra:
        c.insert_json5(key, value)
    return c


def subscriber(port: int, setting: str, seconds: float) -> None:
    """The peer that subscribes (run in its own process): connects, listens, exits."""
    import zenoh

    with zenoh.open(_config(port, False, SETTINGS[setting])) as s:
        sub = s.declare_subscriber("odom", zenoh.handlers.RingChannel(16))
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            while sub.try_recv() is not None:
                pass
            time.sleep(0.001)


def one_round(setting: str, puts: int) -> list[float]:
    """µs of each of ``puts`` puts, with a subscriber in another process."""
    import zenoh

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with zenoh.open(_config(port, True, SETTINGS[setting])) as s:
        pub = s.declare_publisher("odom", encoding=zenoh.Encoding.APPLICATION_CDR,
                                  reliability=zenoh.Reliability.RELIABLE,
                                  congestion_control=zenoh.CongestionControl.DROP,
                                  priority=zenoh.Priority.DATA)
        seconds = 3.0 + puts * (GAP_S + 1e-4) * 2
        proc = subprocess.Popen([sys.executable, __file__, "--subscriber", str(port), setting,
                                 str(seconds)])
        try:
            time.sleep(2.0)   # the peer connects and declares its subscriber
            payload = bytes(PAYLOAD_BYTES)
            out = []
            for _ in range(puts):
                t0 = time.perf_counter_ns()
                pub.put(payload)
                out.append((time.perf_counter_ns() - t0) / 1e3)
                time.sleep(GAP_S)
            return out
        finally:
            proc.wait(timeout=seconds + 10)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--puts", type=int, default=3000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--subscriber", nargs=3, metavar=("PORT", "SETTING", "SECONDS"),
                    help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.subscriber:
        subscriber(int(args.subscriber[0]), args.subscriber[1], float(args.subscriber[2]))
        return 0
    samples: dict[str, list[float]] = {k: [] for k in SETTINGS}
    for r in range(args.rounds):
        for setting in SETTINGS:   # interleaved: the machine's load hits both alike
            samples[setting] += one_round(setting, args.puts)
            print(f"round {r + 1}: {setting} done", flush=True)
    result: dict[str, object] = {"benchmark": "zenoh_put", "python": platform.python_version(),
                                 "payload_bytes": PAYLOAD_BYTES, "gap_s": GAP_S,
                                 "puts_per_round": args.puts, "rounds": args.rounds}
    for setting, xs in samples.items():
        xs.sort()
        med, p90 = statistics.median(xs), xs[int(0.9 * len(xs))]
        result[setting.replace(" ", "_")] = {"median_us": med, "p90_us": p90}
        print(f"{setting}: put median {med:.1f} µs, p90 {p90:.1f} µs")
    write_result(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
