"""Helpers shared by the benchmarks: sample summaries, result rows, process CPU and memory,
and the event-loop lag probe.

Rows follow ``bench/__main__.py``: ``{"name", "value", "unit", "goal", "ok"}`` with ``ok`` True,
False, or None when there is no goal (or no data) to judge.
"""

from __future__ import annotations

import asyncio
import gc
import math
import os
import random
import sys
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

Row = dict[str, object]

_CLK_TCK = os.sysconf("SC_CLK_TCK")
_PAGE = os.sysconf("SC_PAGE_SIZE")


def progress(message: str) -> None:
    """One progress line on stderr (the table goes to stdout)."""
    print(f"bench: {message}", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class Summary:
    """Percentiles of a sample (linear interpolation between order statistics, as numpy's
    default); every field is NaN for an empty sample."""

    n: int
    p50: float
    p99: float
    max: float
    mean: float


def summarize(values: Iterable[float]) -> Summary:
    """p50, p99, max and mean of the finite values (NaN and inf are left out)."""
    a = np.asarray(list(values), dtype=np.float64).ravel()
    a = a[np.isfinite(a)]
    if a.size == 0:
        nan = math.nan
        return Summary(0, nan, nan, nan, nan)
    p50, p99 = (float(v) for v in np.percentile(a, [50.0, 99.0]))
    return Summary(int(a.size), p50, p99, float(a.max()), float(a.mean()))


def row(
    name: str,
    value: float | int | str | None,
    unit: str,
    *,
    le: float | None = None,
    ge: float | None = None,
    goal: str | None = None,
    digits: int = 3,
) -> Row:
    """A result row. ``le``/``ge`` state the goal (value <= le / value >= ge) and judge it;
    ``goal`` overrides the goal text. A missing or NaN value is reported as None, not judged."""
    v: float | int | str | None = value
    if isinstance(v, float):
        v = round(v, digits) if math.isfinite(v) else None
    text = goal or ""
    ok: bool | None = None
    if le is not None:
        text = goal or f"<= {le:g} {unit}"
        ok = None if v is None or isinstance(v, str) else float(v) <= le
    elif ge is not None:
        text = goal or f">= {ge:g} {unit}"
        ok = None if v is None or isinstance(v, str) else float(v) >= ge
    return {"name": name, "value": v, "unit": unit, "goal": text, "ok": ok}


def ratio(a: float, b: float) -> float:
    """``a / b``, NaN when either is missing or ``b`` is not positive."""
    if not (math.isfinite(a) and math.isfinite(b)) or b <= 0:
        return math.nan
    return a / b


# -- processes ------------------------------------------------------------------------------


def cpu_seconds(pid: int | str = "self") -> float:
    """User + system CPU time of a whole process (all threads) from ``/proc/<pid>/stat``, s."""
    text = Path(f"/proc/{pid}/stat").read_text()
    fields = text[text.rindex(")") + 2 :].split()
    # After the command name: state is field 3, utime field 14, stime field 15 (1-based).
    return (int(fields[11]) + int(fields[12])) / _CLK_TCK


def rss_bytes(pid: int | str = "self") -> int:
    """Resident set size of a process from ``/proc/<pid>/statm``, bytes."""
    return int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * _PAGE


def thread_cpu_seconds() -> dict[int, float]:
    """CPU time of each thread of this process (``/proc/self/task``), by native thread id, s."""
    out: dict[int, float] = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            out[int(tid)] = cpu_seconds(f"self/task/{tid}")
        except (OSError, ValueError, IndexError):
            continue  # the thread ended meanwhile
    return out


def thread_group(native_id: int) -> str:
    """A label for one of this process's threads: the event loop (main thread), the arm
    writers, the recorder, other Python threads, or native (threads Python did not start:
    ur_rtde's receive threads)."""
    if native_id == threading.main_thread().native_id:
        return "event loop"
    for thread in threading.enumerate():
        if thread.native_id == native_id:
            if thread.name.startswith("arm-"):
                return "arm writers"
            if thread.name.startswith("teleop-recorder"):
                return "recorder"
            return "other Python threads"
    return "native (ur_rtde)"


class ThreadCpuMeter:
    """CPU use per thread group of this process over a window, in % of one core."""

    def __init__(self) -> None:
        self._t0 = time.monotonic()
        self._c0 = thread_cpu_seconds()

    def percent(self) -> dict[str, float]:
        """% of one core per :func:`thread_group` since construction (threads that started
        during the window count from zero)."""
        wall = time.monotonic() - self._t0
        out: dict[str, float] = {}
        for tid, c in thread_cpu_seconds().items():
            group = thread_group(tid)
            out[group] = out.get(group, 0.0) + 100.0 * (c - self._c0.get(tid, 0.0)) / wall
        return out


class CpuMeter:
    """CPU use of a set of processes over a window, in % of one core."""

    def __init__(self, pids: Sequence[int | str]) -> None:
        self.pids = list(pids)
        self._t0 = time.monotonic()
        self._c0 = [cpu_seconds(p) for p in self.pids]

    def percent(self) -> list[float]:
        """% of one core of each process since construction."""
        wall = time.monotonic() - self._t0
        return [
            100.0 * (cpu_seconds(p) - c0) / wall if wall > 0 else math.nan
            for p, c0 in zip(self.pids, self._c0, strict=True)
        ]


def load_average() -> tuple[float, float, float]:
    """The 1, 5 and 15 minute load averages."""
    return os.getloadavg()


def machine() -> dict[str, str]:
    """nproc, CPU model and Python version, for the report."""
    model = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "nproc": str(os.cpu_count()),
        "cpu": model,
        "python": sys.version.split()[0],
    }


# -- event-loop lag -------------------------------------------------------------------------


async def loop_lag_ms(duration_s: float, interval_s: float = 0.001) -> list[float]:
    """Lateness of ``asyncio.sleep(interval_s)`` in the running loop, repeated for
    ``duration_s``: per sleep, the elapsed ``perf_counter`` time minus ``interval_s``, ms.

    It includes the loop's timer granularity (the selector waits in whole milliseconds), so
    an idle loop does not measure zero; compare against :func:`loop_lag_ms` on an idle loop.
    """
    out: list[float] = []
    target_ns = int(interval_s * 1e9)
    end = time.perf_counter_ns() + int(duration_s * 1e9)
    while True:
        t0 = time.perf_counter_ns()
        if t0 >= end:
            break
        await asyncio.sleep(interval_s)
        out.append((time.perf_counter_ns() - t0 - target_ns) / 1e6)
    return out


async def loop_wake_lag_ms(duration_s: float, interval_s: float = 0.002) -> list[float]:
    """How long a callback posted from another thread waits before the running loop runs
    it, ms: a probe thread posts one ``call_soon_threadsafe`` every ``interval_s`` (with a
    random phase) stamped with ``perf_counter_ns``, and the callback takes the difference.

    This is the delay every I/O event (a tracking frame, a writer's report) sees before the
    loop gets to it. Unlike :func:`loop_lag_ms` it does not depend on the loop's timer
    resolution (uvloop's timers work in whole milliseconds), so an idle loop measures tens of
    microseconds.
    """
    loop = asyncio.get_running_loop()
    out: list[float] = []
    stop = threading.Event()

    def arrived(posted_ns: int) -> None:
        out.append((time.perf_counter_ns() - posted_ns) / 1e6)

    def probe() -> None:
        rng = random.Random(1)
        while not stop.wait(interval_s * (0.5 + rng.random())):
            try:
                loop.call_soon_threadsafe(arrived, time.perf_counter_ns())
            except RuntimeError:  # the loop closed
                return

    thread = threading.Thread(target=probe, name="bench-wake-probe", daemon=True)
    thread.start()
    try:
        await asyncio.sleep(duration_s)
    finally:
        stop.set()
        await asyncio.to_thread(thread.join, 1.0)
    return out


class GcMonitor:
    """Durations of the cyclic garbage collector's passes while active, per generation, ms.

    ``start()`` adds a ``gc.callbacks`` hook, ``stop()`` removes it. A pass holds the GIL:
    while it runs neither the event loop nor the writer threads execute Python code.
    """

    def __init__(self) -> None:
        self.pauses_ms: dict[int, list[float]] = {0: [], 1: [], 2: []}
        self._t0 = 0

    def _hook(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self._t0 = time.perf_counter_ns()
        else:
            self.pauses_ms.setdefault(info["generation"], []).append(
                (time.perf_counter_ns() - self._t0) / 1e6
            )

    def start(self) -> None:
        gc.callbacks.append(self._hook)

    def stop(self) -> None:
        if self._hook in gc.callbacks:
            gc.callbacks.remove(self._hook)
