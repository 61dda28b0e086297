"""Speed and acceleration limits on every servo set-point (pure: no I/O, no clock).

The arm writer streams one servoL set-point per controller cycle (``dt`` = 2 ms at 500 Hz).
Targets arrive far less often (a tracking frame every 8-17 ms) and may jump: a re-anchor, a
hand re-acquired after a dropout, a calibration change. `SetpointLimiter` turns that target
stream into a set-point stream that moves toward the newest target as fast as the limits
allow and never faster:

* every set-point is within ``max_linear_speed * dt`` of the previous one (and its rotation
  within ``max_angular_speed * dt``);
* the implied velocity ``(x[k] - x[k-1]) / dt`` changes by at most ``max_linear_accel * dt``
  per set-point (angular likewise), so the implied acceleration never exceeds the limit;
* it brakes in time: the speed toward the target is capped by the discrete braking curve
  (`braking_speed`), so a static target is reached exactly and without overshoot.

The time step is the nominal servo period, never the wall-clock time since the last call: the
controller consumes one set-point per cycle, so a late cycle (a stall on the host) must not
produce a larger step. State is carried across every kind of gap (a frozen target, no new
targets for seconds); only :meth:`SetpointLimiter.seed` restarts it, at rest, from a pose the
arm is known to be at (after a stop, a reconnect or a recovery).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from teleop.frames import Pose, Vec3
from teleop.rotations import Mat, mat_to_rv, mul, mul_t, nearest_equivalent, rv_to_mat

_ZERO: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class SetpointLimits:
    """TCP limits per set-point, base frame: m/s, m/s^2, rad/s, rad/s^2; ``dt`` in s."""

    max_linear_speed: float = 0.25
    max_linear_accel: float = 8.0
    max_angular_speed: float = 1.0
    max_angular_accel: float = 10.0
    dt: float = 0.002

    def __post_init__(self) -> None:
        for name in (
            "max_linear_speed",
            "max_linear_accel",
            "max_angular_speed",
            "max_angular_accel",
            "dt",
        ):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
                raise ValueError(f"SetpointLimits.{name} must be finite and > 0, got {value!r}")
            object.__setattr__(self, name, float(value))


def braking_speed(distance: float, accel: float, dt: float) -> float:
    """The highest speed for this step from which the arm can still stop exactly
    ``distance`` further on, slowing by at most ``accel * dt`` per step.

    Starting at ``v = (m + f) * accel * dt`` (``m`` whole, ``0 <= f < 1``) and braking as
    hard as allowed covers ``accel * dt**2 * (m + 1) * (m / 2 + f)`` including this step;
    solving that for ``m`` and ``f`` gives the speed. Each step on this curve leaves the arm on
    it one ``accel * dt`` slower, and the last one lands on the target, so a static target
    is reached without overshoot (the continuous ``sqrt(2 a d)`` brakes a little too late
    when stepped).
    """
    unit = accel * dt * dt
    steps = distance / unit
    m = math.floor((math.sqrt(1.0 + 8.0 * steps) - 1.0) * 0.5)
    f = min(max(steps / (m + 1) - 0.5 * m, 0.0), 1.0)
    return (m + f) * accel * dt


def limit_velocity(
    error: Vec3, v_prev: Vec3, dt: float, v_max: float, a_max: float
) -> tuple[float, float, float]:
    """The next velocity that steers ``error`` (target - current) toward zero within limits.

    Desired: toward the target at ``min(v_max, distance / dt, braking_speed(distance))``. The
    change from ``v_prev`` is capped at ``a_max * dt`` and the result's norm at ``v_max``
    (radial scaling onto the ball is its nearest-point projection, so it never undoes the
    acceleration cap when ``|v_prev| <= v_max``).
    """
    ex, ey, ez = error
    dist = math.sqrt(ex * ex + ey * ey + ez * ez)
    if dist > 0.0:
        k = min(v_max, dist / dt, braking_speed(dist, a_max, dt)) / dist
        dx, dy, dz = ex * k - v_prev[0], ey * k - v_prev[1], ez * k - v_prev[2]
    else:
        dx, dy, dz = -v_prev[0], -v_prev[1], -v_prev[2]
    dv = math.sqrt(dx * dx + dy * dy + dz * dz)
    max_dv = a_max * dt
    if dv > max_dv:
        f = max_dv / dv
        dx, dy, dz = dx * f, dy * f, dz * f
    vx, vy, vz = v_prev[0] + dx, v_prev[1] + dy, v_prev[2] + dz
    vn = math.sqrt(vx * vx + vy * vy + vz * vz)
    if vn > v_max:
        f = v_max / vn
        vx, vy, vz = vx * f, vy * f, vz * f
    return (vx, vy, vz)


class SetpointLimiter:
    """One arm's set-point stream under `SetpointLimits` (see the module docstring).

    ``seed(pose)`` starts it at rest at ``pose``; each ``step(target)`` returns the next
    set-point, one ``limits.dt`` after the previous one. Not thread-safe: one owner (the arm
    writer's thread).
    """

    def __init__(self, limits: SetpointLimits) -> None:
        self.limits = limits
        self._seeded = False
        self._x: Vec3 = _ZERO
        self._v: Vec3 = _ZERO
        self._r: Mat = rv_to_mat(_ZERO)
        self._w: Vec3 = _ZERO
        self._rv: Vec3 = _ZERO
        self._target_rv: Vec3 | None = None
        self._target_r: Mat = self._r
        self._pose: Pose = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self._last_target: Pose | None = None
        self._at_rest_on_target = False

    @property
    def seeded(self) -> bool:
        """True between :meth:`seed` and :meth:`unseed`."""
        return self._seeded

    @property
    def pose(self) -> Pose:
        """The last set-point (the seed pose before the first step)."""
        return self._pose

    @property
    def linear_velocity(self) -> Vec3:
        """The implied velocity of the last step, m/s."""
        return self._v

    @property
    def angular_velocity(self) -> Vec3:
        """The implied angular velocity of the last step, base frame, rad/s."""
        return self._w

    def seed(self, pose: Pose) -> None:
        """Start at rest at ``pose`` (where the arm is). Raises ValueError unless it is 6
        finite numbers."""
        if len(pose) != 6 or not all(math.isfinite(v) for v in pose):
            raise ValueError(f"seed needs a finite 6-vector pose, got {pose!r}")
        x, y, z, rx, ry, rz = (float(v) for v in pose)
        self._x = (x, y, z)
        self._v = self._w = _ZERO
        self._rv = (rx, ry, rz)
        self._r = rv_to_mat(self._rv)
        self._target_rv = None
        self._pose = (x, y, z, rx, ry, rz)
        self._at_rest_on_target = False
        self._last_target = None
        self._seeded = True

    def unseed(self) -> None:
        """Forget the state: the arm was stopped or its link restarted."""
        self._seeded = False

    def step(self, target: Pose) -> Pose:
        """The next set-point toward ``target`` ``(x, y, z, rx, ry, rz)``. Raises RuntimeError
        before :meth:`seed` and ValueError for a non-finite target (state unchanged)."""
        if not self._seeded:
            raise RuntimeError("SetpointLimiter.step before seed")
        if self._at_rest_on_target and target == self._last_target:
            return self._pose  # holding still: nothing to compute
        tx, ty, tz, trx, try_, trz = target
        if not all(math.isfinite(v) for v in target):
            raise ValueError(f"servo target must be finite, got {target!r}")
        lim = self.limits
        dt = lim.dt
        target_rv = (trx, try_, trz)
        if target_rv != self._target_rv:
            self._target_rv = target_rv
            self._target_r = rv_to_mat(target_rv)

        x = self._x
        v = limit_velocity(
            (tx - x[0], ty - x[1], tz - x[2]),
            self._v,
            dt,
            lim.max_linear_speed,
            lim.max_linear_accel,
        )
        self._v = v
        x = (x[0] + v[0] * dt, x[1] + v[1] * dt, x[2] + v[2] * dt)
        # Land exactly: within rounding of the target means on it.
        if (
            abs(x[0] - tx) < 1e-12
            and abs(x[1] - ty) < 1e-12
            and abs(x[2] - tz) < 1e-12
            and v[0] * v[0] + v[1] * v[1] + v[2] * v[2] < (lim.max_linear_accel * dt) ** 2
        ):
            x = (tx, ty, tz)
        self._x = x

        if self._r is self._target_r and self._w == _ZERO:
            rv = self._rv  # on the target orientation and at rest: nothing to turn
        else:
            rot_err = mat_to_rv(mul_t(self._target_r, self._r))
            w = limit_velocity(
                rot_err, self._w, dt, lim.max_angular_speed, lim.max_angular_accel
            )
            self._w = w
            remaining = rot_err[0] - w[0] * dt, rot_err[1] - w[1] * dt, rot_err[2] - w[2] * dt
            if max(abs(remaining[0]), abs(remaining[1]), abs(remaining[2])) < 1e-12:
                self._r = self._target_r  # landed (the identity test above relies on it)
                rv = nearest_equivalent(target_rv, self._rv)
            else:
                self._r = mul(rv_to_mat((w[0] * dt, w[1] * dt, w[2] * dt)), self._r)
                rv = nearest_equivalent(mat_to_rv(self._r), self._rv)
        self._rv = rv
        pose: Pose = (x[0], x[1], x[2], rv[0], rv[1], rv[2])
        self._pose = pose
        self._last_target = target
        self._at_rest_on_target = (
            x == (tx, ty, tz) and self._r is self._target_r and v == _ZERO and self._w == _ZERO
        )
        return pose
