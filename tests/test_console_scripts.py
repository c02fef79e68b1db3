"""Every console script the two distributions install answers --help (a user's first command) with exit 0, in
plain text (no reStructuredText markup)."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
# jamesd's, and the client distribution's (jamesd-target, jamesd-ctl: only jamesd-client declares them)
SCRIPTS = {**tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"],
           **tomllib.loads((ROOT / "client" / "pyproject.toml").read_text())["project"]["scripts"]}


def test_the_client_scripts_are_declared_by_the_client_only() -> None:
    ours = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert "jamesd-target" not in ours and "jamesd-ctl" not in ours
    assert {"jamesd-target", "jamesd-ctl"} <= set(SCRIPTS)


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_help(name: str) -> None:
    module, func = SCRIPTS[name].split(":")
    code = f"import sys; from {module} import {func} as m; sys.argv[0] = {name!r}; sys.exit(m(['--help']))"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "usage:" in proc.stdout
    assert "``" not in proc.stdout and ":class:" not in proc.stdout, proc.stdout
