"""Helpers shared by the benchmarks: percentiles, a plain-text table, the machine's facts and the JSON result file.

Every benchmark prints a table and writes ``{"benchmark", "machine", "argv", "results"}`` as JSON (default
``benchmarks/results/<name>.json``). ``machine`` records what scales every number: CPU model, core count, Python,
kernel and the load average before and after the run (the machine may be shared).
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def stats_us(samples_us: Sequence[float] | np.ndarray) -> dict[str, float]:
    """Median, p99, p99.9 and max of a sample (µs in, µs out); empty input gives NaNs."""
    a = np.asarray(samples_us, dtype=float)
    if a.size == 0:
        return {"median": float("nan"), "p99": float("nan"), "p99.9": float("nan"), "max": float("nan"), "n": 0}
    p50, p99, p999 = np.percentile(a, (50.0, 99.0, 99.9))
    return {"median": float(p50), "p99": float(p99), "p99.9": float(p999), "max": float(a.max()), "n": int(a.size)}


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (or platform.processor())."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def calibration_us(repeats: int = 200) -> float:
    """Median time (µs) of a 100-iteration pure-Python loop: this machine's speed and present load in one number
    (the same loop as benchmarks/clik_safety.py's calibration row)."""
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        s = 0.0
        for k in range(100):
            s += k * 0.5
        samples.append((time.perf_counter() - t0) * 1e6)
    return float(np.median(samples))


def machine_info() -> dict[str, Any]:
    """Facts about this machine and its present load (load average over 1, 5, 15 min, calibration loop)."""
    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "implementation": sys.implementation.name,
        "kernel": platform.release(),
        "loadavg": [round(v, 2) for v in os.getloadavg()],
        "calibration_us": round(calibration_us(), 2),
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def format_table(headers: Sequence[str], rows: Sequence[Sequence[Any]], floatfmt: str = "{:.1f}") -> str:
    """A left-aligned first column and right-aligned numeric columns, as text."""
    cells = [[str(h) for h in headers]]
    for r in rows:
        cells.append([floatfmt.format(v) if isinstance(v, float) else str(v) for v in r])
    widths = [max(len(row[i]) for row in cells) for i in range(len(headers))]
    lines = []
    for k, row in enumerate(cells):
        parts = [row[0].ljust(widths[0])] + [c.rjust(w) for c, w in zip(row[1:], widths[1:], strict=True)]
        lines.append("  ".join(parts))
        if k == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def write_json(name: str, results: Any, path: str | Path | None = None, machine_before: dict[str, Any] | None = None
               ) -> Path:
    """Write the result file (``path`` or ``benchmarks/results/<name>.json``); returns its path.

    ``machine_before`` is :func:`machine_info` taken when the run started; the load average now is added as
    ``loadavg_after``.
    """
    out = Path(path) if path is not None else RESULTS_DIR / f"{name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    machine = dict(machine_before or machine_info())
    machine["loadavg_after"] = [round(v, 2) for v in os.getloadavg()]
    doc = {"benchmark": name, "machine": machine, "argv": sys.argv, "results": results}
    out.write_text(json.dumps(doc, indent=2, default=float) + "\n", encoding="utf-8")
    return out


def machine_line(machine: dict[str, Any]) -> str:
    """One line naming the machine and its load, printed under each table."""
    la = machine.get("loadavg", [])
    return (f"machine: {machine.get('cpu')}, {machine.get('cores')} cores, Python {machine.get('python')}, "
            f"load average {' '.join(f'{v:.2f}' for v in la)} at start, 100-iteration Python loop "
            f"{machine.get('calibration_us', float('nan')):.2f} µs")
