"""UR3e kinematics: forward, inverse (damped least squares), rotation vectors, limits.

Conventions (as ur_rtde and the UR controller use them):

* Joint vectors ``q`` are six angles in radians, base to wrist 3.
* Poses are ``(x, y, z, rx, ry, rz)``: the tool flange (TCP with a zero tool offset) in the
  robot base frame, metres, and a rotation vector (axis times angle, rad).
* The model is UR's published standard Denavit-Hartenberg table for the UR3e
  (``T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``).

Public names (stable; ``teleop.mapping`` and the controller simulator import them):
``DH_A``, ``DH_D``, ``DH_ALPHA``, ``JOINT_LOWER``, ``JOINT_UPPER``, ``JOINT_SPEED_LIMITS``,
``HOME_Q``, ``HOME_POSE``, ``REACH``, ``forward``, ``forward_matrix``, ``jacobian``,
``forward_and_jacobian``,
``inverse``, ``reachable``, ``within_joint_limits``, ``rotvec_to_matrix``,
``matrix_to_rotvec``, ``pose_to_matrix``, ``matrix_to_pose``, ``pose_error``.

Home: ``HOME_Q = (-2.1814, -1.6427, 1.8923, -1.8204, -1.5708, -0.6106)`` rad puts the flange
at (0.050, 0.300, 0.250) m with the tool z axis pointing straight down (rotation vector
(pi, 0, 0): tool x along base x, tool y along -y), in front of the robot (+y), inside the
paper's workspace box (x in [-0.4, 0.4], y in [0.1, 0.7], z in [0, 0.5] m) and well inside
the UR3e's 0.5 m reach (elbow up, wrist 2 at -90 deg). The base angle is not -90 deg because
the wrist is offset sideways by d4 = 0.131 m.

Pure module: numpy and math only, no I/O, no clock.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from teleop.frames import Pose

FloatArray = npt.NDArray[np.float64]
Joints = tuple[float, float, float, float, float, float]

# UR3e standard DH parameters (m, rad).
DH_D: Joints = (0.15185, 0.0, 0.0, 0.13105, 0.08535, 0.0921)
DH_A: Joints = (0.0, -0.24355, -0.2132, 0.0, 0.0, 0.0)
DH_ALPHA: Joints = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)

# Joint position limits (rad). The UR3e allows +-360 deg on every joint; the elbow cannot
# physically pass +-180 deg (the links collide), so it is limited to +-pi here.
JOINT_LOWER: Joints = (
    -2 * math.pi,
    -2 * math.pi,
    -math.pi,
    -2 * math.pi,
    -2 * math.pi,
    -2 * math.pi,
)
JOINT_UPPER: Joints = (2 * math.pi, 2 * math.pi, math.pi, 2 * math.pi, 2 * math.pi, 2 * math.pi)
# Joint speed limits (rad/s): 180 deg/s base, shoulder, elbow; 360 deg/s wrists (UR3e data sheet).
JOINT_SPEED_LIMITS: Joints = (math.pi, math.pi, math.pi, 2 * math.pi, 2 * math.pi, 2 * math.pi)
# Nominal reach of the UR3e (m), flange centre from the shoulder axis.
REACH = 0.5

HOME_Q: Joints = (-2.1814, -1.6427, 1.8923, -1.8204, -1.5708, -0.6106)

_LOWER = np.array(JOINT_LOWER)
_UPPER = np.array(JOINT_UPPER)
_CA = [math.cos(a) for a in DH_ALPHA]
_SA = [math.sin(a) for a in DH_ALPHA]


def _as_joints(q: Sequence[float] | FloatArray, what: str = "q") -> FloatArray:
    arr = np.asarray(q, dtype=np.float64).reshape(-1)
    if arr.shape != (6,):
        raise ValueError(f"{what} must have 6 elements, got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be finite, got {arr.tolist()}")
    return arr


def _as_pose(pose: Sequence[float] | FloatArray) -> FloatArray:
    arr = np.asarray(pose, dtype=np.float64).reshape(-1)
    if arr.shape != (6,):
        raise ValueError(f"pose must have 6 elements (x, y, z, rx, ry, rz), got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"pose must be finite, got {arr.tolist()}")
    return arr


def rotvec_to_matrix(rotvec: Sequence[float] | FloatArray) -> FloatArray:
    """Rotation vector (3,), axis times angle in rad -> rotation matrix (3, 3) (Rodrigues)."""
    v = np.asarray(rotvec, dtype=np.float64).reshape(3)
    angle = math.sqrt(float(v @ v))
    if angle < 1e-12:
        # First order: R = I + [v]x, exact enough below 1e-12 rad.
        return np.array(
            [[1.0, -v[2], v[1]], [v[2], 1.0, -v[0]], [-v[1], v[0], 1.0]], dtype=np.float64
        )
    k = v / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    s = math.sin(angle)
    c = math.cos(angle)
    result: FloatArray = np.eye(3) + s * kx + (1.0 - c) * (kx @ kx)
    return result


def matrix_to_rotvec(matrix: Sequence[Sequence[float]] | FloatArray) -> FloatArray:
    """Rotation matrix (3, 3) -> rotation vector (3,) with angle in [0, pi].

    Goes through a unit quaternion (Shepperd's method), so it is well conditioned near
    0 and near pi. At exactly pi the two opposite vectors are the same rotation; either may
    be returned.
    """
    m = np.asarray(matrix, dtype=np.float64).reshape(3, 3)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w = 0.25 * s
        x = (m[2, 1] - m[1, 2]) / s
        y = (m[0, 2] - m[2, 0]) / s
        z = (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        w = (m[2, 1] - m[1, 2]) / s
        x = 0.25 * s
        y = (m[0, 1] + m[1, 0]) / s
        z = (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        w = (m[0, 2] - m[2, 0]) / s
        x = (m[0, 1] + m[1, 0]) / s
        y = 0.25 * s
        z = (m[1, 2] + m[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        w = (m[1, 0] - m[0, 1]) / s
        x = (m[0, 2] + m[2, 0]) / s
        y = (m[1, 2] + m[2, 1]) / s
        z = 0.25 * s
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    vnorm = math.sqrt(x * x + y * y + z * z)
    if vnorm < 1e-15:
        return np.zeros(3)
    angle = 2.0 * math.atan2(vnorm, w)
    return np.array([x, y, z]) * (angle / vnorm)


def pose_to_matrix(pose: Sequence[float] | FloatArray) -> FloatArray:
    """Pose (x, y, z, rx, ry, rz) -> homogeneous transform (4, 4)."""
    p = _as_pose(pose)
    t = np.eye(4)
    t[:3, :3] = rotvec_to_matrix(p[3:])
    t[:3, 3] = p[:3]
    return t


def matrix_to_pose(matrix: FloatArray) -> Pose:
    """Homogeneous transform (4, 4) -> pose (x, y, z, rx, ry, rz)."""
    rv = matrix_to_rotvec(matrix[:3, :3])
    return (
        float(matrix[0, 3]),
        float(matrix[1, 3]),
        float(matrix[2, 3]),
        float(rv[0]),
        float(rv[1]),
        float(rv[2]),
    )


def _frames(q: FloatArray) -> list[FloatArray]:
    """Base-to-joint-i transforms T_0..T_6 (T_0 = identity), each (4, 4).

    Multiplied out in plain floats (one numpy array built at the end): several times faster
    than six small numpy products, which matters at 500 Hz in the controller simulator.
    """
    # Running transform as rows r0, r1, r2 of a 3x4 matrix.
    r00, r01, r02, r03 = 1.0, 0.0, 0.0, 0.0
    r10, r11, r12, r13 = 0.0, 1.0, 0.0, 0.0
    r20, r21, r22, r23 = 0.0, 0.0, 1.0, 0.0
    out = [
        [r00, r01, r02, r03, r10, r11, r12, r13, r20, r21, r22, r23],
    ]
    for i in range(6):
        ct = math.cos(q[i])
        st = math.sin(q[i])
        ca = _CA[i]
        sa = _SA[i]
        a = DH_A[i]
        d = DH_D[i]
        # Step matrix rows: [ct, -st*ca, st*sa, a*ct], [st, ct*ca, -ct*sa, a*st], [0, sa, ca, d]
        s01 = -st * ca
        s02 = st * sa
        s03 = a * ct
        s11 = ct * ca
        s12 = -ct * sa
        s13 = a * st
        n00 = r00 * ct + r01 * st
        n01 = r00 * s01 + r01 * s11 + r02 * sa
        n02 = r00 * s02 + r01 * s12 + r02 * ca
        n03 = r00 * s03 + r01 * s13 + r02 * d + r03
        n10 = r10 * ct + r11 * st
        n11 = r10 * s01 + r11 * s11 + r12 * sa
        n12 = r10 * s02 + r11 * s12 + r12 * ca
        n13 = r10 * s03 + r11 * s13 + r12 * d + r13
        n20 = r20 * ct + r21 * st
        n21 = r20 * s01 + r21 * s11 + r22 * sa
        n22 = r20 * s02 + r21 * s12 + r22 * ca
        n23 = r20 * s03 + r21 * s13 + r22 * d + r23
        r00, r01, r02, r03 = n00, n01, n02, n03
        r10, r11, r12, r13 = n10, n11, n12, n13
        r20, r21, r22, r23 = n20, n21, n22, n23
        out.append([r00, r01, r02, r03, r10, r11, r12, r13, r20, r21, r22, r23])
    stacked = np.zeros((7, 4, 4))
    stacked[:, :3, :] = np.array(out).reshape(7, 3, 4)
    stacked[:, 3, 3] = 1.0
    return list(stacked)


def forward_matrix(q: Sequence[float] | FloatArray) -> FloatArray:
    """Joint angles (6,) rad -> flange transform in the base frame (4, 4)."""
    return _frames(_as_joints(q))[-1]


def forward(q: Sequence[float] | FloatArray) -> Pose:
    """Joint angles (6,) rad -> flange pose (x, y, z, rx, ry, rz) in the base frame."""
    return matrix_to_pose(forward_matrix(q))


def _jacobian_from_frames(frames: list[FloatArray]) -> FloatArray:
    stacked = np.stack(frames[:6])
    z = stacked[:, :3, 2]
    r = frames[-1][:3, 3] - stacked[:, :3, 3]
    jac = np.empty((6, 6))
    jac[0] = z[:, 1] * r[:, 2] - z[:, 2] * r[:, 1]
    jac[1] = z[:, 2] * r[:, 0] - z[:, 0] * r[:, 2]
    jac[2] = z[:, 0] * r[:, 1] - z[:, 1] * r[:, 0]
    jac[3:] = z.T
    return jac


def jacobian(q: Sequence[float] | FloatArray) -> FloatArray:
    """Geometric Jacobian (6, 6): joint rates -> (linear m/s, angular rad/s) in the base frame."""
    return _jacobian_from_frames(_frames(_as_joints(q)))


def forward_and_jacobian(q: Sequence[float] | FloatArray) -> tuple[FloatArray, FloatArray]:
    """Flange transform (4, 4) and geometric Jacobian (6, 6) at ``q``, sharing one FK pass."""
    frames = _frames(_as_joints(q))
    return frames[-1], _jacobian_from_frames(frames)


def pose_error(target: FloatArray, current: FloatArray) -> FloatArray:
    """Twist-like error (6,) from transform ``current`` to ``target`` (both (4, 4)), base frame.

    Linear part in m, angular part the rotation vector of ``R_target R_current^T`` in rad.
    """
    err = np.empty(6)
    err[:3] = target[:3, 3] - current[:3, 3]
    err[3:] = matrix_to_rotvec(target[:3, :3] @ current[:3, :3].T)
    return err


def within_joint_limits(q: Sequence[float] | FloatArray) -> bool:
    """True when every joint angle is inside ``JOINT_LOWER``..``JOINT_UPPER``."""
    arr = _as_joints(q)
    return bool(np.all(arr >= _LOWER) and np.all(arr <= _UPPER))


def _wrap_into_limits(q: FloatArray, seed: FloatArray) -> FloatArray | None:
    """Shift joints by multiples of 2 pi (same physical pose) to lie within limits, near seed."""
    out = q.copy()
    for i in range(6):
        value = out[i]
        # Closest equivalent to the seed first, then pull inside the limits.
        value = seed[i] + math.remainder(value - seed[i], 2 * math.pi)
        while value > _UPPER[i]:
            value -= 2 * math.pi
        while value < _LOWER[i]:
            value += 2 * math.pi
        if value > _UPPER[i] + 1e-12:
            return None
        out[i] = value
    return out


def inverse(
    pose: Sequence[float] | FloatArray,
    q_seed: Sequence[float] | FloatArray,
    *,
    position_tolerance: float = 1e-5,
    orientation_tolerance: float = 1e-4,
    max_iterations: int = 100,
) -> Joints | None:
    """Joint angles reaching ``pose``, found by damped least squares from ``q_seed``.

    The solution is the one the iteration reaches from the seed (so the branch near the seed:
    seed it with the current joints for continuous motion). Returns None when the pose is not
    reached within ``position_tolerance`` (m) and ``orientation_tolerance`` (rad) after
    ``max_iterations``, or only outside the joint limits. Raises ValueError on malformed input.
    """
    target = pose_to_matrix(pose)
    seed = _as_joints(q_seed, "q_seed")
    q = seed.copy()
    damping = 1e-3
    frames = _frames(q)
    err = pose_error(target, frames[-1])
    err_norm = float(np.linalg.norm(err[:3]) + 0.2 * np.linalg.norm(err[3:]))
    for _ in range(max_iterations):
        if (
            float(np.linalg.norm(err[:3])) <= position_tolerance
            and float(np.linalg.norm(err[3:])) <= orientation_tolerance
        ):
            return _finish(q, seed)
        jac = _jacobian_from_frames(frames)
        jjt = jac @ jac.T
        step = jac.T @ np.linalg.solve(jjt + (damping**2) * np.eye(6), err)
        biggest = float(np.max(np.abs(step)))
        if biggest > 0.4:
            step *= 0.4 / biggest
        candidate = q + step
        cand_frames = _frames(candidate)
        cand_err = pose_error(target, cand_frames[-1])
        cand_norm = float(np.linalg.norm(cand_err[:3]) + 0.2 * np.linalg.norm(cand_err[3:]))
        if cand_norm < err_norm:
            q, frames, err, err_norm = candidate, cand_frames, cand_err, cand_norm
            damping = max(damping * 0.5, 1e-6)
        else:
            damping = min(damping * 4.0, 1.0)
            if damping >= 1.0 and cand_norm >= err_norm:
                # Stuck: no descent even with heavy damping.
                break
    if (
        float(np.linalg.norm(err[:3])) <= position_tolerance
        and float(np.linalg.norm(err[3:])) <= orientation_tolerance
    ):
        return _finish(q, seed)
    return None


def _finish(q: FloatArray, seed: FloatArray) -> Joints | None:
    wrapped = _wrap_into_limits(q, seed)
    if wrapped is None:
        return None
    return (
        float(wrapped[0]),
        float(wrapped[1]),
        float(wrapped[2]),
        float(wrapped[3]),
        float(wrapped[4]),
        float(wrapped[5]),
    )


def reachable(pose: Sequence[float] | FloatArray, q_seed: Sequence[float] | FloatArray) -> bool:
    """True when ``inverse(pose, q_seed)`` finds joints within limits."""
    return inverse(pose, q_seed) is not None


HOME_POSE: Pose = forward(HOME_Q)
