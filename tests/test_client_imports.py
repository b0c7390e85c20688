"""The Python client's import boundary (issue 4: "it depends only on the wire codec,
not on the solver").

``clients/python/avatar_client`` may import the standard library, the third-party
packages its pyproject declares, and of avatar-server only ``avatar_server.wire``,
always as ``from avatar_server.wire import ...``. Its FK module is pure (no event
loop, socket or clock). Read with ``ast`` (nothing imported), then checked once at
run time in a fresh interpreter.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

CLIENT = Path(__file__).resolve().parent.parent / "clients" / "python"
PACKAGE = CLIENT / "avatar_client"
MODULES = sorted(PACKAGE.glob("*.py"))
THIRD_PARTY = {"numpy", "msgpack", "websockets"}
PURE = {"kinematics.py"}
NOT_IN_PURE = {"asyncio", "websockets", "socket", "time", "threading", "concurrent", "selectors", "ssl"}


def imports(path: Path) -> list[tuple[str, int, str]]:
    """(module, line, how) for every absolute import; how is "import" or "from"."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno, "import") for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            out.append((node.module or "", node.lineno, "from"))
    return out


def test_the_package_is_there():
    assert {"__init__.py", "client.py", "kinematics.py"} <= {p.name for p in MODULES}


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.name)
def test_the_client_imports_only_the_wire_codec_of_avatar_server(path):
    bad = []
    for mod, line, how in imports(path):
        top = mod.split(".")[0]
        if top == "avatar_server":
            if not (how == "from" and mod == "avatar_server.wire"):
                bad.append(f"{path.name}:{line}: {how} {mod} (only `from avatar_server.wire import ...`)")
        elif top not in THIRD_PARTY and top not in sys.stdlib_module_names and top != "__future__":
            bad.append(f"{path.name}:{line}: {mod} is not a declared dependency")
        elif path.name in PURE and top in NOT_IN_PURE:
            bad.append(f"{path.name}:{line}: {mod} in a pure module")
    assert not bad, "\n".join(bad)


def test_the_declared_dependencies_are_what_it_imports():
    meta = tomllib.loads((CLIENT / "pyproject.toml").read_text(encoding="utf-8"))
    declared = {d.split(">")[0].split("=")[0].split("<")[0].strip().replace("-", "_")
                for d in meta["project"]["dependencies"]}
    assert declared == THIRD_PARTY | {"avatar_server"}


def test_importing_the_client_loads_no_solver_skeleton_or_daemon():
    code = ("import sys, json; import {m}; "
            "print(json.dumps(sorted(n for n in sys.modules if n.split('.')[0] == 'avatar_server')))")

    def loaded(module: str) -> set[str]:
        r = subprocess.run([sys.executable, "-c", code.format(m=module)], capture_output=True, text=True,
                           timeout=60, check=True)
        return set(json.loads(r.stdout))

    client, wire = loaded("avatar_client"), loaded("avatar_server.wire")
    assert client == wire, f"the client loads more of avatar_server than the wire codec: {sorted(client - wire)}"
    for name in ("avatar_server.solvers", "avatar_server.skeleton", "avatar_server.daemon",
                 "avatar_server.calibration", "avatar_server.offline"):
        assert name not in client
