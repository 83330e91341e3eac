"""The paper's cubic spline (§2.3, eqs. 1-7), in Hermite form.

Steps, in the order ``CubicHermiteSpline.fit`` runs them:
  1. Knots (x_i, y_i), i = 0..n, strictly increasing x; dx_i = x_{i+1} - x_i.
  2. Interior rows, eq. 6 (continuity of the second derivative, eqs. 4-5):
       (1 - a_i) v_{i-1} + 2 v_i + a_i v_{i+1} = b_i,
       a_i = dx_{i-1} / (dx_{i-1} + dx_i),
       b_i = 3 ((1 - a_i)/dx_{i-1} (y_i - y_{i-1}) + a_i/dx_i (y_{i+1} - y_i)).
  3. End rows: clamped (v_0 or v_n given), or a given second derivative
     (eq. 7 is the natural case f'' = 0):
       2 v_0 + v_1 = 3/dx_0 (y_1 - y_0) - f''_0 dx_0 / 2
       v_{n-1} + 2 v_n = 3/dx_{n-1} (y_n - y_{n-1}) + f''_n dx_{n-1} / 2
     (eqs. 3a/3b solved for the end condition).
  4. Solve the tridiagonal system for the knot slopes v_i (banded solver).
  5. Evaluate each piece by eq. 1 / eq. 8 (cubic Hermite basis), and its
     first three derivatives analytically.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_banded


@dataclass(frozen=True)
class EndCondition:
    """``kind`` is "velocity" (clamped) or "acceleration" (f'' given; 0 is natural)."""

    kind: str
    value: float = 0.0

    @staticmethod
    def natural() -> "EndCondition":
        return EndCondition("acceleration", 0.0)

    @staticmethod
    def clamped(v: float) -> "EndCondition":
        return EndCondition("velocity", float(v))


class CubicHermiteSpline:
    """A C2 cubic spline stored as knots, values and knot slopes (eq. 1)."""

    def __init__(self, x: np.ndarray, y: np.ndarray, v: np.ndarray):
        self.x = np.asarray(x, float)
        self.y = np.asarray(y, float)
        self.v = np.asarray(v, float)

    @classmethod
    def fit(cls, x, y, start: EndCondition, end: EndCondition) -> "CubicHermiteSpline":
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        n = len(x) - 1
        if n < 1:
            raise ValueError("a spline section needs at least two knots")
        dx = np.diff(x)
        if np.any(dx <= 0):
            raise ValueError("spline knots must be strictly increasing")
        # Banded storage: ab[0] super-diagonal, ab[1] diagonal, ab[2] sub-diagonal.
        ab = np.zeros((3, n + 1))
        rhs = np.zeros(n + 1)
        # Interior rows, eq. 6.
        for i in range(1, n):
            a = dx[i - 1] / (dx[i - 1] + dx[i])
            ab[2, i - 1] = 1.0 - a          # coefficient of v_{i-1}
            ab[1, i] = 2.0
            ab[0, i + 1] = a                # coefficient of v_{i+1}
            rhs[i] = 3.0 * ((1.0 - a) / dx[i - 1] * (y[i] - y[i - 1]) + a / dx[i] * (y[i + 1] - y[i]))
        # Start row.
        if start.kind == "velocity":
            ab[1, 0] = 1.0
            rhs[0] = start.value
        else:
            ab[1, 0] = 2.0
            ab[0, 1] = 1.0
            rhs[0] = 3.0 / dx[0] * (y[1] - y[0]) - start.value * dx[0] / 2.0
        # End row.
        if end.kind == "velocity":
            ab[1, n] = 1.0
            rhs[n] = end.value
        else:
            ab[2, n - 1] = 1.0
            ab[1, n] = 2.0
            rhs[n] = 3.0 / dx[n - 1] * (y[n] - y[n - 1]) + end.value * dx[n - 1] / 2.0
        v = solve_banded((1, 1), ab, rhs)
        return cls(x, y, v)

    def __call__(self, xq, nu: int = 0) -> np.ndarray:
        """Value (nu = 0) or nu-th derivative (nu <= 3) at xq (within the knots)."""
        xq = np.asarray(xq, float)
        i = np.clip(np.searchsorted(self.x, xq, side="right") - 1, 0, len(self.x) - 2)
        x0, x1 = self.x[i], self.x[i + 1]
        h = x1 - x0
        t = (xq - x0) / h
        y0, y1, v0, v1 = self.y[i], self.y[i + 1], self.v[i] * h, self.v[i + 1] * h
        # Hermite basis of eq. 1 in t = (x - x0)/h.
        if nu == 0:
            h00 = (1 + 2 * t) * (1 - t) ** 2
            h10 = t * (1 - t) ** 2
            h01 = t * t * (3 - 2 * t)
            h11 = t * t * (t - 1)
            return h00 * y0 + h10 * v0 + h01 * y1 + h11 * v1
        if nu == 1:
            d00 = 6 * t * t - 6 * t
            d10 = 3 * t * t - 4 * t + 1
            d01 = -d00
            d11 = 3 * t * t - 2 * t
            return (d00 * y0 + d10 * v0 + d01 * y1 + d11 * v1) / h
        if nu == 2:
            d00 = 12 * t - 6
            d10 = 6 * t - 4
            d01 = -d00
            d11 = 6 * t - 2
            return (d00 * y0 + d10 * v0 + d01 * y1 + d11 * v1) / (h * h)
        if nu == 3:
            return (12 * y0 + 6 * v0 - 12 * y1 + 6 * v1) / (h ** 3) + 0 * t
        raise ValueError("derivative order must be 0..3")
