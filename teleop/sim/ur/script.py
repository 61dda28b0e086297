"""Recognise URScript programs arriving on the secondary/real-time script port (30003).

The simulator has no URScript interpreter. It recognises the ur_rtde control script
(``def rtde_control():`` ... ``end``) and emulates its register protocol; any other program is
logged and ignored, except a program whose statements are all ``protective_stop()`` (what a
client sends when it must stop the arm without its RTDE link, see
`teleop.arms.ur.URDriver.fallback_protective_stop`), which raises a protective stop as the
URScript function does. The register offsets (0, or 24 with FLAG_UPPER_RANGE_REGISTERS) are read
from the lines ``global reg_offset_int = ...`` / ``global reg_offset_float = ...``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

_DEF = re.compile(r"^def\s+([A-Za-z_][A-Za-z0-9_]*)\s*\(\s*\)\s*:\s*$")
_OFFSET = re.compile(r"global\s+reg_offset_(int|float)\s*=\s*(-?\d+)?")
_INT = re.compile(r"^\s*(-?\d+)")


@dataclass(frozen=True, slots=True)
class Program:
    """One complete top-level program received on the script port."""

    name: str
    text: str
    reg_offset_int: int
    reg_offset_float: int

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
                programs.append(
                    Program(self._name, "\n".join(self._lines) + "\n", offset_int, offset_float)
                )
                self._lines = None
        return programs, stray
