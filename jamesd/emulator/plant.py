"""``--virtual``: the real board driver on a python-can virtual bus, with the emulated boards and arm behind it.

:class:`EmulatedPlant` is a :class:`jamesd.plant.HardwarePlant` — the same driver, codec and frames as on the
robot — whose bus has the :class:`~jamesd.emulator.emulator.Emulator` on its other end. The emulator is stepped
from the caller's thread, never from a thread of its own (a spinning Python thread would hold the GIL for
milliseconds and delay the loop):

* in the loop, :meth:`EmulatedPlant.read` first runs the emulator up to ``now``;
* while the driver blocks (bring-up requests, the stop's settle time), its bus is a :class:`_SteppingBus` whose
  ``recv`` lets the emulator run for the time it waits, one millisecond at a time;
* with a :class:`jamesd.loop.SimulatedTime`, the emulator also runs up to each deadline before the loop's clock
  jumps to it, so its cost falls between the ticks, as a real arm's does.

Time is the caller's: ``time.monotonic``/``time.sleep`` for ``jamesd --virtual``, or a ``SimulatedTime`` for the
simulated-time harness (:mod:`jamesd.sim`), where a whole run is deterministic.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import time
from collections.abc import Callable

import can

from jamesd.can.bus import CanBus, FrameLog, open_bus
from jamesd.config import Config
from jamesd.emulator.emulator import CYCLE_S, Emulator
from jamesd.emulator.faults import FaultConfig
from jamesd.loop import SimulatedTime
from jamesd.plant import Feedback, HardwarePlant

_channels = itertools.count()


class _SteppingBus:
    """The driver's bus, whose blocking receive lets the emulator run for the time it waits."""

    def __init__(self, bus: CanBus, plant: EmulatedPlant) -> None:
        self._bus = bus
        self._plant = plant

    def __getattr__(self, name: str) -> object:  # send, close, channel_name, last_error, ... of the real bus
        return getattr(self._bus, name)

    def send(self, msg: can.Message, timeout: float | None = 0.0) -> bool:  # every tick: not via __getattr__
        return self._bus.send(msg, timeout)

    def recv(self, timeout: float | None = 0.0) -> can.Message | None:
        msg = self._bus.recv(0.0)
        if msg is not None or not timeout:
            return msg
        plant = self._plant
        deadline = plant.now() + timeout
        while True:
            plant.sleep(CYCLE_S)
            plant.advance_to(plant.now())
            msg = self._bus.recv(0.0)
            if msg is not None or plant.now() >= deadline:
                return msg


class EmulatedPlant(HardwarePlant):
    """The board driver on a virtual bus with the emulated boards and arm on the other end.

    Args:
        cfg: the configuration (its ``can`` section's interface and channel are replaced by the virtual bus).
        firmware: the emulated boards' generation, ``g1`` or ``g2``.
        faults: faults injected into the emulator (:class:`FaultConfig` or its text form).
        channel: the python-can virtual channel (default: one of this process's own).
        can_log: where the driver's bus hands every frame (the recorder's CAN log of ``--record``).
        time_source: a :class:`SimulatedTime` (the emulator then also runs up to every deadline the loop sleeps
            to); None: the real monotonic clock.
        emulator_options: further keyword arguments of :class:`Emulator` (elastic, start_q_deg, ...).

    Raises:
        ValueError: an unknown firmware generation or a bad fault specification.
    """

    def __init__(self, cfg: Config, *, firmware: str = "g1", faults: FaultConfig | str | None = None,
                 channel: str | None = None, can_log: FrameLog | None = None,
                 time_source: SimulatedTime | None = None, **emulator_options: object) -> None:
        channel = channel or f"jamesd-virtual-{os.getpid()}-{next(_channels)}"
        emu_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        try:
            self.emulator = Emulator(cfg, emu_bus, firmware=firmware, faults=faults, **emulator_options)
        except Exception:
            emu_bus.shutdown()
            raise
        self._emu_bus = emu_bus
        if time_source is None:
            self.now: Callable[[], float] = time.monotonic
            self.sleep: Callable[[float], None] = time.sleep
        else:
            self.now = time_source.now
            self.sleep = time_source.sleep
            time_source.on_sleep(self.advance_to)
        self._synced = self.now()  # the caller's time the emulator has run up to (s)
        can_cfg = dataclasses.replace(cfg.can, interface="virtual", channel=channel)
        self.channel = channel
        # the driver's side of the virtual bus; a simulated run's recording is stamped with the simulated time
        self.can_bus = open_bus(can_cfg, log=can_log, clock=time_source.now if time_source else None)
        super().__init__(_SteppingBus(self.can_bus, self), dataclasses.replace(cfg, can=can_cfg),  # type: ignore[arg-type]
                         clock=self.now)
        self.description = f"virtual bus {channel} (emulated {firmware.upper()} boards)"

    def advance_to(self, t: float) -> None:
        """Run the emulator up to the caller's time ``t`` (s); nothing if it is already there."""
        dt = t - self._synced
        if dt > 0.0:
            self.emulator.advance(dt)
            self._synced = t

    def read(self, now: float) -> Feedback:
        """Run the emulator up to ``now``, then read the boards' frames as the hardware plant does."""
        self.advance_to(now)
        return super().read(now)

    def close(self) -> None:
        """Close the driver's side (stop, broadcasts off, bus), then the emulator's bus."""
        try:
            super().close()
        finally:
            self._emu_bus.shutdown()
