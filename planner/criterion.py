"""The criterion box and the revision of unrealisable points (§3, Figs. 8-11).

Criterion box (Fig. 8): a discretised point i is realisable when the servo's
acceleration and jerk there are within the motor's limits,
|a_i| <= a_max and |j_i| <= j_max (finite differences, ``servo.timing``).

Revision (Figs. 9-10), one pass:
  1. Find the violators (points outside the box).
  2. Group consecutive violators into clusters.  For each cluster pick the
     point to move: dwell points are never moved (their positions decide the
     repeatability of the press, §2.3), so the point is the unprotected point
     nearest the cluster's worst violator among those its differences depend
     on (a_i on i-1..i+1, j_i on i-2..i+1).  For the paper's example that is
     point 120 before the dwell and point 132 after it.  A point already
     moved in an earlier pass whose cluster still violates hands over to the
     next unprotected point outwards.
  3. Try ``candidates`` equally spaced positions between the point's two
     neighbours (inclusive); keep the one whose three accelerations
     (i-1, i, i+1) are all within the limit and whose largest |a| is the
     smallest (the paper's "all within the limit and the smallest").
Passes repeat until no point violates, or ``max_passes`` is reached, which
raises ``RevisionError`` naming the points that could not be made feasible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.optimize import linprog

from .errors import RevisionError
from .servo import timing


@dataclass(frozen=True)
class BoxResult:
    accel: np.ndarray          # rad/s^2 per point
    jerk: np.ndarray           # rad/s^3 per point
    accel_violators: np.ndarray  # bool
    jerk_violators: np.ndarray   # bool

    @property
    def violators(self) -> np.ndarray:
        return np.flatnonzero(self.accel_violators | self.jerk_violators)


@dataclass(frozen=True)
class Revision:
    point: int           # 1-based point number (paper numbering)
    index: int           # 0-based grid index
    angle_deg: float
    before_mm: float
    after_mm: float
    neighbours_mm: tuple[float, float]
    feasible: bool       # all three accelerations within the limit
    pass_no: int


def criterion_box(s: np.ndarray, dt: float, lead_mm: float, a_max: float, j_max: float) -> BoxResult:
    _, a, j = timing(s, dt, lead_mm)
    return BoxResult(a, j, np.abs(a) > a_max, np.abs(j) > j_max)


def _clusters(idx: np.ndarray, n: int) -> list[list[int]]:
    out: list[list[int]] = []
    for i in sorted(int(x) for x in idx):
        if out and (i - out[-1][-1]) <= 1:
            out[-1].append(i)
        else:
            out.append([i])
    # The cycle is periodic: join the last cluster to the first across 0.
    if len(out) > 1 and out[0][0] == 0 and out[-1][-1] == n - 1:
        out[0] = out.pop() + out[0]
    return out


def three_accels(s: np.ndarray, i: int, cand: np.ndarray, dt: float, k: float) -> np.ndarray:
    """|a_{i-1}|, |a_i|, |a_{i+1}| (rad/s^2) for each candidate value of s_i."""
    n = len(s)
    w = np.array([s[(i + d) % n] for d in range(-2, 3)])
    W = np.repeat(w[None, :], len(cand), axis=0)
    W[:, 2] = cand
    return np.abs(W[:, 2:] - 2 * W[:, 1:-1] + W[:, :-2]) / dt**2 * k


def revise(
    s: np.ndarray,
    protected: np.ndarray,
    dt: float,
    lead_mm: float,
    a_max: float,
    j_max: float,
    candidates: int,
    max_passes: int,
    angles_deg: np.ndarray,
) -> tuple[np.ndarray, list[Revision], int]:
    """Return the revised copy of ``s``, the revisions made (one per moved
    point, its final position) and the number of passes used."""
    original = np.array(s, float)
    s = original.copy()
    n = len(s)
    k = 2.0 * np.pi / lead_mm
    moved: set[int] = set()
    last_pass: dict[int, int] = {}
    feasible_at: dict[int, bool] = {}
    for pass_no in range(1, max_passes + 1):
        box = criterion_box(s, dt, lead_mm, a_max, j_max)
        viol = box.violators
        if len(viol) == 0:
            return s, _revisions(original, s, last_pass, feasible_at, angles_deg), pass_no - 1
        severity = np.maximum(np.abs(box.accel) / a_max, np.abs(box.jerk) / j_max)
        targets: list[int] = []
        for cluster in _clusters(viol, n):
            worst = max(cluster, key=lambda i: severity[i])
            target = _pick_point(worst, protected, moved, n)
            if target is None:
                pts = sorted(i + 1 for i in cluster)
                raise RevisionError(
                    f"criterion box: points {pts} cannot be made feasible: every point that sets their "
                    "acceleration or jerk is a dwell point (never moved) or was already revised",
                    pts,
                )
            if target not in targets:
                targets.append(target)
        for i in targets:
            cand = np.linspace(s[(i - 1) % n], s[(i + 1) % n], candidates)
            acc = three_accels(s, i, cand, dt, k)
            ok = np.all(acc <= a_max, axis=1)
            # All three within the limit, and the smallest (largest of the three).
            score = np.where(ok, acc.max(1), np.inf)
            best = int(np.argmin(score)) if np.any(ok) else int(np.argmin(acc.max(1)))
            s[i] = cand[best]
            moved.add(i)
            last_pass[i] = pass_no
            feasible_at[i] = bool(ok[best])
    box = criterion_box(s, dt, lead_mm, a_max, j_max)
    viol = box.violators
    if len(viol):
        pts = [int(i) + 1 for i in viol]
        detail = ", ".join(
            f"{i + 1} ({angles_deg[i]:.2f} deg: a = {box.accel[i]:.0f} rad/s^2, j = {box.jerk[i]:.0f} rad/s^3)"
            for i in viol[:8]
        )
        raise RevisionError(
            f"criterion box: after {max_passes} revision passes points remain outside the box "
            f"(a_max = {a_max:g} rad/s^2, j_max = {j_max:g} rad/s^3): {detail}",
            pts, (s, _revisions(original, s, last_pass, feasible_at, angles_deg), max_passes),
        )
    return s, _revisions(original, s, last_pass, feasible_at, angles_deg), max_passes


def _revisions(original, s, last_pass, feasible_at, angles_deg) -> list[Revision]:
    n = len(s)
    return [
        Revision(
            i + 1, i, float(angles_deg[i]), float(original[i]), float(s[i]),
            (float(s[(i - 1) % n]), float(s[(i + 1) % n])), feasible_at[i], last_pass[i],
        )
        for i in sorted(last_pass)
    ]


def _pick_point(worst: int, protected: np.ndarray, moved: set[int], n: int) -> int | None:
    """The point to move for a violator at ``worst`` (module docstring, step 2)."""
    # Points whose positions enter a_worst (i-1..i+1) and j_worst (i-2..i+1), nearest first.
    influence = [(worst + d) % n for d in (0, -1, 1, -2)]
    movable = [i for i in influence if not protected[i]]
    fresh = [i for i in movable if i not in moved]
    if fresh:
        return fresh[0]
    if movable:
        # Every movable influencer was moved already: step outwards, away from
        # the protected span, to the next unprotected point not yet moved.
        start = movable[0]
        direction = -1 if protected[(start + 1) % n] else 1
        i = start
        for _ in range(n):
            i = (i + direction) % n
            if protected[i]:
                return None
            if i not in moved:
                return i
        return None
    # A violator deep inside a protected span: the nearest unprotected point.
    for d in range(1, n):
        for i in ((worst - d) % n, (worst + d) % n):
            if not protected[i] and i not in moved:
                return i
    return None


# -- the jerk-aware optimal revision ---------------------------------------------

@dataclass(frozen=True)
class DwellHold:
    """The dwell as the firmware's table plays it: crank angles of the pulses
    inside the dwell (deg), the slider there by inverse kinematics of the
    dwell depth (mm), and the slider tolerance that keeps the punch within
    ``tol_counts`` linear-encoder counts of that depth (mm of slider:
    tol_counts x mm per count / |dy/ds|)."""
    pulse_deg: np.ndarray
    s_mm: np.ndarray
    tol_mm: np.ndarray
    tol_counts: float

    def weights(self, n: int) -> np.ndarray:
        """Rows: the periodic cubic spline through n points 360/n deg apart,
        evaluated at ``pulse_deg``, as weights of the n point values."""
        x = np.arange(n + 1) * (360.0 / n)
        eye = np.vstack([np.eye(n), np.eye(n)[:1]])
        return CubicSpline(x, eye, bc_type="periodic")(self.pulse_deg)


def revise_optimal(
    s: np.ndarray,
    protected: np.ndarray,
    movable: np.ndarray,
    dt: float,
    lead_mm: float,
    a_max: float,
    j_max: float,
    angles_deg: np.ndarray,
    margin: float = 0.995,
    outside_weight: float = 0.02,
    hold: "DwellHold | None" = None,
) -> tuple[np.ndarray, list[Revision], int]:
    """The smallest change of the movable slider points that puts every point
    inside the criterion box (acceleration AND jerk), as one linear program.

    Variables: x = the slider positions of every point not ``protected`` (the
    dwell points stay exactly where they are); a change of a ``movable``
    point (the working window's) costs 1 per mm, of any other point
    ``outside_weight`` per mm: outside the window the punch path is free
    (§3) and the return motion is only "near uniform", so the program bends
    the return first and the window's punch path as little as it can.  At
    20 r/min and below the shipped profile needs no change; at 30 r/min the
    dwell's own acceleration (~1000 rad/s^2, fixed) can only be reached at the
    jerk limit by ramping from outside the window.  a_i and j_i of
    ``servo.timing`` are linear in s, so the box |a_i| <= margin a_max,
    |j_i| <= margin j_max of every point whose stencil (a: i-1..i+1, j:
    i-2..i+1) touches a variable is a set of linear inequalities.  Objective:
    the L1 deviation sum |x - x0| (auxiliary t >= |x - x0|), solved by
    scipy.optimize.linprog (HiGHS, deterministic); L1 moves few points, as
    the paper's revision does.  A point whose stencil touches no variable and
    violates, or an infeasible program, raises RevisionError naming the points.
    ``margin`` keeps the solution strictly inside the box (round-off).
    ``hold`` (``DwellHold``) adds the dwell between the grid points: the
    table's periodic cubic spline through the points is linear in them, so
    |spline(theta_p) - s_dwell(theta_p)| <= tol_p at every crank pulse p of
    the dwell is a set of linear inequalities too (the dwell points alone do
    not hold the spline between them and the free points next to the dwell).
    Returns (s revised, one Revision per moved point (pass 1), 1), or
    (s, [], 0) when nothing violates."""
    s0 = np.array(s, float)
    n = len(s0)
    box = criterion_box(s0, dt, lead_mm, a_max, j_max)
    hw = None if hold is None else hold.weights(n)         # the table's spline at the dwell pulses = hw @ s
    held = hw is None or bool(np.all(np.abs(hw @ s0 - hold.s_mm) <= hold.tol_mm))
    if len(box.violators) == 0 and held:
        return s0, [], 0
    k = 2.0 * np.pi / lead_mm
    var = np.flatnonzero(~protected)
    col = {int(i): c for c, i in enumerate(var)}
    nv = len(var)
    # rows: a_i = k/dt^2 (s_{i+1} - 2 s_i + s_{i-1});
    #       j_i = k/dt^3 (s_{i+1} - 3 s_i + 3 s_{i-1} - s_{i-2})
    stencils = (((1, 1.0), (0, -2.0), (-1, 1.0)), k / dt**2, margin * a_max), \
               (((1, 1.0), (0, -3.0), (-1, 3.0), (-2, -1.0)), k / dt**3, margin * j_max)
    A, b = [], []
    touched = np.zeros(n, bool)
    for taps, scale, lim in stencils:
        for i in range(n):
            row = np.zeros(nv)
            const = 0.0
            hit = False
            for d, w in taps:
                m = (i + d) % n
                if m in col:
                    row[col[m]] += w * scale
                    hit = True
                else:
                    const += w * scale * s0[m]
            if not hit:
                continue
            touched[i] = True
            A.append(row)
            b.append(lim - const)        #  a_i <= lim
            A.append(-row)
            b.append(lim + const)        # -a_i <= lim
    fixed_bad = [int(i) for i in box.violators if not touched[i]]
    if fixed_bad:
        pts = [i + 1 for i in fixed_bad]
        raise RevisionError(
            f"criterion box: points {pts} ({', '.join(f'{angles_deg[i]:.2f}' for i in fixed_bad[:8])} deg) "
            "violate and depend only on dwell points, which no revision moves", pts)
    if hw is not None:
        const = hw[:, protected] @ s0[protected]
        for sign in (1.0, -1.0):
            A.extend(sign * hw[:, var])
            b.extend(hold.tol_mm + sign * (hold.s_mm - const))
    # [x, t]: minimise sum t, t >= x - x0, t >= x0 - x
    A = np.array(A)
    I = np.eye(nv)
    A_ub = np.block([[A, np.zeros((len(A), nv))], [I, -I], [-I, -I]])
    x0 = s0[var]
    b_ub = np.concatenate([np.array(b), x0, -x0])
    c = np.concatenate([np.zeros(nv), np.where(movable[var], 1.0, outside_weight)])
    res = linprog(c, A_ub=A_ub, b_ub=b_ub, bounds=[(None, None)] * (2 * nv), method="highs")
    if res.status != 0 and len(box.violators) == 0:
        raise RevisionError(
            f"dwell: no revision of the {nv} non-dwell slider points holds the table's slider within "
            f"{hold.tol_counts:g} count of the dwell between the grid points (linprog: {res.message})", [])
    if res.status != 0:
        pts = [int(i) + 1 for i in box.violators]
        detail = ", ".join(
            f"{i + 1} ({angles_deg[i]:.2f} deg: a = {box.accel[i]:.0f} rad/s^2, j = {box.jerk[i]:.0f} rad/s^3)"
            for i in box.violators[:8])
        raise RevisionError(
            f"criterion box: no revision of the {nv} non-dwell slider points brings every point inside "
            f"the box (a_max = {a_max:g} rad/s^2, j_max = {j_max:g} rad/s^3; linprog: {res.message}): {detail}",
            pts)
    out = s0.copy()
    out[var] = res.x[:nv]
    moved = [int(i) for i in var if abs(out[i] - s0[i]) > 1e-9]
    revs = [Revision(i + 1, i, float(angles_deg[i]), float(s0[i]), float(out[i]),
                     (float(out[(i - 1) % n]), float(out[(i + 1) % n])), True, 1) for i in moved]
    return out, revs, 1
