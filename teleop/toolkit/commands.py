"""Dense command streams for the command → TCP delay: the UR controller simulator's record.

A session records one ``/<arm>/setpoint`` per target: the *first* servo set-point sent for it,
so at the frame rate (60-120 Hz) while the writer streams at 500 Hz. The UR controller
simulator run with ``--record FILE`` (``teleop sim ur --record FILE``) writes every command it
receives as a JSON line (:mod:`teleop.sim.ur.record`); its servoL lines are the whole stream,
stamped ``t_ns`` (``time.monotonic_ns()`` when the package arrived at the controller). On the
machine that recorded the session that is the session's own clock, so the stream can stand in
for ``/<arm>/setpoint`` (``teleop analyze --commands left=FILE``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from teleop.errors import RecordingError

__all__ = ["CommandStream", "load_controller_record"]


@dataclass(frozen=True)
class CommandStream:
    """Servo set-points as the controller received them: arrival times and poses."""

    source: str
    t_ns: NDArray[np.int64]
    pose: NDArray[np.float64]  # (N, 6), metres and rotation vector

    def __len__(self) -> int:
        return int(self.t_ns.size)


def load_controller_record(path: Path | str) -> CommandStream:
    """The servoL set-points of a controller simulator's ``--record`` file, in arrival order.

    Lines that are not JSON, not servoL commands or carry no full pose are skipped. Raises
    RecordingError when the file cannot be read or holds no servoL set-point.
    """
    p = Path(path)
    times: list[int] = []
    poses: list[list[float]] = []
    try:
        with p.open("r", encoding="utf-8", errors="replace") as f:
            for line in f:
                try:
                    rec = json.loads(line)
                except ValueError:
                    continue
                if not isinstance(rec, dict) or rec.get("cmd") != "servoL":
                    continue
                pose = rec.get("pose")
                t = rec.get("t_ns")
                if not isinstance(t, int) or not isinstance(pose, list) or len(pose) != 6:
                    continue
                if not all(isinstance(v, int | float) for v in pose):
                    continue
                times.append(t)
                poses.append([float(v) for v in pose])
    except OSError as exc:
        raise RecordingError(f"cannot read command record {p}: {exc.strerror or exc}") from exc
    if not times:
        raise RecordingError(f"command record {p} holds no servoL set-point")
    t_arr = np.asarray(times, dtype=np.int64)
    order = np.argsort(t_arr, kind="stable")
    return CommandStream(
        source=str(p),
        t_ns=t_arr[order],
        pose=np.asarray(poses, dtype=np.float64).reshape(-1, 6)[order],
    )
