"""A Robotiq gripper (Hand-E / 2F) as the URCap's ASCII socket on port 63352 presents it.

Protocol: one command per line. ``SET VAR value [VAR value ...]`` answers exactly ``ack``
(no newline); ``GET VAR`` answers ``VAR value\\n``. Variables: ACT (activate), GTO (go to),
ATR/ADR (automatic release), FOR (force), SPE (speed), POS (position; SET = request, GET =
actual), PRE (echo of the request), STA (0 reset, 1 activating, 3 active), OBJ (0 moving,
1 object while opening, 2 object while closing, 3 at the requested position), FLT (fault).

The model is time-based: ``now`` (s) is passed in, so it is deterministic. Motion runs at a
rate set by SPE over the 3..228 span (full stroke ~0.4 s at SPE 255). An object can be placed
at a position (``object_at``): a close stops there with OBJ 2.
"""

from __future__ import annotations

from dataclasses import dataclass

POS_MIN = 3
POS_MAX = 228
ACTIVATION_S = 0.2
_MIN_RATE = 100.0  # counts/s at SPE 0
_MAX_RATE = 560.0  # counts/s at SPE 255


@dataclass(slots=True)
class RobotiqGripperModel:
    """State of one simulated gripper."""

    act: int = 0
    gto: int = 0
    atr: int = 0
    adr: int = 0
    force: int = 0
    speed: int = 0
    request: int = 0
    flt: int = 0
    position: float = float(POS_MIN)
    object_at: int | None = None
    _activate_since: float | None = None
    _moving: bool = False
    _obj: int = 0
    _last: float = 0.0
    _active: bool = False

    def _status(self, now: float) -> int:
        if self.act == 0:
            return 0
        if self._active:
            return 3
        if self._activate_since is not None and now - self._activate_since >= ACTIVATION_S:
            self._active = True
            self._obj = 3
            return 3
        return 1

    def update(self, now: float) -> None:
        """Advance the motion to ``now``."""
        elapsed = max(0.0, now - self._last)
        self._last = now
        if self._status(now) != 3 or not self._moving:
            return
        rate = _MIN_RATE + (_MAX_RATE - _MIN_RATE) * self.speed / 255.0
        goal = float(min(max(self.request, POS_MIN), POS_MAX))
        closing = goal > self.position
        stop_at: float | None = None
        if closing and self.object_at is not None and self.position <= self.object_at < goal:
            stop_at = float(self.object_at)
        end = stop_at if stop_at is not None else goal
        step = rate * elapsed
        if abs(end - self.position) <= step:
            self.position = end
            self._moving = False
            self._obj = 2 if stop_at is not None else 3
        else:
            self.position += step if end > self.position else -step

    def handle(self, line: str, now: float) -> str:
        """Answer one command line (without its newline)."""
        self.update(now)
        words = line.strip().split()
        if not words:
            return ""
        verb = words[0].upper()
        if verb == "GET" and len(words) == 2:
            return f"{words[1].upper()} {self._get(words[1].upper(), now)}\n"
        if verb == "SET" and len(words) >= 3 and len(words) % 2 == 1:
            values: dict[str, int] = {}
            for name, raw in zip(words[1::2], words[2::2], strict=True):
                try:
                    values[name.upper()] = max(0, min(255, int(raw)))
                except ValueError:
                    return "?"
            self._set(values, now)
            return "ack"
        return "?"

    def _get(self, name: str, now: float) -> int:
        if name == "STA":
            return self._status(now)
        if name == "OBJ":
            if self._status(now) != 3:
                return 0
            return 0 if self._moving else self._obj
        if name == "POS":
            return int(round(self.position))
        if name == "PRE":
            return self.request
        values = {
            "ACT": self.act,
            "GTO": self.gto,
            "ATR": self.atr,
            "ADR": self.adr,
            "FOR": self.force,
            "SPE": self.speed,
            "FLT": self.flt,
        }
        return values.get(name, 0)

    def _set(self, values: dict[str, int], now: float) -> None:
        if "ACT" in values:
            act = 1 if values["ACT"] else 0
            if act and not self.act:
                self._activate_since = now
            if not act:
                self._active = False
                self._activate_since = None
                self._moving = False
                self._obj = 0
            self.act = act
        self.atr = values.get("ATR", self.atr)
        self.adr = values.get("ADR", self.adr)
        self.force = values.get("FOR", self.force)
        self.speed = values.get("SPE", self.speed)
        if "POS" in values:
            self.request = values["POS"]
        if "GTO" in values:
            self.gto = 1 if values["GTO"] else 0
        if self.gto and ("GTO" in values or "POS" in values) and self._status(now) == 3:
            self._moving = True
            self._obj = 0
