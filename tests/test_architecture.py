"""DESIGN.md's dependency direction and no-I/O rule, enforced on the source.

protocols/ ← companion/ ← sitl/: protocols imports nothing of the project; companion never
imports sitl; companion/core imports only companion.core and protocols. protocols/ and
companion/core/ import no I/O, clock or thread module and use no global RNG.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
IO_MODULES = {"socket", "zenoh", "threading", "asyncio", "time", "select", "selectors",
              "subprocess", "multiprocessing", "signal", "serial", "urllib", "http",
              "pymavlink.mavutil", "datetime"}
GLOBAL_RNG = re.compile(r"np\.random\.(rand|randn|random|normal|uniform|seed|randint|choice)\(")


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return names


def _files(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def _top(name: str) -> str:
    return name.split(".")[0]


@pytest.mark.parametrize("package", ["protocols", "companion/core"])
def test_pure_layers_do_no_io(package):
    files = _files(package)
    assert files, f"{package} has no modules"
    for f in files:
        bad = {n for n in _imports(f) if n in IO_MODULES or _top(n) in IO_MODULES}
        assert not bad, f"{f.relative_to(ROOT)} imports I/O modules {sorted(bad)}"
        assert not GLOBAL_RNG.search(f.read_text(encoding="utf-8")), \
            f"{f.relative_to(ROOT)} uses numpy's global RNG; pass a Generator"


def test_dependency_direction():
    rules = {
        "protocols": {"companion", "sitl", "tools", "tests"},
        "companion": {"sitl", "tools", "tests"},
        "sitl": {"tools", "tests"},
    }
    for package, forbidden in rules.items():
        for f in _files(package):
            bad = {n for n in _imports(f) if _top(n) in forbidden}
            assert not bad, f"{f.relative_to(ROOT)} imports {sorted(bad)} against DESIGN.md"


def test_core_imports_only_core_and_protocols():
    for f in _files("companion/core"):
        bad = {n for n in _imports(f) if _top(n) == "companion"
               and not n.startswith("companion.core")}
        assert not bad, f"{f.relative_to(ROOT)} imports adapters {sorted(bad)}"


def test_the_rule_catches_a_violation(tmp_path):
    """The checker itself: a module importing socket is seen."""
    bad = tmp_path / "bad.py"
    bad.write_text("import socket\nfrom time import monotonic\n")
    assert {"socket", "time", "time.monotonic"} <= _imports(bad)
