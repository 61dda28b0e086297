"""Recognise URScript programs arriving on the secondary/real-time script port (30003).

The simulator has no URScript interpreter. It recognises the ur_rtde control script
(``def rtde_control():`` ... ``end``) and emulates its register protocol; any other program is
not interpreted, except a program whose statements are all ``protective_stop()`` (what a
client sends when it must stop the arm without its RTDE link, see
`teleop.arms.ur.URDriver.fallback_protective_stop`), which raises a protective stop as the
URScript function does, and a program made only of register writes, digital output sets,
``textmsg``/``sleep``/``sync``/``popup`` (what ``sendCustomScriptFunction`` wraps around a
simple body), which the simulator runs. A control script carries the path ur_rtde injects
into ``exec_move_path()`` for ``movePath`` and the path forms of moveL/moveJ; it is parsed
into :class:`Waypoint` entries. The register offsets (0, or 24 with
FLAG_UPPER_RANGE_REGISTERS) are read from the lines ``global reg_offset_int = ...`` /
``global reg_offset_float = ...``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

_DEF = re.compile(r"^def\s+([A-Za-z_][A-Za-z0-9_]*)\s*\(\s*\)\s*:\s*$")
_OFFSET = re.compile(r"global\s+reg_offset_(int|float)\s*=\s*(-?\d+)?")
_INT = re.compile(r"^\s*(-?\d+)")
_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
# One waypoint as ur_rtde's Path::toScriptCode writes it into exec_move_path():
# ``movel(p[x,y,z,rx,ry,rz],a=1.2,v=0.25,r=0)`` (``p`` for a pose, none for joints).
_WAYPOINT = re.compile(
    rf"^(movej|movel|movep)\((p?)\[((?:\s*{_NUMBER}\s*,){{5}}\s*{_NUMBER}\s*)\]\s*,"
    rf"\s*a\s*=\s*({_NUMBER})\s*,\s*v\s*=\s*({_NUMBER})\s*,\s*r\s*=\s*({_NUMBER})\s*\)$"
)
_PROGRESS = re.compile(r"^signal_async_progress\(\s*(\d+)\s*\)$")
_BOOL = {"true": True, "false": False, "1": True, "0": False}
# The statements of a custom program the simulator can run (everything else: a script error).
_REGISTER_WRITE = re.compile(
    rf"^write_output_(integer|float)_register\(\s*(\d+)\s*(?:\+\s*(\d+)\s*)?,\s*({_NUMBER})\s*\)$"
)
_DIGITAL_OUT = re.compile(
    r"^set_(standard|configurable|tool)_digital_out\(\s*(\d+)\s*,\s*(True|False|true|false|0|1)\s*\)$"
)
_HARMLESS = re.compile(r"^(textmsg\(.*\)|sync\(\)|sleep\(\s*" + _NUMBER + r"\s*\)|popup\(.*\))$")


@dataclass(frozen=True, slots=True)
class Waypoint:
    """One entry of a path injected into the control script (``movePath`` / path moves)."""

    kind: str  # "movej", "movel" or "movep"
    is_pose: bool  # a pose p[...] (else joints)
    values: tuple[float, ...]  # six numbers
    accel: float
    speed: float
    blend: float


@dataclass(frozen=True, slots=True)
class Effect:
    """One statement of a custom program the simulator runs when the program arrives."""

    kind: str  # "int_register", "float_register", "digital_out"
    target: str  # register index or output group ("standard", "configurable", "tool")
    index: int
    value: float


@dataclass(frozen=True, slots=True)
class Program:
    """One complete top-level program received on the script port."""

    name: str
    text: str
    reg_offset_int: int
    reg_offset_float: int
    # The path injected into ``exec_move_path()`` of a control script (empty otherwise).
    path: tuple[Waypoint, ...] = ()
    # For any other program: what it does, when every statement is one the simulator runs;
    # None when a statement is outside that subset (``unsupported`` names the first one).
    effects: tuple[Effect, ...] | None = None
    unsupported: str = field(default="")

    @property
    def is_rtde_control(self) -> bool:
        """True for ur_rtde's control script, whose register protocol the simulator runs."""
        return self.name == "rtde_control"

    @property
    def is_protective_stop(self) -> bool:
        """True for a program that only calls ``protective_stop()`` (comments aside)."""
        body = [line.split("#", 1)[0].strip() for line in self.text.splitlines()[1:-1]]
        statements = [line for line in body if line]
        return bool(statements) and all(line == "protective_stop()" for line in statements)


def _move_path(lines: list[str]) -> tuple[Waypoint, ...]:
    """The waypoints written into ``def exec_move_path():`` (nothing when it has none)."""
    waypoints: list[Waypoint] = []
    inside = False
    for raw in lines:
        line = raw.split("#", 1)[0].strip()
        if not inside:
            inside = line.startswith("def exec_move_path(")
            continue
        if line == "end":
            break
        match = _WAYPOINT.match(line.replace(" ", ""))
        if match:
            kind, pose_flag, numbers, accel, speed, blend = match.groups()
            values = tuple(float(v) for v in numbers.split(","))
            waypoints.append(
                Waypoint(kind, pose_flag == "p", values, float(accel), float(speed), float(blend))
            )
    return tuple(waypoints)


def _effects(lines: list[str]) -> tuple[tuple[Effect, ...] | None, str]:
    """The statements of a custom program if all are in the simulated subset."""
    effects: list[Effect] = []
    for raw in lines[1:-1]:
        line = raw.split("#", 1)[0].strip()
        if not line or _HARMLESS.match(line) or _PROGRESS.match(line):
            continue
        match = _REGISTER_WRITE.match(line)
        if match:
            kind, index, offset, value = match.groups()
            register = int(index) + (int(offset) if offset else 0)
            name = "int_register" if kind == "integer" else "float_register"
            effects.append(Effect(name, "", register, float(value)))
            continue
        match = _DIGITAL_OUT.match(line)
        if match:
            group, index, value = match.groups()
            effects.append(Effect("digital_out", group, int(index), float(_BOOL[value.lower()])))
            continue
        return None, line
    return tuple(effects), ""


def _offsets(lines: list[str]) -> tuple[int, int]:
    found = {"int": 0, "float": 0}
    for index, line in enumerate(lines):
        match = _OFFSET.search(line)
        if not match:
            continue
        kind, value = match.group(1), match.group(2)
        if value is None and index + 1 < len(lines):
            # Offset injected on the following line.
            nxt = _INT.match(lines[index + 1])
            value = nxt.group(1) if nxt else None
        if value is not None:
            found[kind] = int(value)
    return found["int"], found["float"]


class ScriptAssembler:
    """Accumulates bytes from one script connection and yields complete programs.

    A program starts at a line ``def name():`` in column 0 and ends at the next line that is
    exactly ``end`` in column 0. Text outside a program (one-line script commands) is returned
    separately so the caller can log it.
    """

    def __init__(self) -> None:
        self._pending = ""
        self._lines: list[str] | None = None
        self._name = ""

    def feed(self, data: bytes) -> tuple[list[Program], list[str]]:
        """Add received bytes; return (complete programs, stray top-level lines)."""
        self._pending += data.decode("utf-8", errors="replace")
        programs: list[Program] = []
        stray: list[str] = []
        while "\n" in self._pending:
            line, self._pending = self._pending.split("\n", 1)
            line = line.rstrip("\r")
            if self._lines is None:
                match = _DEF.match(line)
                if match:
                    self._lines = [line]
                    self._name = match.group(1)
                elif line.strip():
                    stray.append(line.strip())
                continue
            self._lines.append(line)
            if line.rstrip() == "end":
                offset_int, offset_float = _offsets(self._lines)
                text = "\n".join(self._lines) + "\n"
                if self._name == "rtde_control":
                    program = Program(
                        self._name, text, offset_int, offset_float, _move_path(self._lines)
                    )
                else:
                    effects, unsupported = _effects(self._lines)
                    program = Program(
                        self._name, text, offset_int, offset_float, (), effects, unsupported
                    )
                programs.append(program)
                self._lines = None
        return programs, stray
