"""Session analysis: :func:`analyze` turns a :class:`~teleop.toolkit.session.Session` into a
:class:`Report` (JSON via :meth:`Report.to_dict`), and :func:`format_report` renders it as a
text table. The metric definitions are stated in ``docs/recording.md`` and in
:class:`AnalysisConfig`; the arithmetic lives in :mod:`teleop.toolkit.metrics`.

All times are the recording machine's monotonic clock, converted to seconds from the session's
first event; positions are millimetres (tracking frame for hands, each arm's base frame for
targets and TCP).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from typing import Any

import numpy as np
from numpy.typing import NDArray

from teleop.frames import ARM_NAMES
from teleop.toolkit import metrics as m
from teleop.toolkit.metrics import Stats, describe
from teleop.toolkit.session import ArmData, HandTrack, Session

__all__ = [
    "AnalysisConfig",
    "ArmReport",
    "FramesReport",
    "GripperReport",
    "Report",
    "SynchronyReport",
    "analyze",
    "format_report",
]

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class AnalysisConfig:
    """Thresholds of the metric definitions (see docs/recording.md).

    ``gain``: robot mm per hand mm for the TCP onset threshold; None estimates it per arm from
    ``/target`` ``hand_position`` against the raw palm (:func:`metrics.estimate_gain`).
    ``tcp_onset_mm_s``: None means ``hand_onset_mm_s × gain``, so both onsets are the same
    fraction of the same motion. ``onset_confirm``: an excursion above an onset threshold is a
    motion only when its peak reaches ``onset_confirm ×`` that threshold; smaller ones are
    tracking jitter (a still hand's apparent speed reaches 50-80 mm/s with the measured Leap
    jitter) and neither start a response nor end a rest (:func:`metrics.motion_onsets`).
    ``settle_half_window_s``: the half window of the speeds that decide whether a telemetry
    sample is settled (longer than ``speed_half_window_s``: the settle test must see through
    jitter, which over ±30 ms looks like 15-25 mm/s of motion of a still hand at gain 1.5).
    """

    hand_onset_mm_s: float = 50.0
    hand_rest_s: float = 0.2
    onset_confirm: float = 2.0
    tcp_onset_mm_s: float | None = None
    tcp_rest_s: float = 0.1
    gain: float | None = None
    speed_half_window_s: float = 0.03
    grid_dt_s: float = 0.001
    max_gap_s: float = 0.1
    response_window_s: float = 1.0
    settle_speed_mm_s: float = 20.0
    settle_half_window_s: float = 0.1
    settle_min_s: float = 0.3
    xcorr_dt_s: float = 0.002
    xcorr_max_lag_s: float = 0.25
    xcorr_min_corr: float = 0.5
    grab_close: float = 0.8
    grab_open: float = 0.2
    grip_min_confidence: float = 0.0
    grip_match_window_s: float = 1.0


@dataclass
class GripperReport:
    """Gripper commands against the grab-gesture transitions of the raw hand."""

    commands: int
    commands_ok: int
    gesture_transitions: int
    matched: int
    reliability: float | None  # commands / transitions
    matched_fraction: float | None  # transitions matched by a same-kind command / transitions
    spurious: int  # commands not matched to a transition
    command_latency_ms: Stats  # sent_ns − gesture_ns
    actuation_ms: Stats  # done_ns − sent_ns
    sync_commands: int = 0  # the first command, matching the hand's initial state (not counted)


@dataclass
class ArmReport:
    """Per-arm metrics."""

    hand_samples: int
    gain: float
    gain_source: str
    tcp_onset_mm_s: float
    hand_onsets: int
    tcp_onsets: int
    response_ms: Stats
    settled_windows: int
    settled_s: float
    position_error_mm: Stats  # per settled window: mean |hand_position − TCP|
    tracking_error_mm: Stats  # per settled window: mean |sent target − TCP|
    latency_ms: Stats  # setpoint sent − frame received
    targets: int
    clamped_fraction: float | None
    setpoints: int
    setpoint_rate_hz: float | None
    setpoint_interval_ms: Stats
    telemetry: int
    telemetry_rate_hz: float | None
    telemetry_interval_ms: Stats
    gripper: GripperReport


@dataclass
class SynchronyReport:
    """Inter-arm synchrony."""

    common_frames: int
    skew_ms: Stats  # |sent_right − sent_left| for frames with set-points on both arms
    signed_skew_mean_ms: float | None  # mean of sent_right − sent_left
    lag_ms: float | None  # + when the right arm lags (TCP trajectory alignment)
    lag_corr: float | None
    lag_meaningful: bool


@dataclass
class FramesReport:
    """Tracking frames as received."""

    frames: int
    rate_hz: float | None
    lost: int
    disordered: int
    loss_fraction: float | None
    interval_ms: Stats  # receive-time intervals
    device_interval_ms: Stats  # device-timestamp intervals


@dataclass
class Report:
    """Everything ``teleop analyze`` reports. ``details`` holds arrays for plots (not JSON)."""

    path: str
    size_bytes: int
    complete: bool
    truncated: bool
    notes: list[str]
    started: str | None
    duration_s: float  # span of the data's own timestamps (log times if there is no data)
    counts: dict[str, int]
    arms: dict[str, ArmReport]
    synchrony: SynchronyReport
    frames: FramesReport
    recorder: dict[str, Any]
    stats_last: dict[str, Any] | None
    safety: dict[str, int]
    config: dict[str, Any]
    details: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict (non-finite numbers become None; ``details`` left out)."""
        d = asdict(self)
        d.pop("details", None)
        result: dict[str, Any] = _finite(d)
        return result

    def to_json(self, indent: int | None = 2) -> str:
        """The report as JSON text."""
        return json.dumps(self.to_dict(), indent=indent, sort_keys=False)


def _finite(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if isinstance(obj, np.generic):
        return _finite(obj.item())
    return obj


# --------------------------------------------------------------------------------------------
# Analysis


class _Clock:
    """Monotonic ns → seconds since the session's first event."""

    def __init__(self, session: Session) -> None:
        firsts: list[int] = []
        lasts: list[int] = []
        for arr in (
            session.frames.received_ns,
            *(a.telemetry.read_ns for a in session.arms.values()),
            *(a.targets.mapped_ns for a in session.arms.values()),
            *(a.setpoints.sent_ns for a in session.arms.values()),
        ):
            if arr.size:
                firsts.append(int(arr.min()))
                lasts.append(int(arr.max()))
        self.t0 = min(firsts) if firsts else 0
        # Span of the data (frames, targets, set-points, telemetry), in s; None without data.
        self.span_s = (max(lasts) - self.t0) / 1e9 if lasts else None

    def s(self, ns: NDArray[Any]) -> F64:
        return (np.asarray(ns, dtype=np.float64) - float(self.t0)) / 1e9


def _gain(
    arm: str, hand: HandTrack, data: ArmData, clock: _Clock, cfg: AnalysisConfig
) -> tuple[float, str]:
    if cfg.gain is not None:
        return cfg.gain, "given"
    t = data.targets
    est = None
    if len(hand) >= 2 and len(t) >= 2:
        est = m.estimate_gain(
            clock.s(hand.received_ns), hand.position, clock.s(t.mapped_ns), t.hand_position * 1e3
        )
    if est is None or not math.isfinite(est) or est <= 0:
        return 1.0, f"default (no {arm} hand motion in /{arm}/target to estimate it)"
    return est, f"estimated from /{arm}/target hand_position vs /hands palm"


def _response(
    hand: HandTrack, data: ArmData, clock: _Clock, cfg: AnalysisConfig, tcp_thr: float
) -> tuple[int, int, F64, dict[str, Any]]:
    tel = data.telemetry
    detail: dict[str, Any] = {}
    if len(hand) < 2 or len(tel) < 2:
        return 0, 0, np.empty(0), detail
    gh, vh = m.speed_on_grid(
        clock.s(hand.received_ns),
        hand.position,
        dt_s=cfg.grid_dt_s,
        half_window_s=cfg.speed_half_window_s,
        max_gap_s=cfg.max_gap_s,
    )
    gt, vt = m.speed_on_grid(
        clock.s(tel.read_ns),
        tel.tcp_pose[:, :3] * 1e3,
        dt_s=cfg.grid_dt_s,
        half_window_s=cfg.speed_half_window_s,
        max_gap_s=cfg.max_gap_s,
    )
    on_h = m.motion_onsets(
        gh, vh, threshold=cfg.hand_onset_mm_s, rest_s=cfg.hand_rest_s, confirm=cfg.onset_confirm
    )
    on_t = m.motion_onsets(
        gt, vt, threshold=tcp_thr, rest_s=cfg.tcp_rest_s, confirm=cfg.onset_confirm
    )
    when, delays = m.match_onsets(on_h, on_t, window_s=cfg.response_window_s)
    detail.update(hand_onsets=on_h, tcp_onsets=on_t, response_at_s=when)
    return int(on_h.size), int(on_t.size), delays * 1e3, detail


def _errors(
    data: ArmData, clock: _Clock, cfg: AnalysisConfig
) -> tuple[list[tuple[int, int]], F64, F64, dict[str, Any]]:
    tel, tgt = data.telemetry, data.targets
    if len(tel) < 2 or len(tgt) < 2:
        return [], np.empty(0), np.empty(0), {}
    tt = clock.s(tel.read_ns)
    tm = clock.s(tgt.mapped_ns)
    tcp = tel.tcp_pose[:, :3] * 1e3
    ref, ok_ref = m.resample(tm, tgt.hand_position * 1e3, tt, max_gap_s=cfg.max_gap_s)
    sent, _ = m.resample(tm, tgt.pose[:, :3] * 1e3, tt, max_gap_s=cfg.max_gap_s)
    # A telemetry sample is excluded when either bracketing target was clamped.
    idx = np.clip(np.searchsorted(tm, tt, side="right"), 1, tm.size - 1)
    clamped = tgt.clamped[idx - 1] | tgt.clamped[idx]
    h = cfg.settle_half_window_s
    v_ref = m.speed_at(tm, tgt.hand_position * 1e3, tt, half_window_s=h, max_gap_s=cfg.max_gap_s)
    v_tcp = m.speed_at(tt, tcp, tt, half_window_s=h, max_gap_s=cfg.max_gap_s)
    with np.errstate(invalid="ignore"):
        ok = (
            ok_ref
            & ~clamped
            & np.isfinite(ref).all(axis=1)
            & (v_ref < cfg.settle_speed_mm_s)
            & (v_tcp < cfg.settle_speed_mm_s)
        )
    windows = m.settled_windows(tt, ok, min_duration_s=cfg.settle_min_s)
    err = np.linalg.norm(ref - tcp, axis=1)
    trk = np.linalg.norm(sent - tcp, axis=1)
    per_win = np.asarray([float(np.mean(err[a:b])) for a, b in windows])
    per_trk = np.asarray([float(np.mean(trk[a:b])) for a, b in windows])
    sel = np.zeros(tt.size, dtype=bool)
    for a, b in windows:
        sel[a:b] = True
    detail = {"xy_mm": tcp[sel, :2], "error_mm": err[sel]}
    return windows, per_win, per_trk, detail


def _initial_grab_state(grab: F64, cfg: AnalysisConfig) -> str | None:
    """The command matching the first grab sample outside the hysteresis band, or None."""
    for v in grab.tolist():
        if math.isfinite(v) and v >= cfg.grab_close:
            return "close"
        if math.isfinite(v) and v <= cfg.grab_open:
            return "open"
    return None


def _gripper(hand: HandTrack, data: ArmData, clock: _Clock, cfg: AnalysisConfig) -> GripperReport:
    g = data.gripper
    keep = hand.confidence >= cfg.grip_min_confidence
    trans = m.grab_transitions(
        clock.s(hand.received_ns[keep]),
        hand.grab[keep],
        close_at=cfg.grab_close,
        open_at=cfg.grab_open,
    )
    sent = clock.s(g.sent_ns)
    used = np.zeros(len(g), dtype=bool)
    # The grip detector synchronises the gripper with the hand: its first command matches the
    # hand's initial state and answers no transition. It is neither counted nor spurious.
    sync = 0
    initial = _initial_grab_state(hand.grab[keep], cfg)
    first_transition = trans[0][0] if trans else math.inf
    if len(g) and g.command[0] == initial and sent[0] < first_transition - 0.1:
        used[0] = True
        sync = 1
    matched = 0
    for t, kind in trans:
        for i in range(len(g)):
            if used[i] or g.command[i] != kind:
                continue
            if t - 0.1 <= sent[i] <= t + cfg.grip_match_window_s:
                used[i] = True
                matched += 1
                break
    n_tr = len(trans)
    commands = len(g) - sync
    return GripperReport(
        commands=commands,
        commands_ok=int(np.sum(g.ok[sync:])),
        gesture_transitions=n_tr,
        matched=matched,
        reliability=(commands / n_tr) if n_tr else None,
        matched_fraction=(matched / n_tr) if n_tr else None,
        spurious=int(len(g) - np.sum(used)),
        command_latency_ms=describe((g.sent_ns[sync:] - g.gesture_ns[sync:]) / 1e6),
        actuation_ms=describe((g.done_ns[sync:] - g.sent_ns[sync:]) / 1e6),
        sync_commands=sync,
    )


def _arm(
    arm: str, session: Session, clock: _Clock, cfg: AnalysisConfig
) -> tuple[ArmReport, dict[str, Any]]:
    data = session.arms[arm]  # type: ignore[index]
    hand = session.hands[arm]
    gain, source = _gain(arm, hand, data, clock, cfg)
    tcp_thr = cfg.tcp_onset_mm_s if cfg.tcp_onset_mm_s is not None else cfg.hand_onset_mm_s * gain
    n_hand_on, n_tcp_on, response, detail = _response(hand, data, clock, cfg, tcp_thr)
    windows, per_win, per_trk, err_detail = _errors(data, clock, cfg)
    tt = clock.s(data.telemetry.read_ns)
    settled_s = float(sum(tt[b - 1] - tt[a] for a, b in windows))
    sp = data.setpoints
    latency = (sp.sent_ns - sp.frame_received_ns) / 1e6
    t_sent = clock.s(sp.sent_ns)
    detail.update(err_detail)
    detail.update(response_ms=response, latency_ms=latency)
    rep = ArmReport(
        hand_samples=len(hand),
        gain=gain,
        gain_source=source,
        tcp_onset_mm_s=tcp_thr,
        hand_onsets=n_hand_on,
        tcp_onsets=n_tcp_on,
        response_ms=describe(response),
        settled_windows=len(windows),
        settled_s=settled_s,
        position_error_mm=describe(per_win),
        tracking_error_mm=describe(per_trk),
        latency_ms=describe(latency),
        targets=len(data.targets),
        clamped_fraction=float(np.mean(data.targets.clamped)) if len(data.targets) else None,
        setpoints=len(sp),
        setpoint_rate_hz=m.rate_hz(t_sent),
        setpoint_interval_ms=m.interval_stats(t_sent),
        telemetry=len(data.telemetry),
        telemetry_rate_hz=m.rate_hz(tt),
        telemetry_interval_ms=m.interval_stats(tt),
        gripper=_gripper(hand, data, clock, cfg),
    )
    return rep, detail


def _synchrony(
    session: Session, clock: _Clock, cfg: AnalysisConfig
) -> tuple[SynchronyReport, dict[str, Any]]:
    left, right = session.arms["left"], session.arms["right"]
    _, diff_ns = m.paired_differences(
        left.setpoints.frame_id,
        left.setpoints.sent_ns,
        right.setpoints.frame_id,
        right.setpoints.sent_ns,
    )
    diff_ms = diff_ns / 1e6
    lag: float | None = None
    corr: float | None = None
    detail: dict[str, Any] = {"skew_ms": diff_ms}
    if len(left.telemetry) >= 4 and len(right.telemetry) >= 4:
        lag_s, corr = m.trajectory_lag(
            clock.s(left.telemetry.read_ns),
            left.telemetry.tcp_pose[:, :3] * 1e3,
            clock.s(right.telemetry.read_ns),
            right.telemetry.tcp_pose[:, :3] * 1e3,
            dt_s=cfg.xcorr_dt_s,
            max_lag_s=cfg.xcorr_max_lag_s,
        )
        lag = None if lag_s is None else lag_s * 1e3
        profiles = []  # speed profiles, for the synchrony plot
        for data in (left, right):
            g, v = m.speed_on_grid(
                clock.s(data.telemetry.read_ns),
                data.telemetry.tcp_pose[:, :3] * 1e3,
                dt_s=cfg.xcorr_dt_s,
                half_window_s=cfg.speed_half_window_s,
                max_gap_s=cfg.max_gap_s,
            )
            profiles.append((g, v))
        (gl, vl), (gr, vr) = profiles
        detail.update(speed_left=(gl, vl), speed_right=(gr, vr))
    # A peak at the edge of the search range is no alignment at all.
    meaningful = (
        corr is not None
        and corr >= cfg.xcorr_min_corr
        and lag is not None
        and abs(lag) < cfg.xcorr_max_lag_s * 1e3 - cfg.xcorr_dt_s * 1e3
    )
    return (
        SynchronyReport(
            common_frames=int(diff_ms.size),
            skew_ms=describe(np.abs(diff_ms)),
            signed_skew_mean_ms=float(np.mean(diff_ms)) if diff_ms.size else None,
            lag_ms=lag,
            lag_corr=corr,
            lag_meaningful=meaningful,
        ),
        detail,
    )


def _frames(session: Session, clock: _Clock) -> FramesReport:
    fr = session.frames
    lost, disordered = m.sequence_gaps(fr.frame_id)
    n = len(fr)
    return FramesReport(
        frames=n,
        rate_hz=m.rate_hz(clock.s(fr.received_ns)),
        lost=lost,
        disordered=disordered,
        loss_fraction=(lost / (lost + n)) if n else None,
        interval_ms=m.interval_stats(clock.s(fr.received_ns)),
        device_interval_ms=describe(np.diff(fr.timestamp_us.astype(np.float64)) / 1e3),
    )


def _started(session: Session) -> str | None:
    wall = session.metadata.get("teleop", {}).get("started_wall")
    if wall:
        return wall
    if session.log_start_ns is not None and session.log_start_ns > 10**17:
        return datetime.fromtimestamp(session.log_start_ns / 1e9, tz=UTC).isoformat()
    return None


def analyze(session: Session, config: AnalysisConfig | None = None) -> Report:
    """Compute every metric of a session (see docs/recording.md for the definitions)."""
    cfg = config or AnalysisConfig()
    clock = _Clock(session)
    arms: dict[str, ArmReport] = {}
    details: dict[str, Any] = {"t0_ns": clock.t0}
    for arm in ARM_NAMES:
        arms[arm], details[arm] = _arm(arm, session, clock, cfg)
    sync, sync_detail = _synchrony(session, clock, cfg)
    details["synchrony"] = sync_detail
    notes = list(session.notes)
    if sync.lag_ms is not None and not sync.lag_meaningful:
        notes.append(
            f"inter-arm lag: alignment {sync.lag_corr:.2f} (needs >= {cfg.xcorr_min_corr}, "
            f"peak inside ±{cfg.xcorr_max_lag_s * 1e3:g} ms): the arms' motions are not "
            "alike enough for the lag to mean much"
        )
    safety: dict[str, int] = {}
    for ev in session.safety:
        key = f"{ev.get('from', '?')}->{ev.get('to', '?')}"
        safety[key] = safety.get(key, 0) + 1
    recorder: dict[str, Any] = dict(session.recorder[-1]) if session.recorder else {}
    if recorder and recorder.get("dropped"):
        notes.append(f"the recorder dropped {recorder['dropped']} message(s)")
    return Report(
        path=str(session.path),
        size_bytes=session.size_bytes,
        complete=session.complete,
        truncated=session.truncated,
        notes=notes,
        started=_started(session),
        duration_s=clock.span_s if clock.span_s is not None else session.duration_s,
        counts=dict(session.counts),
        arms=arms,
        synchrony=sync,
        frames=_frames(session, clock),
        recorder=recorder,
        stats_last=dict(session.stats[-1][1]) if session.stats else None,
        safety=safety,
        config=asdict(cfg),
        details=details,
    )


# --------------------------------------------------------------------------------------------
# Text rendering


def _num(v: float | int | None) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, int):
        return str(v)
    a = abs(v)
    if a >= 100:
        return f"{v:.1f}"
    if a >= 1:
        return f"{v:.2f}"
    return f"{v:.3f}"


def _stat_rows(label: str, unit: str, left: Stats, right: Stats) -> list[tuple[str, str, str, str]]:
    def ms(s: Stats) -> str:
        if s.n == 0:
            return "-"
        return f"{_num(s.mean)} ± {_num(s.sd)}"

    def pct(s: Stats) -> str:
        return "-" if s.n == 0 else f"{_num(s.p50)} / {_num(s.p95)} / {_num(s.p99)}"

    def ci(s: Stats) -> str:
        return "-" if s.ci95_low is None else f"[{_num(s.ci95_low)}, {_num(s.ci95_high)}]"

    def rng(s: Stats) -> str:
        return f"n={s.n}" if s.n == 0 else f"{_num(s.min)} .. {_num(s.max)}  n={s.n}"

    return [
        (f"{label}: mean ± SD", unit, ms(left), ms(right)),
        (f"{label}: p50 / p95 / p99", unit, pct(left), pct(right)),
        (f"{label}: 95 % CI of mean", unit, ci(left), ci(right)),
        (f"{label}: min .. max", unit, rng(left), rng(right)),
    ]


def _table(rows: list[tuple[str, str, str, str]]) -> list[str]:
    header = ("metric", "unit", "left", "right")
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(4)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(header, widths, strict=True)).rstrip()]
    lines.append("  ".join("-" * w for w in widths))
    for r in rows:
        lines.append("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())
    return lines


def format_report(report: Report) -> str:
    """A readable text report: session header, a metric / unit / left / right table, the
    session-wide figures, and notes (a truncated file is named at the top)."""
    out: list[str] = []
    if report.truncated:
        out.append(
            f"WARNING: truncated recording: {report.path} (read up to its last complete chunk)"
        )
    out.append(f"session  {report.path}")
    started = report.started or "?"
    out.append(
        f"started  {started}   duration {report.duration_s:.1f} s   "
        f"{report.size_bytes / 1e6:.2f} MB   {'complete' if report.complete else 'no footer'}"
    )
    out.append("")
    la, ra = report.arms["left"], report.arms["right"]
    rows: list[tuple[str, str, str, str]] = []
    rows += _stat_rows("response time", "ms", la.response_ms, ra.response_ms)
    rows.append(("  onsets paired (hand / TCP)", "", _pair(la), _pair(ra)))
    rows.append(("  TCP onset threshold (gain)", "mm/s", _thr(la), _thr(ra)))
    rows += _stat_rows("position error", "mm", la.position_error_mm, ra.position_error_mm)
    rows.append(
        (
            "  settled windows (total s)",
            "",
            f"{la.settled_windows} ({la.settled_s:.1f} s)",
            f"{ra.settled_windows} ({ra.settled_s:.1f} s)",
        )
    )
    rows += _stat_rows("servo tracking error", "mm", la.tracking_error_mm, ra.tracking_error_mm)
    rows += _stat_rows("control-loop latency", "ms", la.latency_ms, ra.latency_ms)
    rows.append(("set-point rate", "Hz", _num(la.setpoint_rate_hz), _num(ra.setpoint_rate_hz)))
    rows.append(
        (
            "set-point interval p50 / p99",
            "ms",
            _p(la.setpoint_interval_ms),
            _p(ra.setpoint_interval_ms),
        )
    )
    rows.append(("telemetry rate", "Hz", _num(la.telemetry_rate_hz), _num(ra.telemetry_rate_hz)))
    rows.append(
        (
            "telemetry interval p50 / p99",
            "ms",
            _p(la.telemetry_interval_ms),
            _p(ra.telemetry_interval_ms),
        )
    )
    rows.append(("targets clamped", "%", _pct(la.clamped_fraction), _pct(ra.clamped_fraction)))
    lg, rg = la.gripper, ra.gripper
    rows.append(
        (
            "gripper: commands / gesture transitions",
            "",
            _grip_counts(lg),
            _grip_counts(rg),
        )
    )
    rows.append(("gripper: detection reliability", "%", _pct(lg.reliability), _pct(rg.reliability)))
    rows.append(
        (
            "gripper: transitions matched (spurious)",
            "%",
            f"{_pct(lg.matched_fraction)} ({lg.spurious})",
            f"{_pct(rg.matched_fraction)} ({rg.spurious})",
        )
    )
    rows.append(
        (
            "gripper: command latency mean (p95)",
            "ms",
            _mp(lg.command_latency_ms),
            _mp(rg.command_latency_ms),
        )
    )
    rows.append(("gripper: actuation mean (p95)", "ms", _mp(lg.actuation_ms), _mp(rg.actuation_ms)))
    out += _table(rows)
    out.append("")
    s = report.synchrony
    out.append(
        f"inter-arm skew (same frame, |right - left|): p50 {_num(s.skew_ms.p50)} ms, "
        f"p99 {_num(s.skew_ms.p99)} ms, max {_num(s.skew_ms.max)} ms over {s.common_frames} frames"
        f"; signed mean {_num(s.signed_skew_mean_ms)} ms"
    )
    lag_note = "" if s.lag_meaningful else "  (low correlation: not meaningful)"
    out.append(
        f"inter-arm lag (TCP trajectory alignment, + = right lags): {_num(s.lag_ms)} ms, "
        f"peak r = {_num(s.lag_corr)}{lag_note}"
    )
    f = report.frames
    out.append(
        f"frames: {f.frames} at {_num(f.rate_hz)} Hz, lost {f.lost} ({_pct(f.loss_fraction)} %), "
        f"out of order {f.disordered}, interval p50 {_num(f.interval_ms.p50)} ms, "
        f"SD {_num(f.interval_ms.sd)} ms, p99 {_num(f.interval_ms.p99)} ms"
    )
    if report.recorder:
        r = report.recorder
        out.append(
            f"recorder: written {r.get('written', '?')}, dropped {r.get('dropped', '?')}, "
            f"failed {r.get('failed', '?')}, queue high water {r.get('queue_high_water', '?')}"
        )
    if report.safety:
        items = ", ".join(f"{k} x{v}" for k, v in sorted(report.safety.items()))
        out.append(f"safety transitions: {items}")
    if report.notes:
        out.append("")
        out.append("notes:")
        out += [f"  - {n}" for n in report.notes]
    return "\n".join(out) + "\n"


def _grip_counts(g: GripperReport) -> str:
    sync = f" (+{g.sync_commands} sync)" if g.sync_commands else ""
    return f"{g.commands} / {g.gesture_transitions}{sync}"


def _pair(a: ArmReport) -> str:
    return f"{a.response_ms.n} of {a.hand_onsets} / {a.tcp_onsets}"


def _thr(a: ArmReport) -> str:
    return f"{_num(a.tcp_onset_mm_s)} (gain {_num(a.gain)})"


def _p(s: Stats) -> str:
    return "-" if s.n == 0 else f"{_num(s.p50)} / {_num(s.p99)}"


def _mp(s: Stats) -> str:
    return "-" if s.n == 0 else f"{_num(s.mean)} ({_num(s.p95)})"


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100.0 * v:.1f}"
