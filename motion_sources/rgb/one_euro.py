"""The One-Euro filter (Casiez, Roussel, Vogel, CHI 2012) on arrays: an adaptive low-pass whose
cutoff rises with the signal's speed, so a still pose is smoothed hard and a fast one lags
little.

Per sample, with ``dt`` the time since the last one:

    dx      = (x - x_prev) / dt                      (raw derivative)
    dx_hat  = lowpass(dx, alpha(d_cutoff_hz))        (smoothed derivative)
    cutoff  = min_cutoff_hz + beta * |dx_hat|
    x_hat   = lowpass(x, alpha(cutoff))
    alpha(f) = 1 / (1 + 1 / (2 pi f dt))

Every element of the array is filtered independently (its own cutoff). A sample whose time is
not after the last one's returns the last output unchanged; :meth:`reset` forgets the history
(after the person was lost).
"""

from __future__ import annotations

import math

import numpy as np


def _alpha(cutoff_hz, dt_secs: float):
    tau = 1.0 / (2.0 * math.pi * cutoff_hz)
    return 1.0 / (1.0 + tau / dt_secs)


class OneEuroFilter:
    def __init__(self, *, min_cutoff_hz: float = 1.5, beta: float = 0.3, d_cutoff_hz: float = 1.0):
        if not (min_cutoff_hz > 0 and d_cutoff_hz > 0 and beta >= 0):
            raise ValueError("min_cutoff_hz and d_cutoff_hz must be > 0, beta >= 0")
        self.min_cutoff_hz = min_cutoff_hz
        self.beta = beta
        self.d_cutoff_hz = d_cutoff_hz
        self.reset()

    def reset(self) -> None:
        self._t: float | None = None
        self._x: np.ndarray | None = None
        self._dx: np.ndarray | None = None

    def __call__(self, x, t_secs: float) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if self._x is None or self._t is None:
            self._t, self._x, self._dx = t_secs, x.copy(), np.zeros_like(x)
            return x.copy()
        if x.shape != self._x.shape:
            raise ValueError(f"shape changed from {self._x.shape} to {x.shape}")
        dt = t_secs - self._t
        if not dt > 0:
            return self._x.copy()
        dx = (x - self._x) / dt
        dx_hat = self._dx + _alpha(self.d_cutoff_hz, dt) * (dx - self._dx)
        cutoff = self.min_cutoff_hz + self.beta * np.abs(dx_hat)
        a = _alpha(cutoff, dt)
        x_hat = self._x + a * (x - self._x)
        self._t, self._x, self._dx = t_secs, x_hat, dx_hat
        return x_hat.copy()
