"""PNG plots of a :class:`~teleop.toolkit.report.Report` (optional extra ``teleop[plots]``).

matplotlib is imported lazily, only when plots are asked for; without it
:func:`write_plots` raises :class:`PlotsUnavailableError` saying how to install it. Figures are
drawn on the Agg canvas through ``matplotlib.figure.Figure`` (no pyplot, no global state, no
display needed).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from teleop.errors import TeleopError
from teleop.toolkit.report import Report

__all__ = ["PlotsUnavailableError", "plots_available", "require_matplotlib", "write_plots"]

_COLOURS = {"left": "tab:blue", "right": "tab:orange"}
INSTALL_HINT = "pip install 'teleop[plots]' (or: pip install matplotlib)"


class PlotsUnavailableError(TeleopError):
    """matplotlib, needed for ``--plots``, is not installed."""


def plots_available() -> bool:
    """True when matplotlib can be imported."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def require_matplotlib() -> None:
    """Raise PlotsUnavailableError when matplotlib is missing."""
    if not plots_available():
        raise PlotsUnavailableError(
            f"plots need matplotlib, which is not installed: {INSTALL_HINT}"
        )


def _figure(**kwargs: Any) -> Any:
    require_matplotlib()
    from matplotlib.figure import Figure

    return Figure(**kwargs)


def _response_histogram(report: Report, out: Path) -> Path:
    fig = _figure(figsize=(7, 4), layout="constrained")
    ax = fig.add_subplot()
    data = [np.asarray(report.details.get(a, {}).get("response_ms", [])) for a in ("left", "right")]
    allv = np.concatenate(data) if any(d.size for d in data) else np.empty(0)
    bins = np.histogram_bin_edges(allv, bins="auto") if allv.size else 10
    for arm, values in zip(("left", "right"), data, strict=True):
        st = report.arms[arm].response_ms
        label = f"{arm} (n={st.n}, mean {st.mean:.1f} ms)" if st.mean is not None else arm
        ax.hist(values, bins=bins, alpha=0.6, color=_COLOURS[arm], label=label)
    ax.set_xlabel("response time, hand onset → TCP onset (ms)")
    ax.set_ylabel("count")
    ax.set_title("Response time")
    ax.legend()
    path = out / "response_time_hist.png"
    fig.savefig(path, dpi=120)
    return path


def _latency_cdf(report: Report, out: Path) -> Path:
    fig = _figure(figsize=(7, 4), layout="constrained")
    ax = fig.add_subplot()
    for arm in ("left", "right"):
        v = np.sort(np.asarray(report.details.get(arm, {}).get("latency_ms", []), dtype=float))
        if v.size:
            ax.plot(
                v, np.arange(1, v.size + 1) / v.size, color=_COLOURS[arm], label=f"{arm} latency"
            )
    skew = np.sort(np.abs(np.asarray(report.details.get("synchrony", {}).get("skew_ms", []))))
    if skew.size:
        ax.plot(
            skew,
            np.arange(1, skew.size + 1) / skew.size,
            color="tab:green",
            ls="--",
            label="inter-arm |skew|",
        )
    ax.set_xscale("log")
    ax.set_xlabel("ms (log scale)")
    ax.set_ylabel("fraction ≤ x")
    ax.set_title("Control-loop latency (frame received → set-point sent) and inter-arm skew")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="lower right")
    path = out / "latency_cdf.png"
    fig.savefig(path, dpi=120)
    return path


def _error_map(report: Report, out: Path) -> Path:
    fig = _figure(figsize=(10, 4.5), layout="constrained")
    axes = fig.subplots(1, 2)
    for ax, arm in zip(axes, ("left", "right"), strict=True):
        d = report.details.get(arm, {})
        xy = np.asarray(d.get("xy_mm", np.empty((0, 2))))
        err = np.asarray(d.get("error_mm", np.empty(0)))
        if err.size:
            sc = ax.scatter(xy[:, 0], xy[:, 1], c=err, s=6, cmap="viridis")
            fig.colorbar(sc, ax=ax, label="error (mm)")
        ax.set_title(f"{arm}: settled positional error")
        ax.set_xlabel("TCP x (mm, base frame)")
        ax.set_ylabel("TCP y (mm, base frame)")
        ax.set_aspect("equal", adjustable="datalim")
    path = out / "error_map.png"
    fig.savefig(path, dpi=120)
    return path


def _synchrony(report: Report, out: Path) -> Path:
    fig = _figure(figsize=(10, 5), layout="constrained")
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    sync = report.details.get("synchrony", {})
    lag_ms = report.synchrony.lag_ms
    for arm in ("left", "right"):
        prof = sync.get(f"speed_{arm}")
        if prof is None:
            continue
        g, v = prof
        ax1.plot(g, v, color=_COLOURS[arm], lw=0.8, label=arm)
        shift = (lag_ms or 0.0) / 1e3 if arm == "right" else 0.0
        ax2.plot(np.asarray(g) - shift, v, color=_COLOURS[arm], lw=0.8, label=arm)
    ax1.set_ylabel("TCP speed (mm/s)")
    ax1.set_title("TCP speed profiles of both arms")
    ax1.legend(loc="upper right")
    lag_txt = "-" if lag_ms is None else f"{lag_ms:.1f} ms"
    corr = report.synchrony.lag_corr
    ax2.set_title(f"right shifted by the measured lag {lag_txt} (peak r = {corr or 0:.2f})")
    ax2.set_xlabel("session time (s)")
    ax2.set_ylabel("TCP speed (mm/s)")
    path = out / "synchrony.png"
    fig.savefig(path, dpi=120)
    return path


def write_plots(report: Report, directory: Path) -> list[Path]:
    """Write response_time_hist.png, latency_cdf.png, error_map.png and synchrony.png.

    Raises PlotsUnavailableError without matplotlib, TeleopError when ``directory`` cannot
    be created.
    """
    require_matplotlib()
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise TeleopError(f"cannot create plot directory {directory}: {exc}") from exc
    return [
        _response_histogram(report, directory),
        _latency_cdf(report, directory),
        _error_map(report, directory),
        _synchrony(report, directory),
    ]
