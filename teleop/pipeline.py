"""Build the pure pipeline (`Engine`) from the settings: one place that maps settings to params."""

from __future__ import annotations

import numpy as np

from teleop import kinematics
from teleop.calibration import Similarity
from teleop.engine import Engine
from teleop.frames import ARM_NAMES, ArmName, Pose
from teleop.gestures import GestureClassifier, GestureParams
from teleop.grip import GripDetector
from teleop.mapping import ArmMapping, MappingParams, MotionLimits, Workspace
from teleop.servo_limit import SetpointLimits
from teleop.settings import Settings, WorkspaceSettings
from teleop.tracking import HandAssigner
from teleop.watchdog import Watchdog, WatchdogParams


def workspace_from_settings(ws: WorkspaceSettings) -> Workspace:
    """The mapping's workspace for one arm."""
    return Workspace(
        box_min=np.asarray(ws.box_min, dtype=float),
        box_max=np.asarray(ws.box_max, dtype=float),
        reach_center=np.asarray(ws.reach_center, dtype=float),
        reach_radius=ws.reach_radius,
    )


def mapping_params(settings: Settings, arm: ArmName) -> MappingParams:
    """The mapping parameters of one arm."""
    m = settings.mapping
    filter_params: dict[str, float] = (
        {
            "min_cutoff": m.one_euro.min_cutoff_hz,
            "beta": m.one_euro.beta,
            "d_cutoff": m.one_euro.d_cutoff_hz,
        }
        if m.filter == "one_euro"
        else {"window": m.moving_average_window}
        if m.filter == "moving_average"
        else {}
    )
    return MappingParams(
        mode=m.mode,
        gain=m.gain,
        orientation=m.orientation,
        orientation_limit_rad=m.max_orientation_rad,
        workspace=workspace_from_settings(getattr(m, f"workspace_{arm}")),
        limits=MotionLimits(
            max_linear_speed=m.max_linear_speed,
            max_linear_accel=m.max_linear_accel,
            max_angular_speed=m.max_angular_speed,
            max_angular_accel=m.max_angular_accel,
        ),
        filter_kind=m.filter,
        filter_params=filter_params,
    )


class IKReachability:
    """Joint-space check of a target: closed-form inverse kinematics on the arm's branch.

    Each target is solved with :func:`teleop.kinematics.inverse_near` seeded with the last
    solution (initially ``seed``, home): the solution must be on the same shoulder, elbow and
    wrist branch as that seed, with each joint the equivalent angle nearest the seed's and
    inside the joint limits, because under servoL the controller follows the nearest solution
    continuously and cannot jump branches or unwind a joint by a turn. Every target is solved
    (about 12 us p50, 22 us p99). ``reuse_m`` / ``reuse_rad`` (default 0: off) accept a target
    that close to the last verified one without solving; that shortcut is not exact (with a
    tilted tool, a target a few millimetres beyond reach can sit within 15 mm of a reachable
    one), which is why it is off now that solving is cheap.

    There is no retry from home on failure. The damped-least-squares check had one, for a
    warm start that did not converge; the closed form always finds the seed-branch solution
    when there is one, so a retry from home could only add a solution on home's branch where
    the arm is on another, or one a whole turn of a joint away from where it is. Without it,
    nothing is accepted that needs a branch flip (the old check could accept such a target
    through its retry, or when the iteration wrapped the elbow past +-pi). The closed form is
    also exact at the edge of reach, where the DLS accepted a target up to its 0.1 mm
    tolerance beyond the stretched arm.
    """

    def __init__(
        self,
        seed: kinematics.Joints = kinematics.HOME_Q,
        *,
        reuse_m: float = 0.0,
        reuse_rad: float = 0.0,
    ) -> None:
        self._seed = seed
        self._verified: Pose | None = None
        self._reuse_m2 = reuse_m * reuse_m
        self._reuse_rad2 = reuse_rad * reuse_rad

    @property
    def joints(self) -> kinematics.Joints:
        """The last solution (the seed of the next solve)."""
        return self._seed

    def __call__(self, pose: Pose) -> bool:
        last = self._verified
        if last is not None and self._reuse_m2 > 0.0:
            d2 = sum((a - b) ** 2 for a, b in zip(pose[:3], last[:3], strict=True))
            r2 = sum((a - b) ** 2 for a, b in zip(pose[3:], last[3:], strict=True))
            if d2 <= self._reuse_m2 and r2 <= self._reuse_rad2:
                return True
        q = kinematics.inverse_near(pose, self._seed)
        if q is None:
            return False
        self._seed = q
        self._verified = pose
        return True


def setpoint_limits(settings: Settings) -> SetpointLimits:
    """The per-set-point motion limits of the arm writers (``dt`` is set per arm)."""
    m = settings.mapping
    return SetpointLimits(
        max_linear_speed=m.max_linear_speed,
        max_linear_accel=m.max_linear_accel,
        max_angular_speed=m.max_angular_speed,
        max_angular_accel=m.max_angular_accel,
    )


def build_engine(settings: Settings, calibrations: dict[ArmName, Similarity | None]) -> Engine:
    """The engine with every stage configured from ``settings``."""
    s = settings.safety
    return Engine(
        mappings={
            arm: ArmMapping(
                mapping_params(settings, arm),
                similarity=calibrations.get(arm),
                reachable=IKReachability(),
            )
            for arm in ARM_NAMES
        },
        grips={
            arm: GripDetector(
                close_at=s.grab_close_at,
                open_at=s.grab_open_at,
                min_confidence=s.min_confidence,
                debounce_s=s.grip_debounce_s,
            )
            for arm in ARM_NAMES
        },
        gestures=GestureClassifier(
            GestureParams(
                halt_hold_s=s.halt_hold_s,
                resume_hold_s=s.resume_hold_s,
                still_speed_mm_s=s.still_speed_mm_s,
                min_confidence=s.min_confidence,
            )
        ),
        watchdog=Watchdog(
            WatchdogParams(
                occlusion_timeout_s=s.occlusion_timeout_s,
                clamp_timeout_s=s.clamp_timeout_s,
                freeze_scope=s.freeze_scope,
                min_confidence=s.min_confidence,
                gesture_resumes=s.gesture_resumes,
            )
        ),
        assigner=HandAssigner(),
    )
