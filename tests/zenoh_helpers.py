"""Helpers for the Zenoh security and link-fault tests: the shipped configurations deployed
into a temporary directory, a router process, sessions, counters.

The configurations are the files in ``companion/zenoh_configs/`` with only their deployment
details rewritten (the ``/etc/skyleash/zenoh/`` paths → ``tmp_path``, port 7447 → a free one),
so the tests exercise the shipped ACLs verbatim.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from companion import zenoh_config

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "companion" / "zenoh_configs"
ETC = "/etc/skyleash/zenoh/"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_listening(port: int, timeout: float = 20.0) -> float:
    """Until something accepts TCP on 127.0.0.1:``port``; returns the monotonic time."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return time.monotonic()
        time.sleep(0.005)
    raise AssertionError(f"nothing listens on 127.0.0.1:{port}")


def deploy(name: str, tmp_path: Path, port: int) -> Path:
    """``companion/zenoh_configs/<name>`` with its paths under ``tmp_path`` and port ``port``."""
    text = (CONFIGS / name).read_text()
    assert ETC in text or "usrpwd" in name, name
    text = text.replace(ETC, f"{tmp_path}/").replace(":7447", f":{port}")
    out = tmp_path / name
    out.write_text(text)
    return out


def config(path: Path, **overrides: str) -> zenoh.Config:
    """The configuration a process gets from ``--zenoh-config path``, plus raw overrides
    (``{"transport/auth/usrpwd/password": '"x"'}`` style, keys with ``/`` given as ``__``)."""
    conf = zenoh_config.build_config(zenoh_config.ZenohOptions(config_file=str(path)), [])
    for key, value in overrides.items():
        conf.insert_json5(key.replace("__", "/"), value)
    return conf


def try_open(conf: zenoh.Config) -> tuple[zenoh.Session | None, str, float]:
    """(session or None, the error, seconds the attempt took)."""
    t0 = time.monotonic()
    try:
        s = zenoh.open(conf)
    except zenoh.ZError as e:
        return None, str(e), time.monotonic() - t0
    return s, "", time.monotonic() - t0


class Router:
    """``python -m sitl.cli.router --zenoh-config FILE`` (``skyleash-sitl router`` without
    loading the other subcommands) on ``port``; stopped by its PID."""

    def __init__(self, config_path: Path, port: int, log_dir: Path) -> None:
        self.config_path, self.port, self.log_dir = config_path, port, log_dir
        self.proc: subprocess.Popen[bytes] | None = None
        self.starts = 0
        self.started_at = 0.0
        """Monotonic time of the last spawn."""

    def start(self, wait: bool = True) -> float:
        """Spawn; with ``wait``, until it accepts TCP.  Returns the spawn time."""
        self.starts += 1
        log = self.log_dir / f"router-{self.port}-{self.starts}.log"
        self.started_at = time.monotonic()
        with open(log, "wb") as f:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "sitl.cli.router", "--zenoh-config", str(self.config_path)],
                cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)
        if wait:
            try:
                wait_listening(self.port)
            except AssertionError:
                self.kill()
                raise AssertionError("router did not come up:\n" + log.read_text()) from None
        return self.started_at

    def kill(self, sig: int = signal.SIGKILL) -> None:
        p = self.proc
        if p is not None and p.poll() is None:
            os.kill(p.pid, sig)
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.kill(p.pid, signal.SIGKILL)
                p.wait(timeout=5)
        self.proc = None

    def __enter__(self) -> Router:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.kill(signal.SIGTERM)


class Counter:
    """Payloads delivered to a callback, thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.items: list[tuple[float, bytes, str]] = []

    def __call__(self, sample: Any) -> None:
        payload = sample.payload.to_bytes() if sample.payload is not None else b""
        with self._lock:
            self.items.append((time.monotonic(), payload, str(getattr(sample, "kind", ""))))

    def count(self, pred: Callable[[bytes, str], bool] = lambda p, k: True) -> int:
        with self._lock:
            return sum(1 for _, p, k in self.items if pred(p, k))

    def wait(self, n: int, timeout: float,
             pred: Callable[[bytes, str], bool] = lambda p, k: True) -> int:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.count(pred) >= n:
                break
            time.sleep(0.005)
        return self.count(pred)


def make_pki(d: Path) -> Path:
    """CA, router certificate (SAN localhost, 127.0.0.1), CA-signed client certificates
    CN=companion, rover, intruder, and a self-signed ``rogue`` with CN=companion; EC P-256,
    via the openssl CLI.  Returns the directory (``pki/``)."""
    pki = d / "pki"
    pki.mkdir()

    def ossl(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=pki, check=True, capture_output=True, timeout=30)

    def key(name: str) -> None:
        ossl("ecparam", "-name", "prime256v1", "-genkey", "-noout", "-out", f"{name}-key.pem")

    key("ca")
    ossl("req", "-x509", "-new", "-key", "ca-key.pem", "-subj", "/CN=skyleash-test-ca",
         "-days", "2", "-out", "ca.pem", "-addext", "basicConstraints=critical,CA:TRUE",
         "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    for name, san in (("router", "DNS:localhost,IP:127.0.0.1"), ("companion", "DNS:companion"),
                      ("rover", "DNS:rover"), ("intruder", "DNS:intruder")):
        key(name)
        ext = pki / f"{name}.ext"
        ext.write_text(f"subjectAltName={san}\nextendedKeyUsage=serverAuth,clientAuth\n"
                       "basicConstraints=CA:FALSE\n")
        ossl("req", "-new", "-key", f"{name}-key.pem", "-subj", f"/CN={name}",
             "-out", f"{name}.csr")
        ossl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca-key.pem",
             "-CAcreateserial", "-days", "2", "-extfile", ext.name, "-out", f"{name}.pem")
    key("rogue")
    ossl("req", "-x509", "-new", "-key", "rogue-key.pem", "-subj", "/CN=companion", "-days", "2",
         "-out", "rogue.pem", "-addext", "subjectAltName=DNS:companion",
         "-addext", "extendedKeyUsage=serverAuth,clientAuth")
    return pki
