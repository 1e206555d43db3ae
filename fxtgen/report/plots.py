"""PNG figures of a run, after the paper's figures 3-8, and of a settling-time sweep.

Figures are drawn on the Agg canvas directly (no pyplot, so no global figure state and no
backend switching) under matplotlib's default style (a user matplotlibrc does not change
them), at a fixed size and dpi, with no PNG metadata but 'Software: fxtgen' (no version: it is what
marks the file as fxtgen's, so that a later run may replace it): the same trajectory gives
byte-identical files. Files are written by :func:`fxtgen.output.write_file`.
"""

from __future__ import annotations

import io
import math
import os
import re
from collections.abc import Sequence
from pathlib import Path

import matplotlib.style
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from fxtgen.model.trajectory import Trajectory
from fxtgen.output import PNG, PNG_SOFTWARE, write_file
from fxtgen.report.metrics import OUTPUT_TOL, output_settling_time, settling_time

DPI = 120
PANEL_W = 8.0  # in
PANEL_H = 2.4  # in, per row of panels

FIGURE_NAMES = ("output.png", "homeomorphism.png", "states.png", "control.png", "theta.png")


def _figure(
    rows: int,
    cols: int = 1,
    *,
    height: float = PANEL_H,
    width: float = PANEL_W,
    sharex: bool = True,
):
    fig = Figure(figsize=(width, max(1, rows) * height + 0.8), dpi=DPI)
    FigureCanvasAgg(fig)
    axes = fig.subplots(max(1, rows), cols, sharex=sharex, squeeze=False)
    return fig, axes


def _save(fig: Figure, path: Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": PNG_SOFTWARE})
    return write_file(path, buf.getvalue(), PNG)


def _finite(a) -> np.ndarray:
    """Non-finite samples become NaN (a gap in the line, ignored by autoscaling)."""
    a = np.asarray(a, dtype=float)
    return np.where(np.isfinite(a), a, np.nan)


def _cols(a) -> np.ndarray:
    a = _finite(a)
    return a[:, None] if a.ndim == 1 else a


def _mathname(name: str) -> str:
    """'x1' / 'x_1' -> r'$x_{1}$', 'theta2' -> r'$\\theta_{2}$'; anything else verbatim."""
    m = re.fullmatch(r"([A-Za-z]+)_?(\d+)", name)
    if m:
        base, idx = m.groups()
        greek = {
            "alpha",
            "beta",
            "gamma",
            "delta",
            "epsilon",
            "zeta",
            "eta",
            "theta",
            "iota",
            "kappa",
            "lambda",
            "mu",
            "nu",
            "xi",
            "pi",
            "rho",
            "sigma",
            "tau",
            "phi",
            "chi",
            "psi",
            "omega",
            "Gamma",
            "Delta",
            "Theta",
            "Lambda",
            "Xi",
            "Pi",
            "Sigma",
            "Phi",
            "Psi",
            "Omega",
        }
        base = "\\" + base if base in greek else base
        return f"${base}_{{{idx}}}$"
    return name.replace("$", r"\$")


def _finish(fig: Figure, axes, title: str, *, xlabel_all: bool = False) -> None:
    for ax in axes.ravel():
        ax.grid(True, alpha=0.3)
    for ax in axes.ravel() if xlabel_all else axes[-1, :]:
        ax.set_xlabel("$t$ (s)")
    fig.suptitle(title)
    fig.tight_layout()


def _mark_settling(ax, ts: float | None, label: str = "zeta settled", color: str = "0.4") -> None:
    if ts is not None:
        ax.axvline(ts, color=color, lw=0.8, ls=":", label=f"{label} ({ts:.3g} s)")


def plot_output(traj: Trajectory, path: Path, output_tol: float = OUTPUT_TOL) -> Path:
    t = _finite(traj.t)
    y, yd = _finite(traj.y), _finite(traj.yd)
    fig, axes = _figure(2)
    ax = axes[0, 0]
    ax.plot(t, y, label="$y$")
    ax.plot(t, yd, "--", label="$y_d$")
    ax.set_ylabel("output")
    ax.legend(loc="upper right")
    ax = axes[1, 0]
    e = np.abs(y - yd)
    pos = np.where(e > 0, e, np.nan)
    if np.any(np.isfinite(pos)):
        ax.semilogy(t, pos, color="C3")
    else:  # identically zero (or nothing finite): a log axis has nothing to show
        ax.plot(t, e, color="C3")
    ax.set_ylabel("$|y - y_d|$")
    ax.axhline(output_tol, color="C2", lw=0.8, ls="--", label=f"tolerance {output_tol:g}")
    _mark_settling(
        ax,
        output_settling_time(traj, output_tol),
        rf"output settled, $|y - y_d| < {output_tol:g}$",
        "C2",
    )
    _mark_settling(ax, settling_time(traj), rf"zeta settled, all $|\zeta_i| < {traj.settle_eps:g}$")
    ax.legend(loc="upper right", fontsize="small")
    title = f"{traj.name}: output tracking"
    if traj.message:
        title += f"\n{traj.message}"
    _finish(fig, axes, title)
    return _save(fig, path)


def plot_homeomorphism(traj: Trajectory, path: Path) -> Path:
    t = _finite(traj.t)
    zeta, z = _cols(traj.zeta), _cols(traj.z)
    kb = np.asarray(traj.kb, dtype=float).ravel()
    N = z.shape[1]
    ts = settling_time(traj)
    fig, axes = _figure(N, 2)
    for i in range(N):
        ax = axes[i, 0]
        ax.plot(t, zeta[:, i], color="C0")
        for s in (1, -1):
            ax.axhline(s * traj.settle_eps, color="0.5", lw=0.8, ls=":")
        _mark_settling(ax, ts)
        ax.set_ylabel(rf"$\zeta_{{{i + 1}}}$")
        if i == 0 and ts is not None:
            ax.legend(loc="upper right", fontsize="small")
        ax = axes[i, 1]
        ax.plot(t, z[:, i], color="C1")
        for s in (1, -1):
            ax.axhline(s * kb[i], color="C3", lw=1.0, ls="--")
        ax.set_ylabel(f"$z_{{{i + 1}}}$")
    axes[0, 0].set_title(rf"$\zeta_i$ (dotted: $\pm\varepsilon$ = {traj.settle_eps:g})")
    axes[0, 1].set_title(r"$z_i$ (dashed: $\pm k_{b,i}$)")
    _finish(fig, axes, f"{traj.name}: homeomorphism and errors")
    return _save(fig, path)


def plot_states(traj: Trajectory, path: Path) -> Path:
    t = _finite(traj.t)
    x = _cols(traj.x)
    fig, axes = _figure(x.shape[1])
    for j in range(x.shape[1]):
        ax = axes[j, 0]
        ax.plot(t, x[:, j], color=f"C{j % 10}")
        name = traj.state_names[j] if j < len(traj.state_names) else f"x{j + 1}"
        ax.set_ylabel(_mathname(name))
        if name in traj.box:
            lo, hi = traj.box[name]
            for v in (lo, hi):
                ax.axhline(v, color="C3", lw=1.0, ls="--")
            if not np.all((x[:, j] >= lo) & (x[:, j] <= hi)):
                ax.set_title(
                    f"{name} leaves the box [{lo:g}, {hi:g}]", color="C3", fontsize="small"
                )
    _finish(fig, axes, f"{traj.name}: plant states (dashed: the spec's box)")
    return _save(fig, path)


def plot_control(traj: Trajectory, path: Path) -> Path:
    t = _finite(traj.t)
    u = _finite(traj.u)
    fig, axes = _figure(2, sharex=False)  # the lower panel has its own (zoomed) time axis
    ax = axes[0, 0]
    ax.plot(t, u, color="C2")
    ax.set_ylabel("$u$")
    ax.set_title("full run")
    ax = axes[1, 0]
    late = t >= 1.0
    if np.any(late):
        ax.plot(t[late], u[late], color="C2")
    else:
        ax.text(0.5, 0.5, "run shorter than 1 s", transform=ax.transAxes, ha="center")
    ax.set_ylabel("$u$")
    ax.set_title("$t \\geq 1$ s")
    _finish(fig, axes, f"{traj.name}: control input", xlabel_all=True)
    return _save(fig, path)


def plot_theta(traj: Trajectory, path: Path) -> Path:
    t = _finite(traj.t)
    th = _cols(traj.theta)
    fig, axes = _figure(th.shape[1])
    for i in range(th.shape[1]):
        ax = axes[i, 0]
        ax.plot(t, th[:, i], color=f"C{i % 10}")
        ax.set_ylabel(rf"$\hat\theta_{{{i + 1}}}$")
    _finish(fig, axes, f"{traj.name}: adaptive parameters")
    return _save(fig, path)


def plot_trajectory(
    traj: Trajectory, outdir: str | os.PathLike, output_tol: float = OUTPUT_TOL
) -> list[Path]:
    """Write the five figures of a run into ``outdir`` (created if missing); returns their
    paths in the order of ``FIGURE_NAMES``."""
    outdir = Path(outdir)
    with matplotlib.style.context("default"):
        return [
            plot_output(traj, outdir / "output.png", output_tol),
            plot_homeomorphism(traj, outdir / "homeomorphism.png"),
            plot_states(traj, outdir / "states.png"),
            plot_control(traj, outdir / "control.png"),
            plot_theta(traj, outdir / "theta.png"),
        ]


def plot_inputs(runs: dict[str, Trajectory], title: str, path: str | os.PathLike) -> Path:
    """The applied u (symmetric-log axis: bursts and divergence stay readable) and |y - y_d|
    of one robustness case, one line per law."""
    with matplotlib.style.context("default"):
        fig, axes = _figure(2)
        for k, (label, traj) in enumerate(runs.items()):
            t = _finite(traj.t)
            axes[0, 0].plot(t, _finite(traj.u), color=f"C{k}", lw=0.8, label=label)
            e = np.abs(_finite(traj.y) - _finite(traj.yd))
            axes[1, 0].semilogy(t, np.where(e > 0, e, np.nan), color=f"C{k}", lw=0.8, label=label)
        axes[0, 0].set_yscale("symlog", linthresh=1.0)
        axes[0, 0].set_ylabel("$u$")
        axes[1, 0].set_ylabel("$|y - y_d|$")
        axes[0, 0].legend(loc="upper right")
        _finish(fig, axes, title)
        return _save(fig, Path(path))


def plot_sweep(
    rows: Sequence[tuple[float, float | None, float | None, float | None]], path: str | os.PathLike
) -> Path:
    """Measured settling time vs x1(0) with the exact and paper bounds.

    ``rows``: (x1_0, measured settling time or None, bound_exact, bound_paper). Runs that did
    not settle are marked with a red 'x' above all the data. The bounds are horizontal lines when
    they are the same for every row (fixed time: independent of x1(0)), otherwise a line
    through the rows' values.
    """

    def num(v):
        return math.nan if v is None or not math.isfinite(float(v)) else float(v)

    data = sorted(
        ((float(r[0]), num(r[1]), num(r[2]), num(r[3])) for r in rows), key=lambda r: r[0]
    )
    with matplotlib.style.context("default"):
        fig = Figure(figsize=(PANEL_W, 4.5), dpi=DPI)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot(1, 1, 1)
        if data:
            x0 = np.array([r[0] for r in data])
            ts = np.array([r[1] for r in data])
            ok = np.isfinite(ts)
            finite_all = np.array([v for r in data for v in r[1:] if math.isfinite(v)])
            top = float(finite_all.max()) if finite_all.size else 1.0
            ax.scatter(x0[ok], ts[ok], color="C0", zorder=3, label="measured")
            if np.any(~ok):
                ax.scatter(
                    x0[~ok],
                    np.full(int(np.sum(~ok)), 1.1 * top),
                    marker="x",
                    color="C3",
                    zorder=3,
                    label="did not settle",
                )
            for col, label, style in ((2, "bound (exact)", "--"), (3, "bound (paper)", ":")):
                b = np.array([r[col] for r in data])
                fin = b[np.isfinite(b)]
                if fin.size == 0:
                    continue
                if np.all(fin == fin[0]):
                    ax.axhline(
                        fin[0],
                        ls=style,
                        color="C1" if col == 2 else "C2",
                        label=f"{label} = {fin[0]:.4g} s",
                    )
                else:
                    ax.plot(x0, b, ls=style, color="C1" if col == 2 else "C2", label=label)
            ax.set_ylim(0, 1.35 * top)
            ax.legend(loc="upper left", ncols=2, fontsize="small")
        else:
            ax.text(0.5, 0.5, "no runs", transform=ax.transAxes, ha="center")
        ax.set_xlabel("$x_1(0)$")
        ax.set_ylabel(r"zeta settling time (s): all $|\zeta_i| < \varepsilon$")
        ax.set_title("zeta settling time vs initial condition")
        ax.grid(True, alpha=0.3)
        fig.tight_layout()
        return _save(fig, Path(path))
