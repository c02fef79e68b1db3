"""The target's position and velocity from the target stream: what the planners take as ξ's target part.

The paper's state ξ = [Δx, Δẋ] is the target minus the hand, velocity included (Remark 1: static and moving
targets). A vision process publishes positions, typically at 30 Hz, each optionally with a ``stamp`` (s, on the
vision host's clock) — never a velocity. :class:`TargetTracker` estimates it, once per control tick:

* a **new sample** is a target whose stamp differs from the previous one (or, for unstamped targets, whose
  position differs); its time is its stamp, or the controller's own tick clock (the sum of the ticks' dt) when it
  has none. Only differences of sample times are used, so the vision host's clock may have any offset;
* the velocity is the least-squares slope of the samples of the last ``window_s`` seconds (at least
  ``min_samples`` of them, spanning at least a third of the window; before that it is 0): jitter in the arrival
  of the samples costs nothing when they are stamped and averages out over the window when they are not;
* a sample farther than ``jump_m`` from where the previous ones predicted it is a **new target**, not a
  velocity: the window restarts from it and the velocity is 0 (a vision developer clicking a new point, a
  tracker switching objects). So does a stamp that goes backwards;
* a speed above ``speed_max_m_s`` is scaled down to it (no vision glitch sends the arm off at speed);
* with no new sample for ``timeout_s`` (the vision stopped, or the target is still and republished unstamped) the
  velocity is 0 and the target is taken where it was last seen;
* the position handed on is the newest sample extrapolated by the velocity over its age on the tick clock
  (at most ``timeout_s``).

Pure and deterministic: the same calls give the same estimates bit for bit. Units: m, m/s, s.
"""

from __future__ import annotations

import math

import numpy as np


class TargetTracker:
    """Position and velocity of the target, from its samples (see the module docstring).

    Args:
        window_s: the least-squares window of the velocity (s).
        jump_m: a sample this far from its prediction starts a new target (m).
        timeout_s: without a new sample for this long the velocity is 0 (s).
        speed_max_m_s: the largest speed handed on (m/s).
        min_samples: samples in the window before a velocity is estimated.
        capacity: samples kept at most (the window's, at the highest expected rate).

    After :meth:`update`: ``p`` [3] (m) and ``v`` [3] (m/s), this object's buffers, and ``new`` (bool: this tick's
    sample started a new target — the first one, a jump, a restart — rather than continuing a path). Counters:
    ``samples`` (new samples seen), ``jumps`` (new targets by distance), ``restarts`` (stamps going backwards or
    switching between stamped and unstamped), ``speed_limited`` (estimates scaled to ``speed_max_m_s``).
    """

    def __init__(self, window_s: float = 0.25, jump_m: float = 0.02, timeout_s: float = 0.25,
                 speed_max_m_s: float = 0.2, min_samples: int = 3, capacity: int = 64) -> None:
        for name, value in (("window_s", window_s), ("jump_m", jump_m), ("timeout_s", timeout_s),
                            ("speed_max_m_s", speed_max_m_s)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"target tracker: {name} must be > 0, not {value!r}")
        if not 2 <= min_samples <= capacity:
            raise ValueError(f"target tracker: min_samples must be in 2..capacity ({capacity}), not {min_samples}")
        self.window_s = float(window_s)
        self.jump_m = float(jump_m)
        self.timeout_s = float(timeout_s)
        self.speed_max = float(speed_max_m_s)
        self.min_samples = int(min_samples)
        self._t = np.zeros(capacity)  # sample times (s), oldest first, self._n of them
        self._pos = np.zeros((capacity, 3))  # sample positions (m)
        self._n = 0
        self.p = np.zeros(3)  # the target handed on (m)
        self.v = np.zeros(3)  # its velocity (m/s)
        self._slope = np.zeros(3)  # the window's velocity estimate (m/s)
        self._last = np.zeros(3)  # the newest sample (m)
        self._last_stamp: float | None = None
        self._stamped = False  # the window's samples carry stamps
        self._has = False  # a sample has been seen
        self._clock = 0.0  # the tick clock (s)
        self._seen_at = 0.0  # tick-clock time of the newest sample (s)
        self.new = False  # this tick's sample started a new target (the first, a jump, a restart)
        self.samples = 0
        self.jumps = 0
        self.restarts = 0
        self.speed_limited = 0

    def reset(self) -> None:
        """Forget every sample (activation, resume after a hold): the next target starts a new window."""
        self._n = 0
        self._has = False
        self._last_stamp = None
        self._slope.fill(0.0)
        self.v.fill(0.0)

    def update(self, target: np.ndarray, stamp: float | None, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """One tick: the newest valid target [3] (m) and its stamp (s, or None), dt (s) since the previous tick.

        Returns (position [3] m, velocity [3] m/s) of the target now (this object's ``p`` and ``v`` buffers).
        A non-finite target or stamp, or a bad dt, is taken as no new sample.
        """
        if math.isfinite(dt) and dt > 0.0:
            self._clock += dt
        ok = bool(np.isfinite(target).all()) and (stamp is None or math.isfinite(stamp))
        self.new = False
        if ok and self._is_new(target, stamp):
            self._add(target, stamp)
        age = self._clock - self._seen_at
        if not self._has:
            self.p[:] = target if ok else 0.0
            self.v.fill(0.0)
        elif age > self.timeout_s:  # stale: still, where it was last seen
            self.p[:] = self._last
            self.v.fill(0.0)
        else:
            self.v[:] = self._slope
            np.multiply(self.v, age, out=self.p)
            self.p += self._last
        return self.p, self.v

    # ----------------------------------------------------------------------------------------------------------
    def _is_new(self, target: np.ndarray, stamp: float | None) -> bool:
        if not self._has:
            return True
        if stamp is not None or self._last_stamp is not None:
            return stamp != self._last_stamp or not np.array_equal(target, self._last)
        return not np.array_equal(target, self._last)

    def _add(self, target: np.ndarray, stamp: float | None) -> None:
        t = self._clock if stamp is None else float(stamp)
        stamped = stamp is not None
        restart = not self._has
        if self._has and (stamped != self._stamped or (self._n and t <= self._t[self._n - 1])):
            restart = True  # a stamp going backwards (or repeated), or stamped ↔ unstamped: a new window
            self.restarts += 1
        elif self._has and self._n:
            pred = self._last + self._slope * (t - self._t[self._n - 1])
            if float(np.linalg.norm(target - pred)) > self.jump_m:
                restart = True  # a new target, not a velocity
                self.jumps += 1
        if restart:
            self.new = True
            self._n = 0
            self._slope.fill(0.0)
        self._stamped = stamped
        self._push(t, target)
        self._last[:] = target
        self._last_stamp = stamp
        self._seen_at = self._clock
        self._has = True
        self.samples += 1
        self._fit()

    def _push(self, t: float, p: np.ndarray) -> None:
        cap = self._t.shape[0]
        if self._n == cap:  # full: drop the oldest
            self._t[:-1] = self._t[1:]
            self._pos[:-1] = self._pos[1:]
            self._n -= 1
        self._t[self._n] = t
        self._pos[self._n] = p
        self._n += 1
        # samples older than the window go (the newest stays)
        first = int(np.searchsorted(self._t[:self._n], t - self.window_s, side="left"))
        if first > 0:
            keep = self._n - first
            self._t[:keep] = self._t[first:self._n]
            self._pos[:keep] = self._pos[first:self._n]
            self._n = keep

    def _fit(self) -> None:
        """The least-squares slope of the window's samples, or 0 with too few of them or too short a span."""
        n = self._n
        t = self._t[:n]
        if n < self.min_samples or t[-1] - t[0] < self.window_s / 3.0:
            self._slope.fill(0.0)
            return
        tc = t - t.mean()
        # relative to the newest sample (Σ tc = 0 up to rounding): identical samples give exactly 0
        self._slope[:] = tc @ (self._pos[:n] - self._pos[n - 1]) / float(tc @ tc)
        speed = float(np.linalg.norm(self._slope))
        if speed > self.speed_max:
            self._slope *= self.speed_max / speed
            self.speed_limited += 1
