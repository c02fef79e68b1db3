"""Warm-up: run a throwaway controller through every phase before the loop starts.

The first call of some numerical kernels costs milliseconds, once per process: OpenBLAS allocates and touches its
work buffers at the first matrix product or LAPACK solve (NumPy's and SciPy's each), and with ``mlockall`` every
page is faulted in on the spot. Measured on the hardware path (``jamesd --can-interface udp_multicast`` to a
``jamesd-emulator`` process, real-time setup on): the tick that took the first target spent 29 ms in ``control``
and the loop-stall check stopped the arm; in a bare process the first ``scipy.linalg.lapack.dposv`` took 8.1 ms and
the first 3×4 matrix product 8.2 ms (the later ones 0.05 ms and a few µs).

:func:`warm_up` builds a second controller from the same factory (so that the controller the loop uses keeps its
initial state: nothing of the warm-up can leak into a run, a recording or its replay) and steps it through
holding, following a reachable and an unreachable target, an operator hold and a fault, on a simulated arm that
moves as commanded. Call it before the real-time setup (``mlockall`` then locks what it allocated).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from jamesd.control.controller import Controller, ControlMode, TickInput

FOLLOW_TICKS = 25  # ticks toward each target: several planner steps and reachability-search updates
REACH_OFFSET_M = 0.03  # the reachable target: this far from the mid-range hand (m)
FAR_M = 2.0  # the unreachable target: this far (m), beyond any arm jamesd drives


def warm_up(make: Callable[[], Controller], dt: float) -> int:
    """Step a controller made by ``make`` through every phase with ticks of ``dt`` s; returns the ticks run.

    The controller is discarded; the one the loop uses is not touched.
    """
    ctl = make()
    ticks = 0
    q = 0.5 * (ctl.q_min + ctl.q_max)  # mid-range (rad)
    qd = np.zeros(ctl.n)
    ctl.reset(q)
    x0 = ctl.kin.fk(q)
    targets = (None, x0 + np.array([REACH_OFFSET_M, 0.0, 0.0]), x0 + np.array([0.0, 0.0, -FAR_M]))
    t = 0.0
    for target in targets:
        for _ in range(FOLLOW_TICKS if target is not None else 2):
            out = ctl.update(TickInput(q=q, qd=qd, target=target, dt=dt, mode=ControlMode.ACTIVE, target_time=t))
            qd = out.qd_cmd.copy()
            q = np.clip(q + qd * dt, ctl.q_min, ctl.q_max)  # the arm moves as commanded, inside its limits
            t += dt
            ticks += 1
    for mode in (ControlMode.HELD, ControlMode.ACTIVE, ControlMode.FAULT):
        ctl.update(TickInput(q=q, qd=qd, target=targets[1], dt=dt, mode=mode, target_time=t))
        ticks += 1
    return ticks
