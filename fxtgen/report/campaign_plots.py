"""PNG figures of a campaign: histograms of the metrics, scatter against x1(0).

Same conventions as :mod:`fxtgen.report.plots` (Agg canvas, default style, the one PNG metadata
'Software: fxtgen', atomic writes): the same results give byte-identical files.
"""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib.style
import numpy as np

from fxtgen.report.plots import _figure, _mathname, _save

#: (column, axis label) of the histogrammed metrics.
HISTOGRAMS = (
    ("settling_time", "settling time of zeta (s)"),
    ("output_settling_time", "output settling time (s), |y - y_d| < 1e-3"),
    ("peak_u", "peak |u|"),
    ("tv_u", "total variation of u"),
)
SCATTERS = (("settling_time", "settling time (s)"), ("peak_u", "peak |u|"))


def plot_campaign(
    cols: dict[str, np.ndarray],
    outdir: str | os.PathLike,
    first_state: str,
    error_key: str | None = "err_after_10",
) -> list[Path]:
    """hist_<metric>.png of settling time, peak |u|, TV(u) and ``error_key`` (err_after_<T>),
    and scatter_<metric>.png of settling time and peak |u| against x1(0) (non-finite values,
    e.g. never settled, are counted in the title, not drawn)."""
    outdir, paths = Path(outdir), []
    x0 = cols[f"x0_{first_state}"]
    hists = list(HISTOGRAMS)
    if error_key:
        hists.append((error_key, f"max |y - y_d|, t >= {error_key.rsplit('_', 1)[1]} s"))
    with matplotlib.style.context("default"):
        for key, label in (h for h in hists if h[0] in cols):
            v = np.asarray(cols[key], dtype=float)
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
            paths.append(_save(fig, outdir / f"hist_{key}.png"))
        for key, label in SCATTERS:
            v = np.asarray(cols[key], dtype=float)
            ok = np.isfinite(v)
            fig, axes = _figure(1, height=3.6)
            ax = axes[0, 0]
            ax.scatter(x0[ok], v[ok], s=6, color="C0")
            ax.set_xlabel(f"{_mathname(first_state)}(0)")
            ax.set_ylabel(label)
            ax.set_title(
                f"{label} against the initial state"
                + (f" ({int((~ok).sum())} without a value)" if (~ok).any() else "")
            )
            ax.grid(True, alpha=0.3)
            fig.tight_layout()
            paths.append(_save(fig, outdir / f"scatter_{key}.png"))
    return paths
