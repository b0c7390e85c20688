"""A pure core with thin I/O around it (docs/style.md section 1).

Device parsers, solvers, the math, the recording codec and evaluation take
arrays or bytes and timestamps in and give values out. They must not reach an
event loop, a thread, a socket, a device or a clock. This test reads each pure
module's source with ``ast`` (nothing is imported), follows its imports inside
``avatar_server`` transitively, and fails naming the chain of modules that
leads to a forbidden import. Imports inside functions count too.
"""

from __future__ import annotations

import ast
import sys
from functools import cache
from pathlib import Path

import pytest

PACKAGE = "avatar_server"
ROOT = Path(__file__).resolve().parent.parent / PACKAGE

FORBIDDEN = {
    "asyncio": "the event loop",
    "trio": "an event loop",
    "anyio": "an event loop",
    "selectors": "I/O multiplexing",
    "socket": "sockets",
    "socketserver": "sockets",
    "ssl": "sockets",
    "websockets": "the network",
    "serial": "serial devices (pyserial)",
    "hid": "HID devices (hidapi)",
    "hidapi": "HID devices",
    "usb": "USB devices",
    "threading": "threads",
    "_thread": "threads",
    "multiprocessing": "processes",
    "concurrent": "thread and process pools",
    "time": "a clock (timestamps are passed in)",
    "datetime": "the time of day",
}
"""Top-level modules a pure module may not import, and why."""

ALLOWED = {("avatar_server.evaluate", "time"), ("avatar_server.cli", "time"), ("avatar_server.offline", "time")}
"""(module, import) pairs that are fine: these time the solve with a monotonic timer."""

MONOTONIC_TIMERS = {"perf_counter", "perf_counter_ns", "monotonic", "monotonic_ns", "process_time"}

PENDING: dict[tuple[str, str], str] = {}
"""Known violations waiting for a fix; test_pending_violations_are_still_there keeps this honest."""


def _module_path(name: str) -> Path | None:
    rel = Path(*name.split(".")[1:])
    for p in (ROOT / rel / "__init__.py", (ROOT / rel).with_suffix(".py")):
        if p.is_file():
            return p
    return None


def _discover(pattern: str) -> list[str]:
    """Module names for "a.b" or "a.*" (every module of a sub-package), inside the package."""
    if not pattern.endswith(".*"):
        return [f"{PACKAGE}.{pattern}"]
    sub = pattern[:-2]
    folder = ROOT / sub
    assert folder.is_dir(), f"no sub-package {sub}"
    out = []
    for p in sorted(folder.glob("*.py")):
        out.append(f"{PACKAGE}.{sub}" if p.stem == "__init__" else f"{PACKAGE}.{sub}.{p.stem}")
    return out


PURE_PATTERNS = [
    "transforms", "skeleton", "joints", "calibration", "sensors", "solvers.*", "recording.*",
    "mocap.*", "evaluation.metrics", "evaluation.penetration", "evaluate", "bvh_writer", "wire.*", "devices.*",
    "mesh.shapes", "mesh.torso", "mesh.body", "daemon.pacing",
]
IMPURE = {"avatar_server.devices.transport", "avatar_server.devices.hid_transport", "avatar_server.devices.cli"}
"""The thin I/O layers that live beside the pure device parsers (threads, ports, a clock)."""
PURE_MODULES = [m for pat in PURE_PATTERNS for m in _discover(pat) if m not in IMPURE]


def imports_of(source: str, module: str, is_package: bool) -> list[tuple[str, str, int]]:
    """(imported module, its top-level name, line) for every import in ``source``.

    Relative imports are resolved against ``module``; ``from . import x`` gives
    ``pkg.x`` when x is a module of ours.
    """
    package = module if is_package else module.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                out.append((alias.name, alias.name.split(".")[0], node.lineno))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            out.append((target, target.split(".")[0], node.lineno))
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                if target.split(".")[0] == PACKAGE and _module_path(sub) is not None:
                    out.append((sub, PACKAGE, node.lineno))
    return out


@cache
def _direct(module: str) -> tuple[tuple[str, str, int], ...]:
    path = _module_path(module)
    assert path is not None, f"cannot find the source of {module}"
    return tuple(imports_of(path.read_text(encoding="utf-8"), module, path.name == "__init__.py"))


def violations(module: str, forbidden: dict[str, str] = FORBIDDEN) -> dict[tuple[str, str], str]:
    """{(module that imports it, forbidden name): "chain of imports"} reachable from ``module``."""
    found: dict[tuple[str, str], str] = {}
    seen = {module}
    stack = [(module, module)]
    while stack:
        current, chain = stack.pop()
        for target, top, line in _direct(current):
            if top in forbidden and (current, top) not in ALLOWED:
                found.setdefault((current, top), f"{chain} imports {target} (line {line}): {forbidden[top]}")
            elif top == PACKAGE:
                # "from avatar_server.x import y" also imports avatar_server and avatar_server.x
                parts = target.split(".")
                for k in range(1, len(parts) + 1):
                    name = ".".join(parts[:k])
                    if name not in seen and _module_path(name) is not None:
                        seen.add(name)
                        stack.append((name, f"{chain} -> {name}"))
    return found


def test_the_pure_module_list_is_not_empty_and_exists():
    assert len(PURE_MODULES) > 15
    for m in PURE_MODULES:
        assert _module_path(m) is not None, m


@pytest.mark.parametrize("module", PURE_MODULES)
def test_pure_module_reaches_no_event_loop_thread_socket_device_or_clock(module):
    bad = {k: v for k, v in violations(module).items() if k not in PENDING}
    assert not bad, "a pure module reaches I/O:\n" + "\n".join(sorted(bad.values()))


MESH_LIBRARIES = {"trimesh": "the mesh library (only the CLI and the daemon's HTTP route build meshes)"}
NO_MESH_LIBRARY = [m for pat in ("solvers.*", "wire.*", "skeleton", "transforms", "evaluation.*", "mesh.shapes",
                                 "mesh.torso", "mesh.body", "daemon.loop", "daemon.scene", "daemon.broadcast",
                                 "daemon.codec", "daemon.replay", "daemon.sources")
                   for m in _discover(pat)]
"""The solve path and the wire: trimesh is heavy to import and has no business there."""


@pytest.mark.parametrize("module", NO_MESH_LIBRARY)
def test_the_solve_path_and_the_wire_never_import_trimesh(module):
    bad = violations(module, MESH_LIBRARIES)
    assert not bad, "trimesh reached from the hot path:\n" + "\n".join(sorted(bad.values()))


def test_the_mesh_check_sees_the_glTF_writer():
    assert violations("avatar_server.mesh.gltf", MESH_LIBRARIES)
    assert violations("avatar_server.daemon.bodymesh", MESH_LIBRARIES)  # its lazy import counts


def test_pending_violations_are_still_there():
    """When one is fixed, remove it from PENDING so it can never come back."""
    reached = set()
    for m in PURE_MODULES:
        reached |= set(violations(m))
    stale = set(PENDING) - reached
    assert not stale, f"fixed, now remove from PENDING: {sorted(stale)}"


@pytest.mark.parametrize("module", sorted(m for m, name in ALLOWED if name == "time"))
def test_modules_that_time_the_solve_use_only_a_monotonic_timer(module):
    path = _module_path(module)
    if path is None:
        pytest.skip(f"{module} does not exist")
    tree = ast.parse(path.read_text(encoding="utf-8"))
    used = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module == "time":
            used |= {a.name for a in node.names}
        elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "time":
            used.add(node.attr)
    assert used <= MONOTONIC_TIMERS, f"{module} uses time.{sorted(used - MONOTONIC_TIMERS)}"


# --- the checker itself ----------------------------------------------------------------------------


def test_the_checker_sees_every_kind_of_import():
    src = (
        "import numpy as np\n"
        "import asyncio.subprocess\n"
        "from time import monotonic\n"
        "from . import transforms\n"
        "from ..skeleton import Skeleton\n"
        "def f():\n"
        "    import serial\n"
        "    from concurrent.futures import ThreadPoolExecutor\n"
    )
    got = imports_of(src, "avatar_server.solvers.paper", is_package=False)
    tops = {top for _, top, _ in got}
    assert {"numpy", "asyncio", "time", "serial", "concurrent", PACKAGE} <= tops
    targets = {t for t, _, _ in got}
    assert {"avatar_server.solvers", "avatar_server.skeleton", "concurrent.futures"} <= targets
    # relative imports inside a package's __init__ resolve against the package itself
    got = imports_of("from .pose import Pose\n", "avatar_server.solvers", is_package=True)
    assert ("avatar_server.solvers.pose", PACKAGE, 1) in got


def test_the_checker_follows_imports_into_impure_modules_of_ours(monkeypatch):
    fake = {
        "avatar_server.fake_pure": (("avatar_server.fake_io", PACKAGE, 3),),
        "avatar_server.fake_io": (("websockets", "websockets", 7),),
    }
    this = sys.modules[__name__]
    monkeypatch.setattr(this, "_module_path", lambda name: Path(name) if name in fake else None)
    monkeypatch.setattr(this, "_direct", lambda name: fake[name])
    found = violations("avatar_server.fake_pure")
    assert set(found) == {("avatar_server.fake_io", "websockets")}
    assert "avatar_server.fake_pure -> avatar_server.fake_io imports websockets" in next(iter(found.values()))
