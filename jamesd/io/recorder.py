"""``--record DIR``: what one run leaves behind for analysis and replay, written off the control path.

DIR/
  can.log       every CAN frame in and out, candump format (the bus hands each frame to a jamesd.can.canlog.CanLog)
  state.msgpack the state stream, one msgpack map per tick (every tick, independent of the Zenoh decimation)
  ticks.msgpack the controller's inputs and outputs: one ``{"reset": {"q": [...]}}`` map at activation, then one
                ``{"tick": k, "in": {...}, "out": {...}}`` map per tick (``jamesd replay DIR`` feeds the inputs
                back)
  config.toml   the resolved configuration (loadable again with ``jamesd --config``)
  run.json      the run's facts: start time, argv, period, mode, weights path and SHA-256, package version,
                exit status and the loop statistics (written at the end); ``ended_early`` with the reason when
                the recording stopped before the run did (a full disk)

:class:`Recorder` is an observer of the loop: the loop hands it each tick's bytes and the bus each CAN frame, and
writer threads write them, so a slow or full disk, or a removed USB stick, never blocks or raises in the tick or in
the stop path (stopping the boards depends on the bus alone). Everything written before a failure stays readable
(the files are flushed at least every second); the first failure ends the whole recording, is logged once with the
path and the free space, kept in :attr:`Recorder.error` and written to run.json as ``ended_early``. The state
message says whether the recording is running (``recording``) and how much it lost (``recording_dropped``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import queue
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO

import msgpack
import numpy as np

from jamesd.can.canlog import CanLog, free_space
from jamesd.config import Config
from jamesd.control.controller import TickInput, TickOutput

log = logging.getLogger(__name__)

CAN_LOG = "can.log"
STATE_FILE = "state.msgpack"
TICKS_FILE = "ticks.msgpack"
CONFIG_FILE = "config.toml"
RUN_FILE = "run.json"
FLUSH_INTERVAL_S = 1.0
RUN_RESERVE_BYTES = 16384  # run.json keeps this much disk space, so its final facts fit on a full disk
QUEUE_TICKS = 4096  # ticks the writer may fall behind before ticks are dropped (and counted): 41 s at 10 ms


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(e) for e in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def _is_table(v: Any) -> bool:
    return isinstance(v, dict)


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list | tuple) and len(v) > 0 and all(isinstance(e, dict) for e in v)


def _emit(table: dict[str, Any], prefix: str, out: list[str], array_item: bool = False) -> None:
    scalars = [(k, v) for k, v in table.items() if not _is_table(v) and not _is_table_array(v)]
    if prefix:
        out.append(f"\n[[{prefix}]]" if array_item else f"\n[{prefix}]")
    for k, v in scalars:
        out.append(f"{k} = {_toml_value(v)}")
    for k, v in table.items():
        name = f"{prefix}.{k}" if prefix else k
        if _is_table(v):
            _emit(v, name, out)
        elif _is_table_array(v):
            for item in v:
                _emit(item, name, out, array_item=True)


def config_to_toml(cfg: Config) -> str:
    """The full configuration as TOML that :func:`jamesd.config.load` reads back to an equal Config."""
    out: list[str] = ["# jamesd resolved configuration (every value, defaults included)"]
    _emit(dataclasses.asdict(cfg), "", out)
    return "\n".join(out) + "\n"


class Recorder:
    """Writes the CAN log, the state stream, the controller's ticks and the run's metadata into a recording directory.

    Args:
        directory: the recording directory (created if needed).
        cfg: the resolved configuration (written as config.toml).
        meta: the run's facts for run.json.
        can_channel: the CAN channel's name on the lines of can.log.

    Raises:
        OSError: the directory or its first files cannot be written (at start-up, before the loop).
    """

    def __init__(self, directory: str | Path, cfg: Config, meta: dict[str, Any], can_channel: str = "can0") -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        (self.dir / CONFIG_FILE).write_text(config_to_toml(cfg), encoding="utf-8")
        self.meta: dict[str, Any] = {}
        self._lock = threading.Lock()  # the error and run.json, written by the writer threads and close()
        self._write_meta(started_unix=time.time(), **meta)
        self._state: BinaryIO = open(self.dir / STATE_FILE, "wb")  # noqa: SIM115 (closed by the writer)
        self._ticks: BinaryIO = open(self.dir / TICKS_FILE, "wb")  # noqa: SIM115
        self.states = 0  # state maps written
        self._overflowed = 0  # ticks not queued: the writer fell behind, or the recording had stopped
        self.error: str | None = None  # why the recording stopped early (None while healthy)
        self.can_log = CanLog(self.dir / CAN_LOG, can_channel, on_error=self._failed)
        """Where the bus hands every CAN frame (:func:`jamesd.can.bus.open_bus` ``log=``)."""
        self._packer = msgpack.Packer(use_bin_type=True, autoreset=True)
        self._queue: queue.Queue[tuple[bytes, bytes] | None] = queue.Queue(QUEUE_TICKS)
        self._writer = threading.Thread(target=self._write_loop, name="jamesd-recorder", daemon=True)
        self._writer.start()

    # -- what the state message says --------------------------------------------------------------------------
    @property
    def active(self) -> bool:
        """True while the recording is written (False once it stopped early)."""
        return self.error is None

    @property
    def dropped_ticks(self) -> int:
        """Ticks (state maps) not recorded: the writer fell behind, or the recording had stopped."""
        return self._overflowed

    @property
    def dropped(self) -> int:
        """Ticks and CAN frames not recorded since the start (the state's ``recording_dropped``)."""
        return self._overflowed + self.can_log.dropped

    # -- the loop's side: never blocks, never raises -----------------------------------------------------------
    def on_reset(self, q: np.ndarray) -> None:
        """The controller was reset to hold ``q`` [n] (rad): the first record of ticks.msgpack."""
        self._put(b"", self._packer.pack({"reset": {"q": [float(v) for v in q]}}))

    def on_tick(self, tick: int, inp: TickInput | None, out: TickOutput | None, state: bytes) -> None:
        """Loop tick ``tick``: its controller input and output (None after an internal error) and its state map."""
        if self.error is not None:
            self._overflowed += 1
            return
        rec = (b"" if inp is None or out is None else
               self._packer.pack({"tick": tick, "in": tick_input_record(inp), "out": tick_output_record(out)}))
        self._put(state, rec)

    def write_state(self, packed: bytes) -> None:
        """Append one packed state map alone (tools that write recordings without a controller)."""
        self._put(packed, b"")

    def _put(self, state: bytes, tick: bytes) -> None:
        if self.error is not None:
            self._overflowed += 1
            return
        try:
            self._queue.put_nowait((state, tick))
        except queue.Full:
            self._overflowed += 1

    # -- the writer thread ----------------------------------------------------------------------------------
    def _write_loop(self) -> None:
        last_flush = time.monotonic()
        f = self._state  # the file being written (for the error message)
        while self.error is None:
            try:
                item = self._queue.get(timeout=FLUSH_INTERVAL_S)
            except queue.Empty:
                item = ()
            try:
                if item is None:
                    self._flush()
                    return
                if item:
                    state, tick = item
                    if state:
                        f = self._state
                        f.write(state)
                        self.states += 1
                    if tick:
                        f = self._ticks
                        f.write(tick)
                if time.monotonic() - last_flush >= FLUSH_INTERVAL_S:
                    self._flush()
                    last_flush = time.monotonic()
            except OSError as exc:
                self._failed(self._describe(exc, f))
                return

    def _flush(self) -> None:
        for f in (self._state, self._ticks):
            try:
                f.flush()
            except OSError as exc:  # name the file that failed
                raise OSError(exc.errno, exc.strerror, f.name) from None

    def _describe(self, exc: OSError, f: BinaryIO) -> str:
        return f"{exc.strerror or exc} writing {exc.filename or f.name} ({free_space(self.dir)})"

    def _failed(self, reason: str) -> None:
        """The first failure of any file ends the whole recording (called from a writer thread): logged once and
        said in run.json at once (in case the run ends without a clean close)."""
        with self._lock:
            if self.error is not None:
                return
            self.error = f"{reason}; the recording up to here is kept"
        self.can_log.fail(self.error)
        log.error("recording stopped: %s", self.error)
        self._write_meta(ended_early=self.error)

    # -- the end ----------------------------------------------------------------------------------------------
    def close(self, **final: Any) -> None:
        """Write what is queued, close the files and add ``final`` facts to run.json. Never raises."""
        if self._writer.is_alive():
            if self.error is None:  # (after a failure the writer ends by itself, within a second)
                with contextlib.suppress(queue.Full):
                    self._queue.put(None, timeout=5.0)
            self._writer.join(10.0)
        self.can_log.close()
        for f in (self._state, self._ticks):
            try:
                f.close()
            except OSError as exc:
                self._failed(self._describe(exc, f))
        facts = dict(final, states=self.states, dropped_ticks=self._overflowed, can_frames=self.can_log.written,
                     dropped_can_frames=self.can_log.dropped, finished_unix=time.time())
        if self.error is not None:
            facts["ended_early"] = self.error
        self._write_meta(**facts)

    def _write_meta(self, **facts: Any) -> None:
        """run.json with ``facts`` added, written over the file's own blocks (padded to :data:`RUN_RESERVE_BYTES`
        with trailing blanks, still JSON), so that it can be rewritten on a full disk. Never raises after start-up."""
        with self._lock:
            self.meta.update(facts)
            data = (json.dumps(self.meta, indent=2, default=str) + "\n").encode()
            path = self.dir / RUN_FILE
            try:
                with open(path, "r+b" if path.exists() else "wb") as f:
                    f.write(data + b" " * max(0, RUN_RESERVE_BYTES - len(data)))
                    f.truncate()
            except OSError as exc:
                if "started_unix" in facts:  # the first write: at start-up, where a failure is a start-up error
                    raise
                log.error("could not write %s: %s", path, exc)


def _plain(a: np.ndarray) -> list[float]:
    """An array [n] as a list of Python floats (what msgpack writes)."""
    return [float(v) for v in a]


def tick_input_record(inp: TickInput) -> dict[str, Any]:
    """A :class:`TickInput` as plain data (floats exact: msgpack keeps float64 bit for bit)."""
    return {"q": _plain(inp.q), "qd": _plain(inp.qd),
            "target": None if inp.target is None else _plain(inp.target), "dt": float(inp.dt),
            "mode": str(inp.mode), "target_time": None if inp.target_time is None else float(inp.target_time)}


def tick_output_record(out: TickOutput) -> dict[str, Any]:
    """The replayable part of a :class:`TickOutput` (everything but the phase times) as plain data."""
    return {"qd_cmd": _plain(out.qd_cmd), "q_cmd": _plain(out.q_cmd), "x": _plain(out.x),
            "x_ref": _plain(out.x_ref), "xd_ref": _plain(out.xd_ref), "result": str(out.result),
            "reachable": out.reachable, "saturated": bool(out.saturated), "fault": out.fault}


def read_ticks(directory: str | Path) -> Iterator[dict[str, Any]]:
    """Iterate the records of a recording's ticks.msgpack, in order (a truncated last record is dropped)."""
    with open(Path(directory) / TICKS_FILE, "rb") as f:
        unpacker = msgpack.Unpacker(f, raw=False)
        try:
            yield from unpacker
        except (msgpack.OutOfData, ValueError):
            return


def read_states(directory: str | Path) -> Iterator[dict[str, Any]]:
    """Iterate the state maps of a recording, in order."""
    with open(Path(directory) / STATE_FILE, "rb") as f:
        yield from msgpack.Unpacker(f, raw=False)
