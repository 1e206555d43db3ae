"""PNG figures of a campaign: histograms of the metrics, scatter against x1(0).

Same conventions as :mod:`fxtgen.report.plots` (Agg canvas, default style, the one PNG metadata
'Software: fxtgen', atomic writes): the same results give byte-identical files.
"""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib.style
import numpy as np

from fxtgen.report.plots import _figure, _mathname, _save, _text

#: (column, axis label) of the histogrammed metrics.
HISTOGRAMS = (
    ("settling_time", "settling time of zeta (s)"),
    ("output_settling_time", "output settling time (s), |y - y_d| < 1e-3"),
    ("peak_u", "peak |u|"),
    ("tv_u", "total variation of u"),
)
SCATTERS = (("settling_time", "settling time (s)"), ("peak_u", "peak |u|"))
#: how a scenario ended, as drawn in the scatter plots: (mask, marker, colour, legend)
OUTCOMES = (
    ("clean", "o", "C0", "completed, constraint held"),
    ("violation", "^", "C1", "constraint violated (fallback)"),
    ("fault", "x", "C3", "fault (stopped)"),
)


def plot_files(error_key: str | None = "err_after_10") -> list[str]:
    """The names :func:`plot_campaign` may write (so that a command can check them first)."""
    keys = [k for k, _ in HISTOGRAMS] + ([error_key] if error_key else [])
    return [f"hist_{k}.png" for k in keys] + [f"scatter_{k}.png" for k, _ in SCATTERS]


def plot_campaign(
    cols: dict[str, np.ndarray],
    outdir: str | os.PathLike,
    first_state: str,
    error_key: str | None = "err_after_10",
    name_of: str = "campaign",
    unit: str = "",
) -> list[Path]:
    """hist_<metric>.png of settling time, peak |u|, TV(u) and ``error_key`` (err_after_<T>),
    and scatter_<metric>.png of settling time and peak |u| against x1(0) (``unit``: its unit),
    every scenario drawn by how it ended (:data:`OUTCOMES`; one without a value, e.g. never
    settled, in a band above the data). ``name_of``: the spec's name, for the titles."""
    outdir, paths = Path(outdir), []
    x0 = cols[f"x0_{first_state}"]
    hists = list(HISTOGRAMS)
    if error_key:
        hists.append((error_key, f"max |y - y_d|, t >= {error_key.rsplit('_', 1)[1]} s"))
    with matplotlib.style.context("default"):
        for key, label in (h for h in hists if h[0] in cols):
            paths.append(
                _histogram(np.asarray(cols[key], dtype=float), label, outdir / f"hist_{key}.png")
            )
        fault = np.asarray(cols.get("fault", np.zeros(x0.size, bool)), dtype=bool)
        violation = np.asarray(cols.get("violation", np.zeros(x0.size, bool)), dtype=bool)
        masks = {"clean": ~fault & ~violation, "violation": violation & ~fault, "fault": fault}
        axis = f"{_mathname(first_state)}(0){f' ({_text(unit)})' if unit else ''}"
        for key, label in SCATTERS:
            v = np.asarray(cols[key], dtype=float)
            title = f"{_text(name_of)}: {label} against the initial state ({x0.size} scenarios)"
            fig = _scatter(x0, v, masks, axis, label, title)
            paths.append(_save(fig, outdir / f"scatter_{key}.png"))
    return paths


def _histogram(v: np.ndarray, label: str, path: Path) -> Path:
    """The histogram of the finite values of ``v``, titled with how many have none."""
    ok = np.isfinite(v)
    fig, axes = _figure(1, height=3.6)
    ax = axes[0, 0]
    ax.hist(v[ok], bins=min(50, max(5, int(np.sqrt(max(ok.sum(), 1))))), color="C0")
    ax.set_xlabel(label)
    ax.set_ylabel("scenarios")
    ax.set_title(
        f"{label}: {int(ok.sum())} of {v.size} scenarios"
        + (f" ({int((~ok).sum())} without a value)" if (~ok).any() else "")
    )
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def _scatter(x0: np.ndarray, v: np.ndarray, masks: dict, xlabel: str, label: str, title: str):
    """``v`` against x1(0), one marker per outcome (:data:`OUTCOMES`); the scenarios without a
    value in a band above the data."""
    ok = np.isfinite(v)
    top = float(v[ok].max()) if ok.any() else 1.0
    fig, axes = _figure(1, height=3.6)
    ax = axes[0, 0]
    for name, marker, color, text in OUTCOMES:
        m = masks[name]
        if not m.any():
            continue
        ax.scatter(
            x0[m & ok],
            v[m & ok],
            s=10 if marker == "o" else 22,
            marker=marker,
            color=color,
            label=f"{text} ({int(m.sum())})",
        )
        if (m & ~ok).any():  # no value (never settled, stopped): a band above the data
            ax.scatter(
                x0[m & ~ok],
                np.full(int((m & ~ok).sum()), 1.12 * top),
                s=22,
                marker=marker,
                color=color,
            )
    if (~ok).any():
        ax.axhline(1.06 * top, color="0.6", lw=0.6)
        ax.text(
            0.01,
            0.97,
            f"above the line: {int((~ok).sum())} without a value",
            transform=ax.transAxes,
            va="top",
            fontsize="small",
            color="0.25",
        )
        ax.set_ylim(top=1.25 * top)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(label)
    ax.set_title(title)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncols=3, fontsize="small")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    return fig
