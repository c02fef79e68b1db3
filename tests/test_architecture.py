"""Import boundaries of the layout (docs/architecture.md): what each layer may not import, checked on the source.

Every import counts, also one inside a function (a lazy import is still a dependency).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "jamesd"


def _imports(path: Path) -> set[str]:
    """Every module a file imports (absolute names; relative imports resolved against the package)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = path.relative_to(PKG.parent).with_suffix("").parts[:-node.level]
                out.add(".".join((*base, node.module)) if node.module else ".".join(base))
            elif node.module:
                out.add(node.module)
                out.update(f"{node.module}.{a.name}" for a in node.names)
    return out


def _files(*parts: str) -> list[Path]:
    files: list[Path] = []
    for part in parts:
        p = PKG / part
        files.extend(sorted(p.rglob("*.py")) if p.is_dir() else [p])
    return files


def _offenders(files: list[Path], forbidden: tuple[str, ...]) -> list[str]:
    bad = []
    for f in files:
        for mod in sorted(_imports(f)):
            if any(mod == x or mod.startswith(x + ".") for x in forbidden):
                bad.append(f"{f.relative_to(PKG.parent) if f.is_relative_to(PKG.parent) else f} imports {mod}")
    return bad


# the control core: no bus, Zenoh, emulator, clock, threads or the daemon's shell
CORE_FORBIDDEN = ("can", "zenoh", "mujoco", "time", "datetime", "threading", "socket", "asyncio",
                  "jamesd.can", "jamesd.io", "jamesd.emulator", "jamesd.daemon", "jamesd.plant", "jamesd.sim",
                  "jamesd.compose", "jamesd.loop", "jamesd.training", "jamesd.cli")


def test_the_control_core_imports_no_bus_zenoh_emulator_or_clock() -> None:
    assert _offenders(_files("control", "planner"), CORE_FORBIDDEN) == []


def test_the_daemon_and_the_plant_never_import_the_emulator_or_zenoh() -> None:
    files = _files("daemon.py", "plant.py", "control", "planner", "can", "io/link.py", "io/recorder.py")
    assert _offenders(files, ("jamesd.emulator", "mujoco", "zenoh", "jamesd.io.zenoh")) == []


def test_nothing_the_daemon_runs_imports_the_offline_training() -> None:
    runtime = [f for f in _files(".") if "training" not in f.parts and f.name != "__main__.py"]
    assert _offenders(runtime, ("jamesd.training",)) == []


@pytest.mark.parametrize("snippet, expected", [
    ("import time\n", {"time"}),
    ("def f():\n    from jamesd.can import boards\n", {"jamesd.can", "jamesd.can.boards"}),
])
def test_the_import_scanner_sees_lazy_imports(tmp_path: Path, snippet: str, expected: set[str]) -> None:
    f = tmp_path / "probe.py"
    f.write_text(snippet, encoding="utf-8")
    assert _imports(f) == expected
    assert _offenders([f], CORE_FORBIDDEN)


CLIENT = Path(__file__).resolve().parents[1] / "client" / "jamesd_client"
CLIENT_ALLOWED = ("zenoh", "msgpack", "jamesd_client")


def test_the_client_distribution_needs_only_zenoh_msgpack_and_the_standard_library() -> None:
    """jamesd-client (client/) is all a vision host installs: it imports nothing of jamesd, numpy or the stack."""
    import sys

    bad = []
    for f in sorted(CLIENT.rglob("*.py")):
        tree = ast.parse(f.read_text(encoding="utf-8"), filename=str(f))
        for node in ast.walk(tree):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module] if isinstance(node, ast.ImportFrom) and node.module and not node.level else [])
            for name in names:
                top = name.split(".")[0]
                if top not in sys.stdlib_module_names and top not in CLIENT_ALLOWED and top != "__future__":
                    bad.append(f"{f.name} imports {name}")
    assert bad == []


def test_jamesd_has_one_schema_the_clients() -> None:
    """jamesd.messages re-exports the client's schemas (one definition), it does not define its own."""
    import jamesd_client.messages as client_messages
    from jamesd import messages

    for name in ("STATE_FIELDS", "REASONS", "decode_target", "decode_state", "encode_target", "MessageError"):
        assert getattr(messages, name) is getattr(client_messages, name), name
