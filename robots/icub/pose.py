"""Arm poses a user types (``"right=-40,60,20,70,0 left=..."``), and the projection of any pose onto
the joint limits the robot must keep.

The limits of an arm's joints 0-4 (shoulder pitch, roll, yaw, elbow, wrist prosup) are iCub_SIM's
joint ranges together with iKin's coupled shoulder limits (``constants.COUPLED_NAMES``). All of
them are linear inequalities, so the legal poses form a convex polytope and every pose has one
nearest legal pose, ``project_to_limits``. Both robot backends (``robots.icub.sim``,
``robots.icub.yarp``) send only such poses.
"""

from __future__ import annotations

import numpy as np

from oneshot.errors import InputError
from robots.icub import constants as C

N = C.N_POSE_PER_ARM


def _range(j: int) -> str:
    lo, hi = C.LIMITS_DEG[j]
    return f"[{lo:g}, {hi:g}] deg"


def check_arm(side: str, q_deg) -> None:
    """Raise InputError naming the first joint of ``side`` outside iCub_SIM's limits."""
    for j, v in enumerate(q_deg):
        lo, hi = C.LIMITS_DEG[j]
        if not np.isfinite(v) or not lo <= v <= hi:
            raise InputError(f"{side}_{C.ARM_JOINTS[j]} = {v:g} is outside its range {_range(j)}")


def parse_pose(spec: str) -> dict[str, np.ndarray]:
    """Parse a pose spec into 7 joint angles [deg] per arm, unspecified joints at the rest pose.

    Accepted items, separated by spaces or semicolons:
      ``right=v0,v1,...`` 1 to 7 values for joints 0.. of that arm (the paper's pose gives 5);
      ``left_elbow=70`` one joint by name (names as in ``constants.ARM_JOINTS``).
    Each joint may be given once: ``left_elbow=90 left_elbow=30``, or ``right=...`` followed by a
    joint it already set, is an error naming the joint (the last value never silently wins).

    Raises:
      InputError: unknown arm or joint, a joint given twice, a wrong number of values, a value that
        is not a number, or a value outside the joint's iCub_SIM range (naming the joint and its range).
    """
    arms = {side: C.REST_DEG.copy() for side in C.SIDES}
    given: dict[tuple[str, int], str] = {}
    items = [t for t in spec.replace(";", " ").split() if t]
    if not items:
        raise InputError("empty pose: expected e.g. 'right=-40,60,20,70,0 left=-40,60,20,70,0'")

    def assign(side: str, j: int, value: float, item: str) -> None:
        if (side, j) in given:
            raise InputError(f"pose: {side}_{C.ARM_JOINTS[j]} is given twice ({given[side, j]!r} and {item!r}); "
                             "expected each joint once")
        given[side, j] = item
        arms[side][j] = value

    for item in items:
        name, sep, rhs = item.partition("=")
        if not sep or not rhs:
            raise InputError(f"pose item {item!r}: expected NAME=VALUES")
        try:
            values = [float(v) for v in rhs.split(",")]
        except ValueError:
            raise InputError(f"pose item {item!r}: values must be numbers in degrees") from None
        if name in C.SIDES:
            if not 1 <= len(values) <= C.N_ARM:
                raise InputError(
                    f"{name}: got {len(values)} values, expected 1 to 7 ({', '.join(C.ARM_JOINTS)})"
                )
            for j, v in enumerate(values):
                assign(name, j, v, item)
            continue
        side, _, joint = name.partition("_")
        if side not in C.SIDES:
            raise InputError(f"unknown arm or joint {name!r}: use 'right', 'left' or e.g. 'right_elbow'")
        if joint not in C.ARM_JOINTS:
            raise InputError(f"unknown joint {name!r}: joints are {', '.join(C.ARM_JOINTS)}")
        if len(values) != 1:
            raise InputError(f"{name}: expected one value, got {len(values)}")
        assign(side, C.ARM_JOINTS.index(joint), values[0], item)
    for side in C.SIDES:
        check_arm(side, arms[side])
    return arms


# -- the legal poses of joints 0-4 as a polytope A q <= b --------------------------------------------


def _polytope(ranges_deg: np.ndarray = C.LIMITS_DEG) -> tuple[np.ndarray, np.ndarray]:
    """(A (k, 5), b (k,)) with unit-norm rows: joints 0-4 are legal iff ``A q <= b``.

    The rows are iKin's coupled shoulder limits (each finite side of ``constants``' rows) and the
    ranges of joints 0-4 (``ranges_deg[:5]``; iCub_SIM's by default).
    """
    rows, lower, upper = C._COUPLED_ROWS, C._COUPLED_LOWER, C._COUPLED_UPPER
    a, b = [], []
    for r, lo, hi in zip(rows, lower, upper):
        if np.isfinite(hi):
            a.append(r), b.append(hi)
        if np.isfinite(lo):
            a.append(-r), b.append(-lo)
    for j in range(N):
        e = np.zeros(N)
        e[j] = 1.0
        a.append(e), b.append(ranges_deg[j, 1])
        a.append(-e), b.append(-ranges_deg[j, 0])
    a, b = np.array(a), np.array(b)
    norm = np.linalg.norm(a, axis=1)
    return a / norm[:, None], b / norm


_A, _B = _polytope()
_CENTRE = C.IK_SEED_DEG[:N].copy()
"""A pose well inside every limit (the IK seed: margins >= 26 deg), the fall-back anchor below."""
assert np.all(_A @ _CENTRE < _B - 1.0), "the IK seed must lie strictly inside the arm's limits"


def _nnls(e: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Lawson and Hanson's active-set method: u >= 0 minimising ||e u - f|| (small problems)."""
    m = e.shape[1]
    passive = np.zeros(m, bool)
    u = np.zeros(m)
    w = e.T @ f
    tol = 1e-10 * max(1.0, float(np.abs(e).max()))
    for _ in range(3 * m):
        if passive.all() or w[~passive].max() <= tol:
            break
        passive[np.argmax(np.where(passive, -np.inf, w))] = True
        for _ in range(3 * m):
            z = np.zeros(m)
            z[passive] = np.linalg.lstsq(e[:, passive], f, rcond=None)[0]
            if np.all(z[passive] > tol):
                break
            neg = passive & (z <= tol)
            alpha = np.min(u[neg] / np.maximum(u[neg] - z[neg], 1e-300))
            u = u + alpha * (z - u)
            passive &= u > tol
            u[~passive] = 0.0
        u = z if np.all(z >= 0) else np.maximum(u, 0.0)
        w = e.T @ (f - e @ u)
    return u


def _limits_polytope(ranges_deg) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, b, ranges (7, 2)) for joint ranges narrower than (or equal to) iCub_SIM's, e.g. a real
    robot's; ``None``: iCub_SIM's own (built once)."""
    if ranges_deg is None:
        return _A, _B, C.LIMITS_DEG
    r = np.asarray(ranges_deg, np.float64)
    if r.ndim != 2 or r.shape[1] != 2 or not N <= r.shape[0] or not np.all(np.isfinite(r[:C.N_ARM])):
        raise InputError(f"joint ranges: expected (k >= 5, 2) finite [min, max] degrees, got shape {r.shape}")
    r = np.concatenate([r[:C.N_ARM], C.LIMITS_DEG[r.shape[0]:]]) if r.shape[0] < C.N_ARM else r[:C.N_ARM]
    a, b = _polytope(r)
    if not np.all(a @ _CENTRE < b - 1.0):
        raise InputError(f"joint ranges {np.round(r[:N], 3).tolist()}: must hold the pose "
                         f"{_CENTRE.tolist()} deg well inside (they are too narrow or not [min, max])")
    return a, b, r


def project_to_limits(q_deg, ranges_deg=None) -> np.ndarray:
    """The legal arm pose nearest to ``q_deg`` (Euclidean, in degrees).

    Joints 0-4 are projected onto the polytope of the joint ranges and iKin's coupled shoulder
    limits (exactly: a least-distance program solved as a non-negative least-squares problem); joints
    5 and 6, when given, are clipped to their ranges. A legal pose comes back unchanged.

    Args:
      q_deg: (k,) with 5 <= k <= 7, one arm's joints 0.. [deg], finite.
      ranges_deg: (>= 5, 2) [min, max] of joints 0.. [deg]: iCub_SIM's (``constants.LIMITS_DEG``)
        when None; a real robot's (``robots.icub.yarp.ICUB_ARM_LIMITS_DEG``, or what it reports)
        otherwise. They must hold the IK seed well inside.

    Returns:
      (k,) a pose within the ranges and, with iCub_SIM's, one for which ``constants.within_limits``
      holds.

    Raises:
      InputError: not 5 to 7 finite numbers, or ranges not of that form.
    """
    q = np.asarray(q_deg, np.float64).reshape(-1)
    if not N <= q.size <= C.N_ARM or not np.all(np.isfinite(q)):
        raise InputError(f"arm pose: expected 5 to 7 finite joint angles [deg], got {q.tolist()}")
    a_rows, b_rows, ranges = _limits_polytope(ranges_deg)
    out = q.copy()
    if q.size > N:
        out[N:] = np.clip(q[N:], ranges[N:q.size, 0], ranges[N:q.size, 1])
    x0 = q[:N]
    h = a_rows @ x0 - b_rows  # > 0 where x0 breaks a limit
    if np.all(h <= 0):
        return out
    # min ||y|| s.t. -A y >= h  (y = x - x0): with E = [-A^T; h^T] and f = (0, ..., 0, 1), the NNLS
    # residual r = E u - f gives y = -r[:N] / r[N].
    e = np.vstack([-a_rows.T, h[None, :]])
    f = np.zeros(N + 1)
    f[N] = 1.0
    r = e @ _nnls(e, f) - f
    x = x0 - r[:N] / r[N] if r[N] < -1e-12 else _CENTRE.copy()
    # Round-off can leave x a hair outside: pull it toward the centre just enough (exact for
    # linear limits, and a no-op when x is inside).
    over = a_rows @ x - b_rows
    if np.any(over > 0):
        ac = a_rows @ _CENTRE
        lam = np.min(np.where(over > 0, (b_rows - ac) / np.maximum(a_rows @ x - ac, 1e-300), 1.0))
        x = _CENTRE + lam * (1.0 - 1e-12) * (x - _CENTRE)
    out[:N] = x
    return out
