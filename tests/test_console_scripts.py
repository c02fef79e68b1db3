"""Every console script the package installs answers --help (a user's first command) with exit 0."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

SCRIPTS = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"]["scripts"]


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_help(name: str) -> None:
    module, func = SCRIPTS[name].split(":")
    code = f"import sys; from {module} import {func} as m; sys.argv[0] = {name!r}; sys.exit(m(['--help']))"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "usage:" in proc.stdout
