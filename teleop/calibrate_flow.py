"""Guided calibration: ``teleop calibrate --arm left|right|both [--points N] [--trigger T]``.

For each selected arm the flow pairs palm positions (tracking frame, mm) with TCP positions
(the arm's base frame, m) and fits the per-arm similarity of :mod:`teleop.calibration`:

1. connect to the tracking service (``settings.tracking.url``) and to each arm's controller
   over RTDE (``settings.arms.<arm>.host``, the real ``ur_rtde`` library); fail fast, with one
   line naming what could not be reached;
2. for each of N points (default 3; 2 uses the mount prior): in *move* mode drive the TCP to a
   preset pose with ``moveL`` (points spread non-collinearly, +-8 cm around
   :data:`teleop.kinematics.HOME_POSE`, inside the arm's workspace box, checked by inverse
   kinematics); in *manual* mode the operator jogs the arm there. Then the operator places the
   palm on the marker at the tool and the trigger captures a pair:

   * ``still``: the palm holds still for a stable window (default 0.5 s: fitted speed below
     15 mm/s, RMS distance from the window's median <= 4 mm, confidence >= 0.7);
   * ``pinch``: a double pinch (``pinchStrength`` rises through 0.8 twice within 1 s), then,
     once the pinch is released, a stable window as above.

   The pair is the per-axis *median* palm position over the window and the median of the TCP
   readings taken during the same window (the arm must be at rest: RMS spread <= 0.5 mm);
3. ``fit_similarity``; print per-point residuals, the RMS, the method and the scale; save
   ``<out_dir or settings.mapping.calibration_dir>/<arm>.json`` with ``save_calibration``.

Move mode is the default when every selected arm is on a loopback address (the UR controller
simulator, or URSim mapped to localhost); otherwise the flow never moves an arm (manual mode).

Two layers, as elsewhere in teleop:

* pure (no I/O, no clock, no asyncio): :class:`CaptureSettings`, :class:`DoublePinch`,
  :class:`StableWindowCapture` (fed with ``(hand, now)`` and ``(tcp, now)``, returns a
  :class:`Capture`), :func:`window_stats`, :func:`calibration_offsets`, :func:`plan_points`,
  :func:`fit_lines`;
* I/O: :func:`calibrate` (asyncio; a :class:`teleop.tracking.TrackingClient` and one
  single-thread executor per arm owning its ``ur_rtde`` objects) and :func:`run_calibrate`,
  the CLI entry point. Time in the I/O layer is ``time.monotonic()``, the clock of
  ``Frame.received_ns`` (so palm and TCP samples share one time base).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import ipaddress
import math
import socket
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, Literal, TextIO, TypeVar

import numpy as np
from numpy.typing import NDArray
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidURI, WebSocketException
from websockets.frames import CloseCode

from teleop import kinematics
from teleop.arms.base import STOPPING_SAFETY_MODES
from teleop.calibration import (
    Similarity,
    fit_similarity,
    load_calibration,
    save_calibration,
)
from teleop.errors import (
    ArmCommandError,
    ArmConnectionError,
    ArmError,
    CalibrationError,
    ConfigError,
    ProtectiveStopError,
    TeleopError,
    TrackingError,
)
from teleop.frames import ARM_NAMES, ArmName, Frame, Hand, Pose, Vec3
from teleop.settings import Settings, WorkspaceSettings, load_settings
from teleop.tracking import FrameLimits, HandAssigner, Header, TrackingClient, parse_message

__all__ = [
    "DEFAULT_SPREAD_M",
    "ArmCalibration",
    "Capture",
    "CaptureSettings",
    "CaptureStatus",
    "DoublePinch",
    "FlowOptions",
    "StableWindowCapture",
    "Trigger",
    "calibrate",
    "calibration_offsets",
    "fit_lines",
    "plan_points",
    "reference_palm",
    "run_calibrate",
    "window_stats",
]

FloatArray = NDArray[np.float64]
Trigger = Literal["still", "pinch"]
Phase = Literal[
    "no_hand",
    "low_confidence",
    "wait_pinch",
    "release_pinch",
    "settling",
    "moving",
    "too_close",
    "no_tcp",
    "arm_moving",
    "arm_not_moved",
    "captured",
]

DEFAULT_SPREAD_M: Final = 0.08
"""Half-size of the preset point pattern around the home pose (m)."""
MAX_POINTS: Final = 20
_SHRINK: Final = 0.8
_SHRINK_STEPS: Final = 6
_DEFAULT_CONFIG: Final = "settings.toml"

# --------------------------------------------------------------------------------------------
# Pure core: capture logic


@dataclass(frozen=True, slots=True)
class CaptureSettings:
    """What makes a calibration sample (units: mm, m, s, mm/s).

    ``window_s``: the stable window; ``confirm_s``: the conditions must hold on every sample
    for this long before the capture is taken from the newest window (a palm still settling
    onto the marker passes the speed test early, with its window's median lagging by ~1 mm;
    the confirmation lets the window slide onto the rest); ``max_speed_mm_s``: bound on the
    palm speed fitted over the window (least-squares slope, so jitter averages out);
    ``max_spread_mm``: bound on the
    RMS distance of the window's palm samples from their median (catches a wandering palm
    whose net slope is small; 1 mm white jitter per axis gives 1.7 mm, the real sensor's
    0.7/1.1/2.0 mm gives 2.4 mm);
    ``min_confidence``: tracking confidence required of every sample; ``max_gap_s``: a longer
    gap between palm samples restarts the window; ``min_samples``: palm samples a window
    needs. ``pinch_on``/``pinch_off``: a pinch rises through ``pinch_on`` and is released
    below ``pinch_off``; ``double_pinch_s``: both pinches within this time.
    ``tcp_max_spread_m``: the arm is at rest when the RMS distance of the window's TCP
    readings from their median is below this; ``min_separation_mm`` / ``min_tcp_separation_m``: a
    sample must be this far from the palm / TCP positions to avoid (previous points, where
    the palm rested before the arm moved), so a palm left behind is never paired with a new
    TCP; ``timeout_s``: per point (used by the I/O layer).
    """

    trigger: Trigger = "still"
    window_s: float = 0.5
    confirm_s: float = 0.25
    max_speed_mm_s: float = 15.0
    max_spread_mm: float = 4.0
    min_confidence: float = 0.7
    max_gap_s: float = 0.25
    min_samples: int = 10
    pinch_on: float = 0.8
    pinch_off: float = 0.5
    double_pinch_s: float = 1.0
    tcp_max_spread_m: float = 0.0005
    min_separation_mm: float = 10.0
    min_tcp_separation_m: float = 0.02
    timeout_s: float = 30.0

    def __post_init__(self) -> None:
        if self.trigger not in ("still", "pinch"):
            raise ValueError(f"trigger must be 'still' or 'pinch', got {self.trigger!r}")
        positive = {
            "window_s": self.window_s,
            "max_speed_mm_s": self.max_speed_mm_s,
            "max_spread_mm": self.max_spread_mm,
            "max_gap_s": self.max_gap_s,
            "double_pinch_s": self.double_pinch_s,
            "tcp_max_spread_m": self.tcp_max_spread_m,
            "timeout_s": self.timeout_s,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        for name, value in (
            ("confirm_s", self.confirm_s),
            ("min_separation_mm", self.min_separation_mm),
            ("min_tcp_separation_m", self.min_tcp_separation_m),
        ):
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be >= 0, got {value!r}")
        if not 0.0 <= self.min_confidence <= 1.0:
            raise ValueError(f"min_confidence must be in [0, 1], got {self.min_confidence!r}")
        if not 0.0 <= self.pinch_off < self.pinch_on <= 1.0:
            raise ValueError("need 0 <= pinch_off < pinch_on <= 1 (hysteresis)")
        if self.min_samples < 3:
            raise ValueError(f"min_samples must be >= 3, got {self.min_samples}")


@dataclass(frozen=True, slots=True)
class Capture:
    """One calibration pair and how it was taken.

    ``palm_mm``: per-axis median palm position over the window (tracking frame, mm);
    ``tcp_m``: per-axis median TCP position over the same window (base frame, m);
    ``t_start``/``t_end``: the window (s, the caller's clock); ``n_palm``/``n_tcp``: samples
    in it; ``speed_mm_s``: fitted palm speed; ``spread_mm``: RMS palm distance from the
    median; ``tcp_spread_m``: the same for the TCP.
    """

    palm_mm: Vec3
    tcp_m: Vec3
    t_start: float
    t_end: float
    n_palm: int
    n_tcp: int
    speed_mm_s: float
    spread_mm: float
    tcp_spread_m: float


@dataclass(frozen=True, slots=True)
class CaptureStatus:
    """Why a capture has not happened yet (``phase``) and a human sentence (``message``)."""

    phase: Phase
    message: str


def _vec(a: FloatArray) -> Vec3:
    return (float(a[0]), float(a[1]), float(a[2]))


def window_stats(times: Sequence[float], points: Sequence[Vec3]) -> tuple[Vec3, float, float]:
    """``(median, speed, spread)`` of a window of samples.

    ``median``: per-axis median (units of ``points``); ``speed``: norm of the per-axis
    least-squares slope against ``times`` (units per second; 0 for fewer than 2 distinct
    times); ``spread``: root-mean-square distance of the samples from the median.
    """
    if len(times) != len(points) or not points:
        raise ValueError("window_stats needs as many times as points, at least one")
    p = np.asarray(points, dtype=np.float64)
    t = np.asarray(times, dtype=np.float64)
    median = np.median(p, axis=0)
    spread = math.sqrt(float(((p - median) ** 2).sum()) / len(p))
    tc = t - t.mean()
    denom = float(tc @ tc)
    speed = 0.0
    if denom > 0.0:
        slope = tc @ (p - p.mean(axis=0)) / denom
        speed = float(np.sqrt(slope @ slope))
    return _vec(median), speed, spread


class DoublePinch:
    """Detects a double pinch: two rising edges of the pinch strength through ``on`` within
    ``within_s``; an edge re-arms only after the strength fell to ``off`` or below (pure)."""

    def __init__(self, on: float = 0.8, off: float = 0.5, within_s: float = 1.0) -> None:
        if not 0.0 <= off < on <= 1.0 or not within_s > 0.0:
            raise ValueError("need 0 <= off < on <= 1 and within_s > 0")
        self.on = on
        self.off = off
        self.within_s = within_s
        self._high = False
        self._first_edge: float | None = None

    def reset(self) -> None:
        """Forget any pinch in progress (hand lost)."""
        self._high = False
        self._first_edge = None

    @property
    def pinched(self) -> bool:
        """True while the strength has not been released since the last rising edge."""
        return self._high

    def update(self, strength: float, now: float) -> bool:
        """Feed one sample; True exactly when it completes a double pinch."""
        if self._high:
            if strength <= self.off:
                self._high = False
            return False
        if strength < self.on:
            return False
        self._high = True
        first = self._first_edge
        if first is not None and now - first <= self.within_s:
            self._first_edge = None
            return True
        self._first_edge = now
        return False


def _far_from(point: Vec3, others: Iterable[Vec3], distance: float) -> bool:
    return all(math.dist(point, other) >= distance for other in others)


class StableWindowCapture:
    """Turns a palm stream and a TCP stream into one calibration :class:`Capture` (pure).

    Feed every palm sample with :meth:`feed` (``hand`` is ``None`` when the arm's hand is not
    in view) and every TCP reading with :meth:`feed_tcp`; ``now`` is seconds on one monotonic
    clock shared by both streams. :meth:`feed` returns the capture once the trigger holds
    (and ``None`` before and after); :attr:`status` says what it is waiting for.

    ``avoid_palms_mm`` / ``avoid_tcps_m``: positions a capture must be at least
    ``min_separation_mm`` / ``min_tcp_separation_m`` away from (earlier points; where the palm
    rested before the arm moved).
    """

    def __init__(
        self,
        settings: CaptureSettings,
        *,
        avoid_palms_mm: Sequence[Vec3] = (),
        avoid_tcps_m: Sequence[Vec3] = (),
    ) -> None:
        self.settings = settings
        self.avoid_palms_mm = tuple(avoid_palms_mm)
        self.avoid_tcps_m = tuple(avoid_tcps_m)
        self._pinch = DoublePinch(settings.pinch_on, settings.pinch_off, settings.double_pinch_s)
        self._samples: deque[tuple[float, Vec3]] = deque()
        self._since: float | None = None
        self._ok_since: float | None = None
        self._tcp: deque[tuple[float, Vec3]] = deque()
        self._hand_id: int | None = None
        self._armed = settings.trigger == "still"
        self._releasing = False
        self._result: Capture | None = None
        first: Phase = "wait_pinch" if settings.trigger == "pinch" else "no_hand"
        self._status = CaptureStatus(first, "waiting for the hand")

    @property
    def status(self) -> CaptureStatus:
        """What the capture is waiting for (or ``captured``)."""
        return self._status

    @property
    def result(self) -> Capture | None:
        """The capture, once taken."""
        return self._result

    def _set(self, phase: Phase, message: str) -> None:
        self._status = CaptureStatus(phase, message)

    def _restart_window(self) -> None:
        self._samples.clear()
        self._since = None
        self._ok_since = None

    def _lose_hand(self, phase: Phase, message: str) -> None:
        self._restart_window()
        self._hand_id = None
        self._pinch.reset()
        if self.settings.trigger == "pinch":
            self._armed = False
            self._releasing = False
        self._set(phase, message)

    def feed_tcp(self, tcp_m: Vec3, now: float) -> None:
        """One TCP position reading (base frame, m) taken at ``now``."""
        tcp = self._tcp
        if tcp and now <= tcp[-1][0]:
            return
        tcp.append((now, tcp_m))
        horizon = now - self.settings.window_s - 1.0
        while tcp and tcp[0][0] < horizon:
            tcp.popleft()

    def feed(self, hand: Hand | None, now: float) -> Capture | None:
        """One palm sample at ``now``; returns the capture when the trigger condition holds."""
        if self._result is not None:
            return None
        s = self.settings
        if hand is None:
            self._lose_hand("no_hand", "no hand in view")
            return None
        if hand.confidence < s.min_confidence:
            self._lose_hand(
                "low_confidence",
                f"tracking confidence {hand.confidence:.2f} < {s.min_confidence:.2f}",
            )
            return None
        if self._hand_id is not None and hand.id != self._hand_id:
            self._lose_hand("settling", "a new hand: starting over")
        self._hand_id = hand.id
        samples = self._samples
        if samples:
            last = samples[-1][0]
            if now <= last:
                return None  # not after the previous sample: ignore
            if now - last > s.max_gap_s:
                self._restart_window()

        if s.trigger == "pinch":
            fired = self._pinch.update(hand.pinch_strength, now)
            if fired:
                self._armed = True
                self._releasing = True
                self._restart_window()
            if not self._armed:
                self._set("wait_pinch", "double pinch when the palm is on the marker")
                return None
            if self._releasing:
                if hand.pinch_strength > s.pinch_off:
                    self._set("release_pinch", "release the pinch and hold still")
                    return None
                self._releasing = False

        samples.append((now, hand.palm_position))
        if self._since is None:
            self._since = now
        start = now - s.window_s
        while samples and samples[0][0] < start:
            samples.popleft()
        held = now - self._since
        if held < s.window_s or len(samples) < s.min_samples:
            self._ok_since = None
            self._set("settling", f"hold still ({min(held, s.window_s):.1f}/{s.window_s:g} s)")
            return None

        outcome = self._evaluate(now)
        if isinstance(outcome, CaptureStatus):
            self._ok_since = None
            self._status = outcome
            return None
        if self._ok_since is None:
            self._ok_since = now
        if now - self._ok_since < s.confirm_s:
            self._set("settling", "hold still (confirming)")
            return None
        self._result = outcome
        self._set("captured", "captured")
        return outcome

    def _evaluate(self, now: float) -> Capture | CaptureStatus:
        """The capture the current window would give, or why it would not."""
        s = self.settings
        samples = self._samples
        start = now - s.window_s
        times = [t for t, _ in samples]
        palm, speed, spread = window_stats(times, [p for _, p in samples])
        if speed > s.max_speed_mm_s:
            return CaptureStatus("moving", f"palm moving ({speed:.0f} mm/s); hold still")
        if spread > s.max_spread_mm:
            return CaptureStatus("moving", f"palm wandering ({spread:.1f} mm); hold still")
        if not _far_from(palm, self.avoid_palms_mm, s.min_separation_mm):
            return CaptureStatus(
                "too_close",
                "the palm has not moved to this point: place it on the marker at the tool",
            )
        window_tcp = [(t, p) for t, p in self._tcp if start <= t <= now]
        slack = 0.25 * s.window_s
        if (
            len(window_tcp) < 2
            or window_tcp[0][0] - start > slack
            or now - window_tcp[-1][0] > slack
        ):
            return CaptureStatus("no_tcp", "waiting for the arm's TCP readings")
        tcp, _, tcp_spread = window_stats([t for t, _ in window_tcp], [p for _, p in window_tcp])
        if tcp_spread > s.tcp_max_spread_m:
            return CaptureStatus("arm_moving", f"the arm is moving ({tcp_spread * 1e3:.1f} mm)")
        if not _far_from(tcp, self.avoid_tcps_m, s.min_tcp_separation_m):
            return CaptureStatus(
                "arm_not_moved",
                f"the TCP is within {s.min_tcp_separation_m * 1e3:.0f} mm of an earlier "
                "point: move the arm to a new point",
            )
        return Capture(
            palm_mm=palm,
            tcp_m=tcp,
            t_start=times[0],
            t_end=now,
            n_palm=len(samples),
            n_tcp=len(window_tcp),
            speed_mm_s=speed,
            spread_mm=spread,
            tcp_spread_m=tcp_spread,
        )


# --------------------------------------------------------------------------------------------
# Pure core: where to put the points, how to report the fit


def reference_palm(
    history: Iterable[tuple[float, Vec3]], move_start: float, move_end: float, fresh_s: float = 0.5
) -> Vec3 | None:
    """Where the palm was when the arm started moving to a new point (mm), or ``None``.

    ``history``: ``(time, palm)`` samples, oldest first. The palm at the start of the move is
    the newest sample at or before ``move_start`` when it is at most ``fresh_s`` old; else
    the first sample seen during the move (the hand came into view while the arm moved).
    ``None`` when the hand was seen neither way (it was placed after the arm arrived). A
    capture must be away from this position, so a palm left where it rested is never
    paired with the new TCP.
    """
    before: tuple[float, Vec3] | None = None
    for t, palm in history:
        if t <= move_start:
            before = (t, palm)
            continue
        if before is not None and move_start - before[0] <= fresh_s:
            return before[1]
        return palm if t <= move_end else None
    if before is not None and move_start - before[0] <= fresh_s:
        return before[1]
    return None


def calibration_offsets(n: int, spread_m: float = DEFAULT_SPREAD_M) -> list[Vec3]:
    """``n`` offsets (m) from the pattern's centre, every coordinate within ``+-spread_m``.

    2: the ends of a line along x; 3: an equilateral triangle in the horizontal plane
    (circumradius ``spread_m``); 4: a regular tetrahedron on the corners of the cube;
    5-10: the tetrahedron, then the six face centres of the cube; more: points on a
    Fibonacci sphere of radius ``spread_m``. Never collinear for ``n >= 3``.
    """
    if not 2 <= n <= MAX_POINTS:
        raise ValueError(f"n must be in [2, {MAX_POINTS}], got {n}")
    if not (math.isfinite(spread_m) and spread_m > 0.0):
        raise ValueError(f"spread_m must be positive, got {spread_m!r}")
    d = spread_m
    if n == 2:
        return [(d, 0.0, 0.0), (-d, 0.0, 0.0)]
    if n == 3:
        h = d * math.sqrt(3.0) / 2.0
        return [(d, 0.0, 0.0), (-d / 2.0, h, 0.0), (-d / 2.0, -h, 0.0)]
    table: list[Vec3] = [
        (d, d, d),
        (d, -d, -d),
        (-d, d, -d),
        (-d, -d, d),
        (d, 0.0, 0.0),
        (-d, 0.0, 0.0),
        (0.0, d, 0.0),
        (0.0, -d, 0.0),
        (0.0, 0.0, d),
        (0.0, 0.0, -d),
    ]
    if n <= len(table):
        return table[:n]
    golden = math.pi * (3.0 - math.sqrt(5.0))
    out: list[Vec3] = []
    for i in range(n):
        z = 1.0 - 2.0 * (i + 0.5) / n
        r = math.sqrt(max(0.0, 1.0 - z * z))
        phi = golden * i
        out.append((d * r * math.cos(phi), d * r * math.sin(phi), d * z))
    return out


def plan_points(
    n: int,
    center_m: Vec3,
    *,
    spread_m: float = DEFAULT_SPREAD_M,
    box_min: Vec3 = (-0.4, 0.1, 0.0),
    box_max: Vec3 = (0.4, 0.7, 0.5),
    reach_center: Vec3 = (0.0, 0.0, 0.15185),
    reach_radius: float = 0.5,
    margin_m: float = 0.02,
    accept: Callable[[Vec3], bool] | None = None,
) -> list[Vec3]:
    """TCP positions (base frame, m) for ``n`` calibration points around ``center_m``.

    The pattern of :func:`calibration_offsets` is shrunk by steps of 0.8 (down to a quarter
    of ``spread_m``, ``_SHRINK_STEPS`` steps) until every point lies ``margin_m`` inside the
    box and the reach sphere and passes ``accept`` (e.g. an inverse-kinematics check).
    Raises :class:`CalibrationError` when no size fits.
    """
    size = spread_m
    for _ in range(_SHRINK_STEPS + 1):
        points = [
            (center_m[0] + o[0], center_m[1] + o[1], center_m[2] + o[2])
            for o in calibration_offsets(n, size)
        ]
        if all(
            _inside(p, box_min, box_max, reach_center, reach_radius, margin_m)
            and (accept is None or accept(p))
            for p in points
        ):
            return points
        size *= _SHRINK
    smallest = spread_m * _SHRINK**_SHRINK_STEPS
    raise CalibrationError(
        f"no +-{smallest * 1e2:.1f}..{spread_m * 1e2:.0f} cm point pattern around "
        f"({center_m[0]:.3f}, {center_m[1]:.3f}, {center_m[2]:.3f}) m fits the workspace "
        "box, the reach sphere and the joint limits: jog the arm nearer the home pose"
    )


def _inside(
    p: Vec3, lo: Vec3, hi: Vec3, reach_center: Vec3, reach_radius: float, margin: float
) -> bool:
    in_box = all(lo[i] + margin <= p[i] <= hi[i] - margin for i in range(3))
    return in_box and math.dist(p, reach_center) <= reach_radius - margin


def _rotation_angle_deg(rotation: FloatArray) -> float:
    cos = (float(np.trace(rotation)) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, cos))))


def fit_lines(similarity: Similarity, captures: Sequence[Capture]) -> list[str]:
    """The human report of a fit: method, scale, rotation, per-point residuals, RMS."""
    n = similarity.n_points
    if similarity.method == "umeyama":
        method = f"umeyama (full similarity from {n} non-collinear pairs)"
    else:
        why = "2 pairs" if n == 2 else "the points are (nearly) collinear"
        method = (
            f"mount_prior ({why}: the rotation about their line is unobservable, so the "
            "rotation is the mount's; scale and translation fitted)"
        )
    sv = similarity.singular_values
    lines = [
        f"fit: {method}",
        f"  scale {similarity.scale:.4f}, rotation {_rotation_angle_deg(similarity.rotation):.2f}"
        f" deg from the mount, translation {_fmt(similarity.translation.tolist(), 4)} m",
        f"  singular values of the palm points {sv[0] * 1e3:.1f} / {sv[1] * 1e3:.1f} / "
        f"{sv[2] * 1e3:.1f} mm",
    ]
    for i, (res, cap) in enumerate(zip(similarity.residuals_m, captures, strict=True), start=1):
        palm = ", ".join(f"{v:.1f}" for v in cap.palm_mm)
        tcp = ", ".join(f"{v:.4f}" for v in cap.tcp_m)
        lines.append(f"  point {i}: residual {res * 1e3:.2f} mm  (palm ({palm}) mm, TCP ({tcp}) m)")
    lines.append(f"  RMS residual {similarity.rms_m * 1e3:.2f} mm over {n} points")
    return lines


# --------------------------------------------------------------------------------------------
# I/O: one arm over ur_rtde


@dataclass(frozen=True, slots=True)
class _Reading:
    t: float  # time.monotonic() right after the read
    pose: Pose
    q: tuple[float, ...]


RTDE_PORT: Final = 30004
_MOVE_POLL_S: Final = 0.02
_HISTORY_FRAMES: Final = 2000
_ARRIVED_M: Final = 0.001
_STOP_DECEL_M_S2: Final = 2.0
_PROBE_TIMEOUT_S: Final = 3.0
_RECEIVE_VARIABLES: Final = [
    "timestamp",
    "actual_TCP_pose",
    "actual_q",
    "safety_mode",
    "runtime_state",
]


class _RtdeArm:
    """One arm's ur_rtde objects; every method runs on the arm's single executor thread."""

    def __init__(self, arm: ArmName, host: str, *, control: bool, frequency: float) -> None:
        self.arm = arm
        self.host = host
        self.want_control = control
        self.frequency = frequency
        self._receive: Any = None
        self._control: Any = None
        self._last_stamp = -1.0
        self._last_change = 0.0

    def connect(self) -> None:
        import rtde_receive

        from teleop.arms.ur import classify_runtime_error

        # Probe the RTDE port first: a clear message and a bounded wait for a wrong or
        # unreachable address (ur_rtde would print its own line to stderr and may hang).
        try:
            with socket.create_connection((self.host, RTDE_PORT), timeout=_PROBE_TIMEOUT_S):
                pass
        except OSError as exc:
            reason = exc.strerror or str(exc) or type(exc).__name__
            raise ArmConnectionError(
                self.arm,
                f"cannot reach the controller at {self.host}:{RTDE_PORT} (RTDE): {reason}; "
                f"check settings arms.{self.arm}.host and that the controller is on",
            ) from None
        try:
            self._receive = rtde_receive.RTDEReceiveInterface(
                self.host, self.frequency, list(_RECEIVE_VARIABLES)
            )
        except RuntimeError as exc:
            raise classify_runtime_error(self.arm, self.host, exc) from None
        if self.want_control:
            import rtde_control

            try:
                self._control = rtde_control.RTDEControlInterface(self.host, self.frequency)
            except RuntimeError as exc:
                self.disconnect()
                raise classify_runtime_error(self.arm, self.host, exc) from None
        self._last_change = time.monotonic()

    def read(self) -> _Reading:
        receive = self._receive
        if receive is None:
            raise ArmConnectionError(self.arm, f"not connected to {self.host}")
        try:
            if not receive.isConnected():
                raise ArmConnectionError(self.arm, f"RTDE link to {self.host} lost")
            stamp = float(receive.getTimestamp())
            pose = list(receive.getActualTCPPose())
            q = list(receive.getActualQ())
            safety = int(receive.getSafetyMode())
        except RuntimeError as exc:
            raise ArmConnectionError(self.arm, f"telemetry from {self.host}: {exc}") from None
        now = time.monotonic()
        if stamp != self._last_stamp:
            self._last_stamp = stamp
            self._last_change = now
        elif now - self._last_change > 0.5:
            raise ArmConnectionError(
                self.arm, f"telemetry from {self.host} is stale (controller clock stopped)"
            )
        if safety in STOPPING_SAFETY_MODES:
            raise ProtectiveStopError(
                self.arm, f"{self.host} is in safety mode {safety} (stopped): clear it first"
            )
        if len(pose) != 6 or len(q) != 6 or not all(math.isfinite(v) for v in pose):
            raise ArmConnectionError(self.arm, f"{self.host} reports no valid TCP pose yet")
        return _Reading(now, (pose[0], pose[1], pose[2], pose[3], pose[4], pose[5]), tuple(q))

    def start_move(self, pose: Pose, speed: float, accel: float) -> None:
        """Start an asynchronous ``moveL`` (follow it with :meth:`move_progress`)."""
        control = self._control
        if control is None:
            raise ArmCommandError(self.arm, "moveL needs the control interface (move mode)")
        try:
            ok = bool(control.moveL(list(pose), speed, accel, True))
        except RuntimeError as exc:
            raise ArmCommandError(self.arm, f"moveL on {self.host}: {exc}") from None
        if not ok:
            reading = self.read()  # raises the precise reason when the arm stopped
            raise ArmCommandError(
                self.arm,
                f"moveL to {_fmt(pose[:3])} m was refused by {self.host} "
                f"(TCP now at {_fmt(reading.pose[:3])} m)",
            )

    def move_progress(self) -> int:
        """ur_rtde's async progress: < 0 once no move is running."""
        control = self._control
        if control is None:
            raise ArmCommandError(self.arm, "no control interface")
        try:
            return int(control.getAsyncOperationProgress())
        except RuntimeError as exc:
            raise ArmConnectionError(self.arm, f"{self.host}: {exc}") from None

    def stop_move(self, decel: float) -> None:
        """Decelerate the TCP to rest (``stopL``); never raises."""
        control = self._control
        if control is not None:
            with contextlib.suppress(Exception):
                control.stopL(decel)

    def release(self) -> tuple[Any, Any]:
        """Hand over the (control, receive) objects for teardown; the arm is unusable after."""
        control, receive = self._control, self._receive
        self._control = None
        self._receive = None
        return control, receive

    def disconnect(self) -> None:
        """Stop the control script and close both interfaces. Idempotent; never raises."""
        control, receive = self.release()
        _close_control(control)
        _close_receive(receive)


def _close_control(control: Any) -> None:
    """``stopScript`` then ``disconnect``; never raises (ur_rtde's disconnect takes ~0.5 s)."""
    for name in ("stopScript", "disconnect"):
        method = getattr(control, name, None)
        if method is not None:
            with contextlib.suppress(Exception):
                method()


def _close_receive(receive: Any) -> None:
    method = getattr(receive, "disconnect", None)
    if method is not None:
        with contextlib.suppress(Exception):
            method()


def _fmt(values: Sequence[float], digits: int = 3) -> str:
    return "(" + ", ".join(f"{v:.{digits}f}" for v in values) + ")"


_T = TypeVar("_T")


class _ArmLink:
    """An :class:`_RtdeArm` and the single-thread executor that owns it."""

    def __init__(self, arm: ArmName, host: str, *, control: bool, frequency: float) -> None:
        self.arm = arm
        self.host = host
        self.rtde = _RtdeArm(arm, host, control=control, frequency=frequency)
        self.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"arm-{arm}")

    async def call(self, fn: Callable[..., _T], *args: Any) -> _T:
        loop = asyncio.get_running_loop()
        future = loop.run_in_executor(self.executor, fn, *args)
        # Never abandon the thread: a cancelled caller still waits for the call in flight.
        try:
            return await asyncio.shield(future)
        except asyncio.CancelledError:
            with contextlib.suppress(Exception):
                await future
            raise

    async def move_to(self, pose: Pose, speed: float, accel: float) -> None:
        """``moveL`` to ``pose`` and wait until the TCP is there (within 1 mm).

        The move is asynchronous on the controller, so that whatever ends the wait early
        (Ctrl-C, a stop, a timeout of twice the expected duration + 3 s) stops the arm with
        ``stopL`` before the error propagates.
        """
        rtde = self.rtde
        begin = await self.call(rtde.read)
        distance = math.dist(begin.pose[:3], pose[:3])
        expected = distance / speed + speed / accel
        started = time.monotonic()
        deadline = started + 2.0 * expected + 3.0
        await self.call(rtde.start_move, pose, speed, accel)
        try:
            while True:
                await asyncio.sleep(_MOVE_POLL_S)
                progress = await self.call(rtde.move_progress)
                reading = await self.call(rtde.read)  # raises on a protective stop
                now = time.monotonic()
                if progress < 0:
                    off = math.dist(reading.pose[:3], pose[:3])
                    if off <= _ARRIVED_M:
                        return
                    if now - started > 0.5:
                        raise ArmCommandError(
                            self.arm,
                            f"moveL ended at {_fmt(reading.pose[:3])} m, {off * 1e3:.1f} mm "
                            f"short of {_fmt(pose[:3])} m",
                        )
                if now > deadline:
                    raise ArmCommandError(
                        self.arm,
                        f"moveL to {_fmt(pose[:3])} m did not arrive within "
                        f"{deadline - started:.1f} s",
                    )
        except BaseException:
            await self.call(rtde.stop_move, _STOP_DECEL_M_S2)
            raise

    async def close(self) -> None:
        """Close both interfaces at once (each of ur_rtde's disconnects blocks ~0.5 s): the
        control one on the arm's thread, the receive one on a helper thread. Never raises."""
        with contextlib.suppress(Exception):
            control, receive = await self.call(self.rtde.release)
            await asyncio.gather(
                self.call(_close_control, control),
                asyncio.to_thread(_close_receive, receive),
                return_exceptions=True,
            )
        self.executor.shutdown(wait=True)


# --------------------------------------------------------------------------------------------
# I/O: the flow


@dataclass(frozen=True, slots=True)
class FlowOptions:
    """Options of :func:`calibrate` beyond the settings file.

    ``move``: drive the arm to preset poses (``None``: when every selected arm is on a
    loopback address); ``move_speed_m_s`` / ``move_accel_m_s2``: the ``moveL`` profile;
    ``max_approach_m``: refuse to move when the first point is farther than this from the
    TCP; ``return_to_start``: move back to the starting pose when done; ``spread_m``: the
    point pattern's half-size; ``rtde_frequency``: RTDE rate used by the flow (Hz);
    ``tcp_period_s``: TCP polling period; ``tracking_timeout_s``: how long to wait for the
    tracking link at start; ``progress_interval_s``: at most one progress line per interval.
    """

    move: bool | None = None
    move_speed_m_s: float = 0.1
    move_accel_m_s2: float = 0.5
    max_approach_m: float = 0.3
    return_to_start: bool = True
    spread_m: float = DEFAULT_SPREAD_M
    rtde_frequency: float = 125.0
    tcp_period_s: float = 0.01
    tracking_timeout_s: float = 5.0
    progress_interval_s: float = 0.5

    def __post_init__(self) -> None:
        bounds = {
            "move_speed_m_s": (self.move_speed_m_s, 1.0),  # UR3e tool speed limit
            "move_accel_m_s2": (self.move_accel_m_s2, 5.0),
            "max_approach_m": (self.max_approach_m, 1.0),
            "spread_m": (self.spread_m, 0.2),
            "rtde_frequency": (self.rtde_frequency, 500.0),
            "tcp_period_s": (self.tcp_period_s, 1.0),
            "tracking_timeout_s": (self.tracking_timeout_s, 600.0),
            "progress_interval_s": (self.progress_interval_s, 60.0),
        }
        for name, (value, upper) in bounds.items():
            if not (math.isfinite(value) and 0.0 < value <= upper):
                raise ValueError(f"{name} must be in (0, {upper:g}], got {value!r}")


@dataclass(frozen=True, slots=True)
class ArmCalibration:
    """The outcome for one arm: the fit, the pairs it came from and where it was saved."""

    arm: ArmName
    similarity: Similarity
    captures: tuple[Capture, ...]
    path: Path


class _Console:
    def __init__(self, out: TextIO) -> None:
        self.out = out

    def line(self, text: str) -> None:
        self.out.write(text + "\n")
        self.out.flush()

    def arm(self, arm: str, text: str) -> None:
        self.line(f"[{arm}] {text}")


class _Progress:
    """Prints capture status changes, at most one line per interval (except 'captured')."""

    def __init__(self, console: _Console, arm: str, interval_s: float) -> None:
        self.console = console
        self.arm = arm
        self.interval_s = interval_s
        self._phase: str | None = None
        self._at = -math.inf

    def show(self, status: CaptureStatus, now: float) -> None:
        if status.phase == "captured":
            return
        elapsed = now - self._at
        changed = status.phase != self._phase
        if (changed and elapsed >= self.interval_s) or elapsed >= 3.0:
            self._phase = status.phase
            self._at = now
            self.console.arm(self.arm, f"  {status.message}")


@dataclass
class _Shared:
    """State the tracking callbacks share with the flow (event-loop thread only)."""

    arms: tuple[ArmName, ...]
    history: dict[ArmName, deque[tuple[float, Vec3]]] = field(default_factory=dict)
    captures: dict[ArmName, StableWindowCapture] = field(default_factory=dict)
    waiters: dict[ArmName, asyncio.Future[Capture]] = field(default_factory=dict)
    progress: dict[ArmName, _Progress] = field(default_factory=dict)
    linked: asyncio.Event = field(default_factory=asyncio.Event)
    link_reason: str = ""
    last_frame: float = -math.inf


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


async def _probe_tracking(url: str, timeout_s: float) -> None:
    """Raise TrackingError with the reason when the tracking service cannot be reached."""
    hint = "is the tracking service running? (settings: tracking.url)"
    try:
        async with asyncio.timeout(timeout_s):
            async with connect(
                url, open_timeout=None, ping_interval=None, compression=None, proxy=None
            ) as ws:
                raw = await ws.recv()
    except ConnectionClosed as exc:
        if exc.rcvd is not None and exc.rcvd.code == CloseCode.GOING_AWAY:
            return  # version refused: the client falls back to a lower one
        raise TrackingError(f"tracking service at {url} closed the link: {exc}; {hint}") from None
    except InvalidURI as exc:
        raise TrackingError(f"tracking.url {url!r} is not a WebSocket URL: {exc}") from None
    except TimeoutError:
        raise TrackingError(
            f"cannot reach the tracking service at {url}: no header within {timeout_s:g} s; {hint}"
        ) from None
    except (OSError, WebSocketException) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise TrackingError(
            f"cannot reach the tracking service at {url}: {reason}; {hint}"
        ) from None
    try:
        message = parse_message(raw, time.monotonic_ns(), FrameLimits())
    except TeleopError as exc:
        raise TrackingError(f"{url} is not a tracking service (first message: {exc})") from None
    if not isinstance(message, Header):
        raise TrackingError(f"{url} is not a tracking service (no header first)")


def _on_frame(shared: _Shared, assigner: HandAssigner) -> Callable[[Frame], None]:
    def on_frame(frame: Frame) -> None:
        now = frame.received_ns * 1e-9
        shared.last_frame = now
        assigned = assigner.assign(frame, now)
        for arm in shared.arms:
            item = assigned.get(arm)
            hand = item.hand if item is not None else None
            if hand is not None:
                history = shared.history.get(arm)
                if history is None:
                    history = shared.history[arm] = deque(maxlen=_HISTORY_FRAMES)
                history.append((now, hand.palm_position))
            capture = shared.captures.get(arm)
            if capture is None:
                continue
            result = capture.feed(hand, now)
            waiter = shared.waiters.get(arm)
            if result is not None and waiter is not None and not waiter.done():
                waiter.set_result(result)
            progress = shared.progress.get(arm)
            if progress is not None:
                progress.show(capture.status, now)

    return on_frame


async def _poll_tcp(link: _ArmLink, capture: StableWindowCapture, period_s: float) -> None:
    """Feed TCP readings until cancelled; raises ArmError when the arm fails."""
    while True:
        reading = await link.call(link.rtde.read)
        capture.feed_tcp((reading.pose[0], reading.pose[1], reading.pose[2]), reading.t)
        await asyncio.sleep(period_s)


async def _capture_point(
    shared: _Shared,
    link: _ArmLink,
    settings: CaptureSettings,
    options: FlowOptions,
    console: _Console,
    client_task: asyncio.Task[None],
    label: str,
    avoid_palms: Sequence[Vec3],
    avoid_tcps: Sequence[Vec3],
) -> Capture:
    arm = link.arm
    capture = StableWindowCapture(settings, avoid_palms_mm=avoid_palms, avoid_tcps_m=avoid_tcps)
    loop = asyncio.get_running_loop()
    waiter: asyncio.Future[Capture] = loop.create_future()
    shared.captures[arm] = capture
    shared.waiters[arm] = waiter
    shared.progress[arm] = _Progress(console, arm, options.progress_interval_s)
    poller = asyncio.create_task(_poll_tcp(link, capture, options.tcp_period_s), name=f"tcp-{arm}")
    deadline = time.monotonic() + settings.timeout_s
    try:
        while not waiter.done():
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                raise CalibrationError(
                    f"arm {arm}: {label}: no capture within {settings.timeout_s:g} s "
                    f"(last state: {capture.status.message})"
                )
            pending: set[asyncio.Future[Any]] = {waiter, poller, client_task}
            done, _ = await asyncio.wait(
                pending,
                timeout=min(remaining, 1.0),
                return_when=asyncio.FIRST_COMPLETED,
            )
            if poller in done:
                poller.result()  # raises the arm's error
                raise ArmConnectionError(arm, "TCP polling stopped")
            if client_task in done:
                client_task.result()
                raise TrackingError("the tracking client stopped")
            now = time.monotonic()
            if waiter not in done and now - shared.last_frame > 1.0:
                state = "linked, no frames" if shared.linked.is_set() else "reconnecting"
                shared.progress[arm].show(
                    CaptureStatus("no_hand", f"no tracking frames ({state})"), now
                )
        return waiter.result()
    finally:
        shared.captures.pop(arm, None)
        shared.waiters.pop(arm, None)
        shared.progress.pop(arm, None)
        await _stop_task(poller)


async def _calibrate_arm(
    shared: _Shared,
    link: _ArmLink,
    *,
    n_points: int,
    move: bool,
    settings: CaptureSettings,
    options: FlowOptions,
    workspace: WorkspaceSettings,
    out_path: Path,
    console: _Console,
    client_task: asyncio.Task[None],
) -> ArmCalibration:
    arm = link.arm
    start = await link.call(link.rtde.read)
    home = kinematics.HOME_POSE
    seed = start.q

    def accept(p: Vec3) -> bool:
        r = start.pose
        return kinematics.reachable((p[0], p[1], p[2], r[3], r[4], r[5]), seed)

    targets = plan_points(
        n_points,
        (home[0], home[1], home[2]),
        spread_m=options.spread_m,
        box_min=workspace.box_min,
        box_max=workspace.box_max,
        reach_center=workspace.reach_center,
        reach_radius=workspace.reach_radius,
        accept=accept if move else None,
    )
    if move:
        first = math.dist(targets[0], start.pose[:3])
        if first > options.max_approach_m:
            raise ArmCommandError(
                arm,
                f"the TCP at {_fmt(start.pose[:3])} m is {first:.2f} m from the first "
                f"calibration point {_fmt(targets[0])} m (limit {options.max_approach_m:g} m): "
                "jog it nearer the home pose first",
            )
    trigger_text = (
        "hold still" if settings.trigger == "still" else "then double pinch and hold still"
    )
    captures: list[Capture] = []
    for index, target in enumerate(targets):
        label = f"point {index + 1}/{n_points}"
        avoid_palms = [c.palm_mm for c in captures]
        if move:
            console.arm(arm, f"{label}: moving the TCP to {_fmt(target)} m")
            rot = start.pose
            pose: Pose = (target[0], target[1], target[2], rot[3], rot[4], rot[5])
            before = await link.call(link.rtde.read)
            move_start = time.monotonic()
            await link.move_to(pose, options.move_speed_m_s, options.move_accel_m_s2)
            history = shared.history.get(arm, ())
            left_behind = reference_palm(history, move_start, time.monotonic())
            # Only a real move can leave the palm behind (a re-run may start on point 1).
            moved = math.dist(before.pose[:3], target) >= settings.min_tcp_separation_m
            if left_behind is not None and moved:
                avoid_palms.append(left_behind)  # the palm must follow the tool
        else:
            console.arm(
                arm, f"{label}: jog the TCP to about {_fmt(target)} m (>= 2 cm from the others)"
            )
        console.arm(arm, f"{label}: place the {arm} palm on the marker at the tool; {trigger_text}")
        cap = await _capture_point(
            shared,
            link,
            settings,
            options,
            console,
            client_task,
            label,
            avoid_palms,
            [c.tcp_m for c in captures],
        )
        captures.append(cap)
        console.arm(
            arm,
            f"  captured: palm {_fmt(cap.palm_mm, 1)} mm, TCP {_fmt(cap.tcp_m, 4)} m "
            f"({cap.n_palm} frames over {cap.t_end - cap.t_start:.2f} s, "
            f"{cap.speed_mm_s:.1f} mm/s, spread {cap.spread_mm:.1f} mm)",
        )
    if move and options.return_to_start:
        console.arm(arm, f"returning the TCP to {_fmt(start.pose[:3])} m")
        await link.move_to(start.pose, options.move_speed_m_s, options.move_accel_m_s2)
    leap = np.array([c.palm_mm for c in captures], dtype=np.float64)
    robot = np.array([c.tcp_m for c in captures], dtype=np.float64)
    try:
        similarity = fit_similarity(leap, robot)
    except CalibrationError as exc:
        raise CalibrationError(f"arm {arm}: fit refused: {exc}") from None
    for text in fit_lines(similarity, captures):
        console.arm(arm, text)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    save_calibration(out_path, arm, similarity, (leap, robot))
    load_calibration(out_path, arm)  # what the daemon will read back
    console.arm(arm, f"saved {out_path}")
    return ArmCalibration(arm, similarity, tuple(captures), out_path)


async def calibrate(
    settings: Settings,
    arms: Sequence[ArmName],
    *,
    n_points: int = 3,
    capture: CaptureSettings | None = None,
    options: FlowOptions | None = None,
    out_dir: str | Path | None = None,
    out: TextIO | None = None,
) -> dict[ArmName, ArmCalibration]:
    """Run the guided calibration for ``arms`` (in order) and save each arm's file.

    ``settings`` is a :class:`teleop.settings.Settings`. Raises :class:`TrackingError`,
    :class:`ArmError` or :class:`CalibrationError` with a one-line message; an arm whose
    calibration finished before the failure keeps its saved file.
    """
    capture_settings = capture if capture is not None else CaptureSettings()
    opts = options if options is not None else FlowOptions()
    console = _Console(out if out is not None else sys.stdout)
    if not 2 <= n_points <= MAX_POINTS:
        raise CalibrationError(f"--points must be in [2, {MAX_POINTS}], got {n_points}")
    hosts: dict[ArmName, str] = {}
    for arm in arms:
        arm_settings = getattr(settings.arms, arm)
        if arm_settings.backend != "ur_rtde":
            raise ArmConnectionError(
                arm,
                f"backend {arm_settings.backend!r} has no controller to read the TCP from: "
                "calibrate against a UR controller (or the UR simulator) with backend ur_rtde",
            )
        hosts[arm] = arm_settings.host
    move = opts.move if opts.move is not None else all(_is_loopback(h) for h in hosts.values())
    directory = Path(out_dir if out_dir is not None else settings.mapping.calibration_dir)
    url = settings.tracking.url

    await _probe_tracking(url, settings.tracking.open_timeout_s)
    links: dict[ArmName, _ArmLink] = {}
    shared = _Shared(tuple(arms))
    client = TrackingClient(
        url,
        max_message_bytes=settings.tracking.max_message_bytes,
        backoff_initial_s=settings.tracking.backoff_initial_s,
        backoff_max_s=settings.tracking.backoff_max_s,
        backoff_factor=settings.tracking.backoff_factor,
        open_timeout_s=settings.tracking.open_timeout_s,
    )

    def on_link(up: bool, reason: str) -> None:
        shared.link_reason = reason
        if up:
            shared.linked.set()
        else:
            shared.linked.clear()

    client_task = asyncio.create_task(
        client.run(_on_frame(shared, HandAssigner()), on_link), name="tracking"
    )
    results: dict[ArmName, ArmCalibration] = {}
    try:
        for arm in arms:
            link = _ArmLink(arm, hosts[arm], control=move, frequency=opts.rtde_frequency)
            links[arm] = link
            await link.call(link.rtde.connect)
        try:
            async with asyncio.timeout(opts.tracking_timeout_s):
                await shared.linked.wait()
        except TimeoutError:
            raise TrackingError(
                f"no tracking link to {url} within {opts.tracking_timeout_s:g} s "
                f"({shared.link_reason or 'no header'})"
            ) from None
        mode = (
            f"the flow moves each arm (moveL {opts.move_speed_m_s:g} m/s)"
            if move
            else "jog each arm yourself (the flow never moves it)"
        )
        console.line(
            f"teleop calibrate: tracking {url}; arms "
            + ", ".join(f"{a} {hosts[a]}" for a in arms)
            + f"; {n_points} points each; trigger {capture_settings.trigger}; {mode}"
        )
        for arm in arms:
            workspace = getattr(settings.mapping, f"workspace_{arm}")
            results[arm] = await _calibrate_arm(
                shared,
                links[arm],
                n_points=n_points,
                move=move,
                settings=capture_settings,
                options=opts,
                workspace=workspace,
                out_path=directory / f"{arm}.json",
                console=console,
                client_task=client_task,
            )
        return results
    finally:
        await _stop_task(client_task)
        await asyncio.gather(*(link.close() for link in links.values()))


async def _stop_task(task: asyncio.Task[None]) -> None:
    """Cancel ``task`` and wait for it, re-cancelling until it is done.

    Once is not always enough: on Python 3.11 ``asyncio.wait_for`` (which the tracking client
    uses to read the header) can drop a cancellation that arrives just as the awaited
    message does, and the task then runs on.
    """
    while not task.done():
        task.cancel()
        await asyncio.wait({task}, timeout=0.5)
    if not task.cancelled():
        with contextlib.suppress(BaseException):
            task.result()


def _load_settings(config: str | None) -> Settings:
    if config is None and Path(_DEFAULT_CONFIG).is_file():
        config = _DEFAULT_CONFIG
    return load_settings(config)


def run_calibrate(
    config: str | None,
    arm: str,
    points: int,
    trigger: str,
    out_dir: str | None,
    *,
    move: bool | None = None,
    timeout_s: float = 30.0,
    options: FlowOptions | None = None,
    capture: CaptureSettings | None = None,
    out: TextIO | None = None,
    err: TextIO | None = None,
    configure_logs: bool = True,
) -> int:
    """The ``teleop calibrate`` command; returns the exit status.

    0: every selected arm calibrated and saved; 1: a runtime failure (tracking service or arm
    unreachable, a capture timed out, the fit refused), reported as one line on ``err``;
    2: bad arguments or settings. ``move``/``timeout_s`` (per point) override ``options`` /
    ``capture``; ``configure_logs`` routes library logs (warnings and up) to ``err``.
    """
    error_stream = err if err is not None else sys.stderr

    def fail(message: str, code: int) -> int:
        error_stream.write(f"teleop calibrate: error: {message}\n")
        error_stream.flush()
        return code

    arms: tuple[ArmName, ...]
    if arm == "both":
        arms = ARM_NAMES
    elif arm in ARM_NAMES:
        arms = ("left",) if arm == "left" else ("right",)
    else:
        return fail(f"--arm must be left, right or both, got {arm!r}", 2)
    if not 2 <= points <= MAX_POINTS:
        return fail(f"--points must be in [2, {MAX_POINTS}], got {points}", 2)
    if trigger not in ("still", "pinch"):
        return fail(f"--trigger must be still or pinch, got {trigger!r}", 2)
    try:
        base = capture if capture is not None else CaptureSettings()
        kind: Trigger = "pinch" if trigger == "pinch" else "still"
        capture_settings = dataclasses.replace(base, trigger=kind, timeout_s=timeout_s)
    except ValueError as exc:
        return fail(str(exc), 2)
    opts = options if options is not None else FlowOptions()
    if move is not None:
        opts = dataclasses.replace(opts, move=move)
    try:
        settings = _load_settings(config)
    except ConfigError as exc:
        return fail(str(exc), 2)
    if configure_logs:
        from teleop.logs import configure_logging

        configure_logging("warning", "console", stream=error_stream)
    try:
        asyncio.run(
            calibrate(
                settings,
                arms,
                n_points=points,
                capture=capture_settings,
                options=opts,
                out_dir=out_dir,
                out=out,
            )
        )
    except (TrackingError, ArmError, CalibrationError) as exc:
        return fail(str(exc), 1)
    except KeyboardInterrupt:
        return fail("interrupted", 130)
    return 0
