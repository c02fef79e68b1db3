"""James's motor boards and arm, emulated: hardware-free runs of jamesd on any python-can bus.

``firmware`` (the DSP boards' G1/G2 firmware semantics), ``arm`` (MuJoCo physics of the arm and its motors),
``faults`` (fault injection), ``emulator`` (the composition: ``Emulator(config, bus, firmware, faults, elastic)``
with co-simulation ``advance(seconds)`` and real-time ``run(stop)``) and ``cli`` (``jamesd-emulator``).
See docs/emulator.md. The submodules are imported on demand (``arm`` pulls in MuJoCo).
"""
