"""UR3e kinematics: forward/inverse round trips, rotation vectors, limits and home."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from teleop import kinematics as kin


def _rotation_angle_between(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(kin.matrix_to_rotvec(a @ b.T)))


def test_zero_configuration_matches_dh_table() -> None:
    """At q = 0 the flange sits where the DH table puts it (arm stretched along -x)."""
    x, y, z, *_ = kin.forward((0.0,) * 6)
    assert x == pytest.approx(kin.DH_A[1] + kin.DH_A[2], abs=1e-12)
    assert y == pytest.approx(-(kin.DH_D[3] + kin.DH_D[5]), abs=1e-12)
    assert z == pytest.approx(kin.DH_D[0] - kin.DH_D[4], abs=1e-12)


def test_home_pose_is_in_front_pointing_down() -> None:
    """HOME_Q puts the TCP near (0.05, 0.30, 0.25) m with the tool z axis straight down."""
    pose = kin.HOME_POSE
    assert pose[:3] == pytest.approx((0.05, 0.30, 0.25), abs=1e-3)
    tool_z = kin.rotvec_to_matrix(pose[3:])[:, 2]
    assert tool_z == pytest.approx([0.0, 0.0, -1.0], abs=1e-4)
    assert kin.within_joint_limits(kin.HOME_Q)
    assert math.dist(pose[:3], (0.0, 0.0, kin.DH_D[0])) < kin.REACH


def test_fk_ik_round_trip_seeded_random() -> None:
    """IK seeded near a random configuration recovers a q whose FK equals the target pose."""
    rng = np.random.default_rng(1234)
    lower = np.array(kin.JOINT_LOWER) / 2
    upper = np.array(kin.JOINT_UPPER) / 2
    solved = 0
    for _ in range(100):
        q = rng.uniform(lower, upper)
        if abs(math.sin(q[4])) < 0.1 or abs(math.sin(q[2])) < 0.1:
            continue  # wrist or elbow singular: many solutions, conditioning poor
        pose = kin.forward(q)
        seed = q + rng.normal(0.0, 0.05, 6)
        result = kin.inverse(pose, seed)
        assert result is not None, f"no IK solution for q={q.tolist()}"
        target = kin.pose_to_matrix(pose)
        reached = kin.forward_matrix(result)
        assert np.linalg.norm(reached[:3, 3] - target[:3, 3]) < 2e-5
        assert _rotation_angle_between(reached[:3, :3], target[:3, :3]) < 2e-4
        solved += 1
    assert solved > 50


def test_ik_stays_on_the_seed_branch() -> None:
    """A small Cartesian step from home is solved by a q close to HOME_Q."""
    pose = list(kin.HOME_POSE)
    pose[0] += 0.01
    result = kin.inverse(pose, kin.HOME_Q)
    assert result is not None
    assert max(abs(a - b) for a, b in zip(result, kin.HOME_Q, strict=True)) < 0.1


def test_unreachable_pose_returns_none() -> None:
    """A pose 1 m from the base is out of the UR3e's reach, so IK returns None."""
    pose = (1.0, 0.0, 0.2, math.pi, 0.0, 0.0)
    assert kin.inverse(pose, kin.HOME_Q) is None
    assert not kin.reachable(pose, kin.HOME_Q)
    assert kin.reachable(kin.HOME_POSE, kin.HOME_Q)


def test_bad_input_raises_naming_the_argument() -> None:
    """Wrong lengths or NaN raise ValueError saying what is wrong."""
    with pytest.raises(ValueError, match="6 elements"):
        kin.forward((0.0, 0.0))
    with pytest.raises(ValueError, match="finite"):
        kin.inverse((0.1, 0.2, math.nan, 0.0, 0.0, 0.0), kin.HOME_Q)
    with pytest.raises(ValueError, match="q_seed"):
        kin.inverse(kin.HOME_POSE, (0.0,) * 5)


def test_jacobian_matches_finite_differences() -> None:
    """The geometric Jacobian's linear part matches numerical differentiation of FK."""
    rng = np.random.default_rng(7)
    q = rng.uniform(-3.0, 3.0, 6)
    jac = kin.jacobian(q)
    eps = 1e-7
    base = kin.forward_matrix(q)[:3, 3]
    for i in range(6):
        dq = q.copy()
        dq[i] += eps
        numeric = (kin.forward_matrix(dq)[:3, 3] - base) / eps
        assert numeric == pytest.approx(jac[:3, i], abs=1e-6)


def test_joint_limits_and_speed_limits() -> None:
    """Joint limits are +-2 pi (elbow +-pi); speed limits 180 deg/s (3 big joints), 360 deg/s."""
    assert kin.JOINT_UPPER[0] == pytest.approx(2 * math.pi)
    assert kin.JOINT_UPPER[2] == pytest.approx(math.pi)
    assert kin.JOINT_SPEED_LIMITS[:3] == pytest.approx((math.pi,) * 3)
    assert kin.JOINT_SPEED_LIMITS[3:] == pytest.approx((2 * math.pi,) * 3)
    assert not kin.within_joint_limits((0.0, 0.0, 3.5, 0.0, 0.0, 0.0))


_angles = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(_angles, _angles, _angles, st.floats(min_value=0.0, max_value=math.pi))
def test_rotvec_round_trip(ax: float, ay: float, az: float, angle: float) -> None:
    """rotvec -> matrix -> rotvec returns the same rotation for angles in [0, pi]."""
    axis = np.array([ax, ay, az])
    if np.linalg.norm(axis) < 1e-3:
        axis = np.array([0.0, 0.0, 1.0])
    rv = axis / np.linalg.norm(axis) * angle
    matrix = kin.rotvec_to_matrix(rv)
    back = kin.matrix_to_rotvec(matrix)
    assert _rotation_angle_between(kin.rotvec_to_matrix(back), matrix) < 1e-9
    if angle < math.pi - 1e-6:
        assert back == pytest.approx(rv, abs=1e-9)


@pytest.mark.parametrize("delta", [0.0, 1e-12, 1e-9, 1e-6, 1e-3])
def test_rotvec_near_pi(delta: float) -> None:
    """Rotations within 1e-12..1e-3 rad of pi come back as angle pi - delta, axis +-preserved."""
    axis = np.array([0.3, -0.5, 0.81])
    axis /= np.linalg.norm(axis)
    rv = axis * (math.pi - delta)
    back = kin.matrix_to_rotvec(kin.rotvec_to_matrix(rv))
    assert np.linalg.norm(back) == pytest.approx(math.pi - delta, abs=1e-8)
    assert abs(float(back @ axis)) == pytest.approx(math.pi - delta, abs=1e-8)


def test_matrix_is_orthonormal() -> None:
    """rotvec_to_matrix gives a proper rotation (R R^T = I, det = +1)."""
    matrix = kin.rotvec_to_matrix((0.4, -2.0, 1.1))
    assert matrix @ matrix.T == pytest.approx(np.eye(3), abs=1e-12)
    assert np.linalg.det(matrix) == pytest.approx(1.0)
