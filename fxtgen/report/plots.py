"""PNG figures of a run, after the paper's figures 3-8, and of a settling-time sweep.

Figures are drawn on the Agg canvas directly (no pyplot, so no global figure state and no
backend switching) under matplotlib's default style (a user matplotlibrc does not change
them), at a fixed size and dpi, with no PNG metadata but 'Software: fxtgen' (no version: it is what
marks the file as fxtgen's, so that a later run may replace it): the same trajectory gives
byte-identical files. Files are written by :func:`fxtgen.output.write_file`.

What every run figure says: the spec, the law and which plant ran (title), the spec's
`units:` (axis labels), faults (red: the samples with a nonzero status shaded, the first one
and an early stop marked). The constraint the law enforces is |z_i| < kb_i, so it is drawn as
a band around the reference the loop tracks (y_r +- kb_1 on the output and x_1, alpha_(i-1) +-
kb_i on x_i, alpha_(i-1) = x_i - z_i); the spec's box is drawn as what it is, the region where
the model was checked. Lines far outside the data (a kb 100 times the error) are named in the
panel instead of squashing the data to a flat line.
"""

from __future__ import annotations

import io
import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib.style
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from fxtgen.model.status import BAD_SCENARIO, PLANT_NONFINITE, STATUS_NAMES
from fxtgen.model.trajectory import Trajectory
from fxtgen.output import PNG, PNG_SOFTWARE, write_file
from fxtgen.report.metrics import (
    CHATTER_SHARE,
    HF_HZ,
    cap_shares,
    chatter_share,
    output_settling_time,
    output_tolerance,
    settling_time,
)

DPI = 120
PANEL_W = 8.0  # in
PANEL_H = 2.4  # in, per row of panels
#: a reference line (kb, the box) stays in view when within this many data spans of the data
VIEW_SPANS = 2.0
#: decades a log axis shows above the run before its first fault (and 3x that below)
LOG_DECADES = 4

FIGURE_NAMES = ("output.png", "homeomorphism.png", "states.png", "control.png", "theta.png")
#: names of the controller's and the C simulator's status codes
FAULTS = {**STATUS_NAMES, PLANT_NONFINITE: "plant non-finite", BAD_SCENARIO: "bad scenario"}
FAULT_COLOR = "C3"
BAND_COLOR = "C3"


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


def _text(s: str) -> str:
    """User text (a name, a unit) for matplotlib: '$' would start math mode."""
    return s.replace("$", r"\$")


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
    return _text(name)


def _unit(traj: Trajectory, quantity: str) -> str:
    """' (unit)' of a state or the input from the spec's `units:`, '' when not given."""
    unit = traj.context.units.get(quantity)
    return f" ({_text(unit)})" if unit else ""


def _chain_names(traj: Trajectory) -> tuple[str, ...]:
    """x_1..x_N of the chain: the plant's states, then the input under `extend`."""
    names = tuple(traj.state_names)
    return names + (traj.context.input,) * max(0, traj.N - len(names))


def _title(traj: Trajectory, what: str) -> str:
    """'<spec>: <what> (law fxt, true plant)', then why the run stopped, if it did."""
    about = ", ".join(
        s for s in (f"law {traj.context.law}" if traj.context.law else "", traj.context.plant) if s
    )
    title = f"{_text(traj.name)}: {what}" + (f" ({about})" if about else "")
    return title + (f"\n{_text(traj.message)}" if traj.message else "")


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


@dataclass(frozen=True)
class Faults:
    """Where a run went wrong: the samples with a nonzero status, the first one, and the end
    of a run that stopped before t_final."""

    bad: np.ndarray  # (K,) bool
    first: tuple[float, str] | None
    stop: float | None

    @classmethod
    def of(cls, traj: Trajectory) -> Faults:
        t = np.asarray(traj.t, dtype=float)
        status = (
            np.zeros(t.size, int)
            if traj.status is None
            else np.asarray(traj.status, dtype=int).ravel()[: t.size]
        )
        bad = status != 0
        first = None
        if np.any(bad):
            k = int(np.argmax(bad))
            first = (float(t[k]), FAULTS.get(int(status[k]), f"status {int(status[k])}"))
        stopped = traj.message is not None and "stopped at" in traj.message and t.size
        return cls(bad, first, float(t[-1]) if stopped else None)

    def mark(self, ax, t: np.ndarray, label: bool = False, color: str = FAULT_COLOR) -> None:
        """Shade the faulty samples, draw the first fault and the stop."""
        if np.any(self.bad):
            ax.fill_between(
                t,
                0,
                1,
                where=self.bad,
                transform=ax.get_xaxis_transform(),
                color=color,
                alpha=0.15,
                lw=0,
                step="post",
            )
        if self.first is not None:
            ax.axvline(
                self.first[0],
                color=color,
                lw=1.2,
                label=f"first fault: {self.first[1]} at {self.first[0]:.4g} s" if label else None,
            )
        if self.stop is not None and (self.first is None or self.stop != self.first[0]):
            ax.axvline(
                self.stop,
                color=color,
                lw=1.2,
                ls="-.",
                label=f"stopped at {self.stop:.4g} s" if label else None,
            )

    def focus(self, t: np.ndarray) -> np.ndarray | None:
        """The samples before the first fault or the stop (None for a clean run)."""
        ends = [v for v in (self.first[0] if self.first else None, self.stop) if v is not None]
        if not ends or not np.any(t < min(ends)):
            return None
        return t < min(ends)

    @property
    def any(self) -> bool:
        return self.first is not None or self.stop is not None


def _view(
    ax,
    data: Sequence[np.ndarray],
    lines: Sequence[float] = (),
    room: float = 0.0,
    focus: np.ndarray | None = None,
) -> list[float]:
    """y limits from the data and those of ``lines`` within :data:`VIEW_SPANS` data spans of
    it, ``room`` (a share of the height) left free at the top for a note; with ``focus`` (a
    mask of the samples, e.g. those before a fault) the range is that of the focused samples,
    the others widening it by at most VIEW_SPANS spans (a diverging tail leaves the view
    instead of flattening the run before it; a span at least that of ``lines``, so that a tail
    within the box or the band after an early fault stays in view). Returns the lines left
    out of view."""

    def values(select: bool) -> np.ndarray:
        parts = [np.asarray(d, dtype=float).ravel() for d in data]
        if select and focus is not None:
            parts = [p[focus[: p.size]] if p.size == focus.size else p for p in parts]
        v = np.concatenate(parts or [np.zeros(0)])
        return v[np.isfinite(v)]

    finite, every = values(True), values(False)
    if finite.size == 0:
        finite = every
    if finite.size == 0:
        return list(lines)
    lo, hi = float(finite.min()), float(finite.max())
    span = hi - lo if hi > lo else max(abs(hi), 1e-12)
    if every.size:
        edges = [v for v in lines if math.isfinite(v)]
        reach = VIEW_SPANS * max(span, max(edges, default=0.0) - min(edges, default=0.0))
        lo = max(float(every.min()), lo - reach)
        hi = min(float(every.max()), hi + reach)
        span = hi - lo if hi > lo else span
    shown = [v for v in lines if lo - VIEW_SPANS * span <= v <= hi + VIEW_SPANS * span]
    lo, hi = min([lo, *shown]), max([hi, *shown])
    height = hi - lo if hi > lo else span
    ax.set_ylim(lo - 0.06 * height, hi + (0.06 + room) * height)
    return [v for v in lines if v not in shown]


def _log_view(ax, data: Sequence[np.ndarray], focus: np.ndarray | None) -> None:
    """Limits of a log axis: the focused samples' positive range, a diverging tail allowed
    LOG_DECADES decades above it, and at most LOG_DECADES * 3 decades below its top."""
    parts = [np.asarray(d, dtype=float).ravel() for d in data]
    pick = [p[focus[: p.size]] if focus is not None and p.size == focus.size else p for p in parts]
    v = np.concatenate(pick or [np.zeros(0)])
    every = np.concatenate(parts or [np.zeros(0)])
    v, every = v[np.isfinite(v) & (v > 0)], every[np.isfinite(every) & (every > 0)]
    if v.size == 0:
        return
    top = min(float(every.max()), float(v.max()) * 10**LOG_DECADES)
    bottom = max(float(v.min()), top * 10 ** (-3 * LOG_DECADES))
    ax.set_ylim(bottom / 2, top * 2)


def _band_edges(centre: np.ndarray, kb: float, focus: np.ndarray | None) -> list[float]:
    """The top and bottom of the band centre +- kb over the focused samples ([] if none)."""
    c = centre if focus is None else centre[focus]
    c = c[np.isfinite(c)]
    return [] if c.size == 0 else [float(c.max()) + kb, float(c.min()) - kb]


def _note(ax, text: str, y: float = 0.96) -> None:
    ax.text(
        0.01,
        y,
        text,
        transform=ax.transAxes,
        va="top",
        fontsize="small",
        color="0.25",
        bbox={"facecolor": "white", "alpha": 0.7, "lw": 0},
    )


def plot_output(traj: Trajectory, path: Path, output_tol: float | None = None) -> Path:
    output_tol = output_tolerance(traj) if output_tol is None else output_tol
    t = _finite(traj.t)
    y, yd = _finite(traj.y), _finite(traj.yd)
    yr = _finite(traj.tracked)
    kb1 = float(np.asarray(traj.kb, dtype=float).ravel()[0])
    faults = Faults.of(traj)
    blended = traj.context.transition > 0.0
    unit = _unit(traj, traj.state_names[0])
    fig, axes = _figure(2)
    ax = axes[0, 0]
    ax.fill_between(
        t,
        yr - kb1,
        yr + kb1,
        color=BAND_COLOR,
        alpha=0.08,
        lw=0,
        label=rf"constraint $|y - y_r| < k_{{b,1}}$ = {kb1:.3g}",
    )
    ax.plot(t, y, color="C0", label="$y$")
    ax.plot(t, yd, "--", color="C1", label="$y_d$ (the spec's reference)")
    if blended:
        ax.plot(
            t,
            yr,
            ":",
            color="C2",
            lw=1.6,
            label=f"$y_r$ tracked: $y_d$ blended from $y(t_0)$ over {traj.context.transition:g} s",
        )
    focus = faults.focus(t)
    hidden = _view(ax, [y, yd, yr], _band_edges(yr, kb1, focus), focus=focus)
    if hidden:  # above the panel: the legend has its top right
        ax.set_title(
            rf"the constraint band $y_r \pm k_{{b,1}}$ ($k_{{b,1}}$ = {kb1:.3g}) reaches "
            "beyond the view",
            loc="left",
            fontsize="small",
            color="0.25",
        )
    faults.mark(ax, t)
    ax.set_ylabel(f"output {_mathname(traj.state_names[0])}{unit}")
    ax.legend(loc="upper right", fontsize="small")
    ax = axes[1, 0]
    e = np.abs(y - yd)
    pos = np.where(e > 0, e, np.nan)
    if np.any(np.isfinite(pos)):
        ax.semilogy(t, pos, color="C3", label="$|y - y_d|$")
        if blended:  # |z_1| while y_r differs from y_d (the same line after the blend)
            z1 = np.abs(y - yr)
            during = t <= t[0] + traj.context.transition
            ax.semilogy(
                t[during],
                np.where(z1 > 0, z1, np.nan)[during],
                color="C0",
                lw=0.8,
                label=r"$|z_1| = |y - y_r|$ (during the blend)",
            )
    else:  # identically zero (or nothing finite): a log axis has nothing to show
        ax.plot(t, e, color="C3")
    ax.set_ylabel(f"tracking error{unit}")
    ax.axhline(output_tol, color="C2", lw=0.8, ls="--", label=f"tolerance {output_tol:g}")
    _mark_settling(
        ax,
        output_settling_time(traj, output_tol),
        rf"output settled, $|y - y_d| < {output_tol:g}$",
        "C2",
    )
    _mark_settling(ax, settling_time(traj), rf"zeta settled, all $|\zeta_i| < {traj.settle_eps:g}$")
    faults.mark(ax, t, label=True)
    _log_view(ax, [pos], focus)
    ax.legend(loc="upper right", fontsize="small")
    _finish(fig, axes, _title(traj, "output tracking"))
    return _save(fig, path)


def plot_homeomorphism(traj: Trajectory, path: Path) -> Path:
    t = _finite(traj.t)
    zeta, z = _cols(traj.zeta), _cols(traj.z)
    kb = np.asarray(traj.kb, dtype=float).ravel()
    N = z.shape[1]
    ts = settling_time(traj)
    faults = Faults.of(traj)
    focus = faults.focus(t)
    names = _chain_names(traj)
    fig, axes = _figure(N, 2)
    for i in range(N):
        ax = axes[i, 0]
        ax.plot(t, zeta[:, i], color="C0")
        for s in (1, -1):
            ax.axhline(s * traj.settle_eps, color="0.5", lw=0.8, ls=":")
        _view(ax, [zeta[:, i]], [traj.settle_eps, -traj.settle_eps], focus=focus)
        _mark_settling(ax, ts)
        faults.mark(ax, t, label=i == 0)
        ax.set_ylabel(rf"$\zeta_{{{i + 1}}}$")
        if i == 0 and (ts is not None or faults.any):
            ax.legend(loc="upper right", fontsize="small")
        ax = axes[i, 1]
        ax.plot(t, z[:, i], color="C1")
        hidden = _view(ax, [z[:, i]], [kb[i], -kb[i]], room=0.25, focus=focus)
        if not hidden:
            for s in (1, -1):
                ax.axhline(s * kb[i], color=BAND_COLOR, lw=1.0, ls="--")
        ratio = np.nanmax(np.abs(z[:, i])) / kb[i] if np.any(np.isfinite(z[:, i])) else math.nan
        _note(
            ax,
            rf"max $|z_{{{i + 1}}}|/k_{{b,{i + 1}}}$ = {ratio:.3g}, $k_{{b,{i + 1}}}$ = "
            f"{kb[i]:.3g}" + (" (off-scale)" if hidden else ""),
        )
        faults.mark(ax, t)
        ax.set_ylabel(f"$z_{{{i + 1}}}${_unit(traj, names[i]) if i < len(names) else ''}")
    axes[0, 0].set_title(rf"$\zeta_i$ (dotted: $\pm\varepsilon$ = {traj.settle_eps:g})")
    axes[0, 1].set_title(r"$z_i$ (dashed: the constraint $\pm k_{b,i}$)")
    _finish(fig, axes, _title(traj, "homeomorphism and errors"))
    return _save(fig, path)


def plot_states(traj: Trajectory, path: Path) -> Path:
    t = _finite(traj.t)
    x, z = _cols(traj.x), _cols(traj.z)
    kb = np.asarray(traj.kb, dtype=float).ravel()
    faults = Faults.of(traj)
    focus = faults.focus(t)
    fig, axes = _figure(x.shape[1])
    for j in range(x.shape[1]):
        ax = axes[j, 0]
        name = traj.state_names[j] if j < len(traj.state_names) else f"x{j + 1}"
        box = traj.box.get(name)
        centre = x[:, j] - z[:, j] if j < z.shape[1] else None  # alpha_(j-1), alpha_0 = y_r
        edges = [] if centre is None else _band_edges(centre, kb[j], focus)
        hidden = _view(ax, [x[:, j]], [*edges, *(box or ())], room=0.2, focus=focus)
        if centre is not None:
            ax.fill_between(
                t,
                centre - kb[j],
                centre + kb[j],
                color=BAND_COLOR,
                alpha=0.08,
                lw=0,
                label=rf"constraint $|z_{{{j + 1}}}| < k_{{b,{j + 1}}}$ = "
                f"{kb[j]:.3g}",
            )
        ax.plot(t, x[:, j], color=f"C{j % 10}", label=_mathname(name))
        notes = []
        if box is not None:
            lo, hi = box
            if lo in hidden or hi in hidden:
                notes.append(f"box [{lo:.3g}, {hi:.3g}] off-scale")
            for k, v in enumerate(v for v in (lo, hi) if v not in hidden):
                ax.axhline(
                    v,
                    color="0.35",
                    lw=1.0,
                    ls="--",
                    label="box (where the model was checked)" if k == 0 else None,
                )
            if not np.all((x[:, j] >= lo) & (x[:, j] <= hi)):
                notes.append(f"{_text(name)} leaves the box [{lo:g}, {hi:g}]")
        if any(v in hidden for v in edges):
            notes.append("the constraint band reaches beyond the view")
        if notes:  # above the panel: the legend has its top right
            ax.set_title("; ".join(notes), loc="left", fontsize="small", color="0.25")
        faults.mark(ax, t)
        ax.set_ylabel(f"{_mathname(name)}{_unit(traj, name)}")
        ax.legend(loc="upper right", fontsize="x-small", ncols=3)
    _finish(fig, axes, _title(traj, "plant states"))
    return _save(fig, path)


def plot_control(traj: Trajectory, path: Path) -> Path:
    t = _finite(traj.t)
    u = _finite(traj.u)
    faults = Faults.of(traj)
    unit = _unit(traj, traj.context.input)
    u_max = traj.context.u_max
    focus = faults.focus(t)
    fig, axes = _figure(2, sharex=False)  # the lower panel has its own (zoomed) time axis
    for k, ax in enumerate(axes[:, 0]):
        keep = np.ones(t.size, bool) if k == 0 else t >= 1.0
        if not np.any(keep):
            ax.text(0.5, 0.5, "run shorter than 1 s", transform=ax.transAxes, ha="center")
            continue
        ax.plot(t[keep], u[keep], color="C2")
        if u_max is not None:
            for s in (1, -1):
                ax.axhline(
                    s * u_max,
                    color="0.35",
                    lw=1.0,
                    ls="--",
                    label="actuator.max" if s == 1 else None,
                )
        hidden = _view(
            ax,
            [u[keep]],
            [] if u_max is None else [u_max, -u_max],
            focus=None if focus is None else focus[keep],
        )
        if u_max is not None and not hidden:
            ax.legend(loc="upper right", fontsize="small")
        faults.mark(ax, t)
        ax.set_ylabel(f"{_mathname(traj.context.input)}{unit}")
    axes[0, 0].set_title("full run")
    axes[1, 0].set_title("$t \\geq 1$ s")
    share = chatter_share(traj)
    if share is not None and share > CHATTER_SHARE:
        _note(axes[1, 0], f"chatter: {100 * share:.3g} % of the RMS of u is above {HF_HZ:g} Hz")
    _finish(fig, axes, _title(traj, "control input"), xlabel_all=True)
    return _save(fig, path)


def plot_theta(traj: Trajectory, path: Path) -> Path:
    t = _finite(traj.t)
    th = _cols(traj.theta)
    caps = traj.context.theta_cap
    shares = cap_shares(traj)
    faults = Faults.of(traj)
    focus = faults.focus(t)
    fig, axes = _figure(th.shape[1])
    for i in range(th.shape[1]):
        ax = axes[i, 0]
        ax.plot(t, th[:, i], color=f"C{i % 10}")
        cap = caps[i] if i < len(caps) else math.inf
        capped = math.isfinite(cap)
        hidden = _view(
            ax, [th[:, i], np.zeros(1)], [cap] if capped else [], room=0.2 * capped, focus=focus
        )
        if capped:
            if not hidden:
                ax.axhline(cap, color="0.35", lw=1.0, ls="--")
            _note(
                ax,
                f"cap {cap:.4g}"
                + (" (off-scale)" if hidden else "")
                + (
                    f": at the cap for {100 * share:.3g} % of the run"
                    if (share := shares[i])
                    else ""
                ),
            )
        faults.mark(ax, t)
        ax.set_ylabel(rf"$\hat\theta_{{{i + 1}}}$")
    _finish(fig, axes, _title(traj, "adaptive parameters"))
    return _save(fig, path)


def plot_trajectory(
    traj: Trajectory, outdir: str | os.PathLike, output_tol: float | None = None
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


#: one style per law of an overlay, so that the second does not hide the first
OVERLAY = (
    {"lw": 1.6, "ls": "-", "alpha": 0.85},
    {"lw": 0.9, "ls": "--", "alpha": 1.0},
    {"lw": 0.9, "ls": ":", "alpha": 1.0},
)


def plot_inputs(runs: dict[str, Trajectory], title: str, path: str | os.PathLike) -> Path:
    """One robustness case: the applied u of each law in a panel of its own, scaled to that
    law's run before its first fault (a diverging tail leaves the view instead of flattening
    the run; one law cannot hide another), then
    |y - y_d| of all laws overlaid in distinct line styles; faults marked in each law's
    colour."""
    with matplotlib.style.context("default"):
        fig, axes = _figure(len(runs) + 1, height=2.0)
        first = next(iter(runs.values()), None)
        unit = "" if first is None else _unit(first, first.context.input)
        err_ax = axes[-1, 0]
        for k, (label, traj) in enumerate(runs.items()):
            t = _finite(traj.t)
            color = f"C{k}"
            faults = Faults.of(traj)
            ax = axes[k, 0]
            ax.plot(t, _finite(traj.u), color=color, lw=0.8)
            _view(ax, [_finite(traj.u)], focus=faults.focus(t))
            ax.set_ylabel(f"$u$ ({_text(label)}){unit}")
            faults.mark(ax, t, label=True, color=color)
            if faults.any:
                ax.legend(loc="upper right", fontsize="small")
            e = np.abs(_finite(traj.y) - _finite(traj.yd))
            err_ax.semilogy(
                t, np.where(e > 0, e, np.nan), color=color, label=label, **OVERLAY[k % len(OVERLAY)]
            )
            faults.mark(err_ax, t, color=color)
        err_ax.set_ylabel(
            "$|y - y_d|$" + ("" if first is None else _unit(first, first.state_names[0]))
        )
        err_ax.legend(loc="upper right")
        _finish(fig, axes, title)
        return _save(fig, Path(path))


@dataclass(frozen=True)
class SweepPoint:
    """One start of `fxtgen sweep`: x_1(0), the measured zeta settling time (None: did not
    settle), the two bounds, and the outcome: "settled", "unsettled" (ran, did not settle),
    "fault" (stopped or left the constraint; ``why``), "infeasible" (`check` refused the start;
    ``why``)."""

    x1: float
    settling: float | None = None
    bound_exact: float | None = None
    bound_paper: float | None = None
    outcome: str = "settled"
    why: str = ""


SWEEP_MARKERS = {
    "unsettled": ("x", "C3", "ran, did not settle"),
    "fault": ("X", "C3", "constraint violated or stopped"),
    "infeasible": ("s", "0.45", "infeasible start (not run)"),
}


def plot_sweep(
    points: Sequence[SweepPoint], path: str | os.PathLike, unit: str = "", about: str = ""
) -> Path:
    """Measured settling time vs x1(0) with the exact and paper bounds (``unit``: of x_1;
    ``about``: the spec, law and plant, for the title).

    Starts that did not settle, faulted or were refused are drawn above the data in a band of
    their own (one marker per outcome, counted in the legend), never dropped. The bounds are
    horizontal lines when they are the same for every start (fixed time: independent of
    x1(0)), otherwise a line through the starts' values."""

    def num(v):
        return math.nan if v is None or not math.isfinite(float(v)) else float(v)

    data = sorted(points, key=lambda p: p.x1)
    with matplotlib.style.context("default"):
        fig = Figure(figsize=(PANEL_W, 4.5), dpi=DPI)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot(1, 1, 1)
        if data:
            x0 = np.array([p.x1 for p in data])
            ts = np.array([num(p.settling) if p.outcome == "settled" else math.nan for p in data])
            ok = np.isfinite(ts)
            values = [num(v) for p in data for v in (p.settling, p.bound_exact, p.bound_paper)]
            finite_all = np.array([v for v in values if math.isfinite(v)])
            top = float(finite_all.max()) if finite_all.size else 1.0
            ax.scatter(x0[ok], ts[ok], color="C0", zorder=3, label=f"settled ({int(ok.sum())})")
            for outcome, (marker, color, text) in SWEEP_MARKERS.items():
                mask = np.array([p.outcome == outcome for p in data])
                if np.any(mask):
                    ax.scatter(
                        x0[mask],
                        np.full(int(mask.sum()), 1.15 * top),
                        marker=marker,
                        color=color,
                        zorder=3,
                        s=40,
                        label=f"{text} ({int(mask.sum())})",
                    )
            for attr, label, style, color in (
                ("bound_exact", "bound (exact)", "--", "C1"),
                ("bound_paper", "bound (paper)", ":", "C2"),
            ):
                b = np.array([num(getattr(p, attr)) for p in data])
                fin = b[np.isfinite(b)]
                if fin.size == 0:
                    continue
                if np.all(fin == fin[0]):
                    ax.axhline(fin[0], ls=style, color=color, label=f"{label} = {fin[0]:.4g} s")
                else:
                    ax.plot(x0, b, ls=style, color=color, label=label)
            ax.axhline(1.08 * top, color="0.6", lw=0.6)
            ax.set_ylim(0, 1.4 * top)
            ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), ncols=3, fontsize="small")
        else:
            ax.text(0.5, 0.5, "no runs", transform=ax.transAxes, ha="center")
        ax.set_xlabel(f"$x_1(0)${f' ({_text(unit)})' if unit else ''}")
        ax.set_ylabel(r"zeta settling time (s): all $|\zeta_i| < \varepsilon$")
        ax.set_title(f"{_text(about) + ': ' if about else ''}zeta settling time vs $x_1(0)$")
        ax.grid(True, alpha=0.3)
        fig.tight_layout()
        return _save(fig, Path(path))
