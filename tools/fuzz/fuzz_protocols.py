"""Structure-aware fuzzing of skyleash's wire code (issue 9 item 6), for atheris / libFuzzer.

One input, five targets (the first byte picks one):

0. **MAVLink stream** — the bytes after it are a little program: junk runs, template frames
   (pymavlink-built, CRC-correct: the messages the project acts on), *crafted* frames (a
   message id the handlers know, a fuzzed payload, v1 or v2, signed or not, any sysid/compid,
   and a correct CRC with CRC_EXTRA, so mutations reach the handlers and not only the framing;
   optionally a valid signature with the link key) and chunk boundaries.  The stream goes
   through :class:`protocols.mavlink.codec.Codec` once whole and once split at the boundaries
   (same events; every byte in exactly one event), and every decoded message into the SITL's
   :class:`sitl.mavlink_autopilot.MavlinkAutopilot` (PX4 and ArduPilot, replies re-encoded),
   the companion's :class:`companion.mavlink_state.TelemetryCache`,
   ``decode_position_target_local_ned``, the semantic gate (:mod:`protocols.gate`), the signing
   check, ``custom_mode_from_do_set_mode`` and
   :class:`protocols.mavlink.commands.CommandSender`; then the companion's own
   :class:`companion.mavlink_link.MavlinkLink` takes the pieces as datagrams.
1. **tlog** — the same program with an 8-byte timestamp before each frame, through
   :class:`~protocols.mavlink.tlog.TlogReader` (whole vs chunked, byte accounting), then
   :func:`protocols.traces.mavlink_records`, ``observe_record`` and ``compare``.
2. **ROS 2 CDR** — a valid Twist / TwistStamped / Odometry / Range encoding (little- or
   big-endian, 4-byte encapsulation header) with byte patches, special float64s, truncation
   or extension, or raw bytes, into the matching decoder; what decodes must be finite where
   the codec promises it and must re-encode to the same value; Twists also into the SITL rover
   node's ``RoverCore.ingest_cmd_vel``.
3. **arbiter** — mutated or raw arbiter messages: ``decode`` (what decodes re-encodes to the
   same bytes) and both state machines' ``receive_bytes``, with a request outstanding so a
   fuzzed Reply reaches the grant path; EpochTags into the fencing checks.
4. **Zenoh** — the rmw_zenoh attachment decoder, and the key functions on fuzzed names.

A **finding** is any exception other than the documented ones (``RemoteProtocolError`` from a
decoder, ``LocalProtocolError`` from key/name functions, nothing at all from the codec, the
tlog reader, the autopilot's ``receive`` and the telemetry cache), or a broken property; it is
raised as :class:`Finding` (or left as the original exception), which libFuzzer reports as a
crash and saves as ``crash-<sha1>`` under ``--artifacts``.

Run::

    python tools/fuzz/fuzz_protocols.py --seconds 60            # prints seed, runs, exec/s
    python tools/fuzz/fuzz_protocols.py --seconds 60 --seed 42  # replayable
    python tools/fuzz/fuzz_protocols.py --replay out/fuzz/crash-…  # reproduce (no atheris)

The exit status is 0 with no finding, 1 with one.  ``--replay`` runs the input through the
same :func:`one_input` without libFuzzer and shows the traceback.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import re
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path
from types import ModuleType

_ROOT = Path(__file__).resolve().parents[2]
# The modules whose Python code libFuzzer gets coverage feedback from: the wire code and the
# handlers, not the numerics behind them (instrumenting all of companion/ and sitl/ halved the
# rate for no new edges in the code under test).
INSTRUMENTED = ["protocols", "sitl.mavlink_autopilot", "sitl.flight_modes",
                "companion.mavlink_state", "companion.mavlink_link", "companion.mavlink_signing",
                "sitl.rover_node", "tools.fuzz.protocol_targets"]


def _targets(instrument: bool = False) -> ModuleType:
    """Import the targets (under atheris' coverage instrumentation in the fuzzing child)."""
    if str(_ROOT) not in sys.path:
        sys.path.insert(0, str(_ROOT))
    if not instrument:
        from tools.fuzz import protocol_targets
        return protocol_targets
    import atheris

    with atheris.instrument_imports(include=INSTRUMENTED):
        from tools.fuzz import protocol_targets
    return protocol_targets


def _child(argv: list[str]) -> int:
    """In the child: libFuzzer owns the process (it exits on its own)."""
    import atheris

    logging.disable(logging.CRITICAL)  # the autopilot logs every refusal; millions of them
    targets = _targets(instrument=True)
    atheris.Setup([sys.argv[0], *argv], targets.one_input)
    atheris.Fuzz()
    return 0


def run(seconds: float, seed: int, artifacts: Path, *, max_len: int = 512,
        runs: int | None = None) -> tuple[int, dict[str, float], str]:
    """Fuzz for ``seconds`` in a child process; return (exit code, stats, libFuzzer output).

    Stats: ``runs`` (inputs executed), ``exec_per_s``, ``seconds``, ``crashes`` (files
    written).  A fresh temporary corpus starts from :func:`seed_inputs`.
    """
    artifacts.mkdir(parents=True, exist_ok=True)
    before = set(artifacts.glob("crash-*")) | set(artifacts.glob("timeout-*"))
    with tempfile.TemporaryDirectory(prefix="skyleash-fuzz-") as tmp:
        corpus = Path(tmp) / "corpus"
        corpus.mkdir()
        for i, s in enumerate(_targets().seed_inputs()):
            (corpus / f"seed-{i:03d}").write_bytes(s)
        args = [str(corpus), f"-seed={seed}", f"-max_total_time={max(1, int(seconds))}",
                f"-max_len={max_len}", "-print_final_stats=1", "-timeout=10",
                f"-artifact_prefix={artifacts}/"]
        if runs is not None:
            args.append(f"-runs={runs}")
        cmd = [sys.executable, os.path.abspath(__file__), "--child", "--", *args]
        t0 = time.monotonic()
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        wall = time.monotonic() - t0
    out = proc.stdout + proc.stderr
    stats: dict[str, float] = {"seconds": wall}
    m = re.search(r"stat::number_of_executed_units:\s*(\d+)", out)
    stats["runs"] = float(m.group(1)) if m else math.nan
    m = re.search(r"stat::average_exec_per_sec:\s*(\d+)", out)
    stats["exec_per_s"] = float(m.group(1)) if m else math.nan
    m = re.search(r"cov: (\d+) ft: (\d+) corp: (\d+)", out.split("DONE")[-1])
    if m:
        stats["coverage_edges"], stats["features"], stats["corpus"] = map(float, m.groups())
    after = set(artifacts.glob("crash-*")) | set(artifacts.glob("timeout-*"))
    stats["crashes"] = float(len(after - before))
    return proc.returncode, stats, out


def replay(paths: list[Path]) -> int:
    """Run saved inputs through :func:`one_input` (no libFuzzer); the first failure's
    traceback is shown and the exit status is 1."""
    one_input = _targets().one_input
    bad = 0
    for p in paths:
        try:
            one_input(p.read_bytes())
        except Exception:
            bad += 1
            print(f"FINDING {p}:")
            traceback.print_exc()
        else:
            print(f"ok {p}")
    return 1 if bad else 0


def main(args: argparse.Namespace) -> int:
    if args.replay:
        return replay([Path(p) for p in args.replay])
    seed = args.seed if args.seed is not None else int.from_bytes(os.urandom(4), "big") % 2**31
    print(f"fuzz_protocols: seed {seed} ({args.seconds:g} s; targets mavlink, tlog, ros2, "
          "arbiter, zenoh)", flush=True)
    rc, stats, out = run(args.seconds, seed, Path(args.artifacts), max_len=args.max_len)
    found = rc != 0 or stats["crashes"] > 0
    if found or args.verbose:
        print(out[-6000:])
    print(f"fuzz_protocols: seed {seed}: {stats['runs']:.0f} inputs in {stats['seconds']:.1f} s, "
          f"{stats['exec_per_s']:.0f} exec/s, coverage {stats.get('coverage_edges', 0):.0f} "
          f"edges, corpus {stats.get('corpus', 0):.0f}, findings {stats['crashes']:.0f}")
    if found:
        print(f"fuzz_protocols: FINDING (libFuzzer exit {rc}); reproduce with "
              f"`python {__file__} --replay {args.artifacts}/crash-…`, replay the run with "
              f"--seed {seed}")
        return 1
    return 0


def entry() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        sys.exit(_child([a for a in sys.argv[2:] if a != "--"]))
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0, help="fuzzing time")
    ap.add_argument("--seed", type=int, default=None, help="libFuzzer -seed (random if unset)")
    ap.add_argument("--artifacts", default="out/fuzz", help="where crash files are written")
    ap.add_argument("--max-len", type=int, default=512, help="libFuzzer -max_len")
    ap.add_argument("--replay", nargs="+", metavar="FILE", help="run saved inputs and stop")
    ap.add_argument("-v", "--verbose", action="store_true", help="print libFuzzer's output")
    sys.exit(main(ap.parse_args()))


if __name__ == "__main__":
    entry()
