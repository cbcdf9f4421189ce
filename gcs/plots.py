"""Thesis-style PNG figures and a summary from flight logs (docs/plots.md, docs/logs.md).

Two layers:

* **Figure functions** (``plot_*``) take plain arrays, draw one figure, write one PNG
  and return its path. They know nothing about log files, so fixed-wing or offline
  data can use them too.
* **Log functions** stream ``.qlog`` files (``protocol.flightlog.iter_chunks``) in
  bounded memory: ``scan`` reads the onboard logs and the sitl truth log together,
  one time window at a time (so the truth log, with every vehicle interleaved, is
  read once and joined frame by frame), keeps exact statistics and a decimated copy
  of every plotted series; ``plot_flight`` draws every figure that applies and
  ``summary`` returns the numbers.

Decimation: each time series keeps a min/max envelope over buckets of frames (a few
thousand points whatever the log length; spikes survive), 3D paths keep every
n-th sample. A short log (fewer frames than the target) is kept exactly.

Headless: the Agg canvas is used directly (``matplotlib.figure.Figure``), no pyplot
figure registry is touched, so nothing can leak or pop up; ``matplotlib.use("Agg")``
is set at import unless pyplot was already imported by the host.
"""

from __future__ import annotations

import math
import os
import re
import sys
import warnings
from dataclasses import dataclass, field
from typing import Any, Mapping, Optional, Sequence

import numpy as np
import matplotlib

if "matplotlib.pyplot" not in sys.modules:
    matplotlib.use("Agg")

from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from protocol import flightlog  # noqa: E402
from protocol.modes import FlightMode  # noqa: E402

# --- constants -----------------------------------------------------------------------------

#: defaults of onboard/recorder.py, used when a log's header does not list them
TASKS = ["idle", "takeoff", "mission_takeoff", "mission", "hold", "land", "rtl", "offboard", "descend"]
EVENTS = ["reached", "current", "mission_done", "landed", "takeoff_done", "failsafe"]
FLIGHT_TASKS = ("takeoff", "mission_takeoff", "mission", "hold", "land", "rtl", "offboard", "descend")

#: parameter prefix of each controller's gains (onboard/control/registry.py PREFIX)
CONTROLLER_PREFIX = {"baseline": "BL", "alqt": "AQT", "ppb_indirect": "PBI", "ppb_direct": "PBD",
                     "benchmark2": "BM2", "benchmark3": "BM3", "alqc": "AQC", "amc": "AMC"}
PPB_CONTROLLERS = ("ppb_indirect", "ppb_direct", "benchmark3")

U_ATT_MAX = 0.025          # Remark 3.6.4, the mixer's limit (onboard/mixer.py)
PWM_RANGE = (0.0, 0.1)     # Section 3.8.3 (sitl QballParams pwm_min/pwm_max)
MSE_WINDOW_S = 1.0         # window of the moving mean-square tracking error
TARGET_POINTS = 1500       # buckets per envelope: 1500..3000 buckets, 2 points each
PATH_POINTS = 2000         # samples per 3D path: 2000..4000
CHUNK_BYTES = 4 << 20      # per stream and read
MAX_LISTED = 200           # transitions / gaps listed in a summary (all are counted)

AXES = ("x", "y", "z")
EULER = ("phi", "theta", "psi")
EULER_TEX = {"phi": r"\phi", "theta": r"\theta", "psi": r"\psi"}
TRUTH_P = ("x0", "x1", "x2")
TRUTH_EULER = ("x3", "x4", "x5")

STYLE = {
    "axes.grid": True, "grid.linestyle": ":", "grid.linewidth": 0.6, "grid.alpha": 0.8,
    "font.size": 9, "axes.titlesize": 10, "axes.labelsize": 9, "legend.fontsize": 7.5,
    "legend.framealpha": 0.85, "lines.linewidth": 1.1, "savefig.dpi": 120,
    "axes.prop_cycle": matplotlib.cycler(color=["#0072BD", "#D95319", "#EDB120", "#7E2F8E",
                                                "#77AC30", "#4DBEEE", "#A2142F", "#000000",
                                                "#808080", "#FF00FF"]),
}
ACTUAL = {"color": "#0072BD", "linestyle": "-"}
DESIRED = {"color": "#D95319", "linestyle": "--", "zorder": 3}     # drawn over the (noisy) actual
TRUE = {"color": "#000000", "linestyle": "-."}
BOUND = {"color": "#000000", "linestyle": "--", "linewidth": 0.9}
LIMIT = {"color": "#A2142F", "linestyle": ":", "linewidth": 0.9}


def wrap_pi(a):
    return (np.asarray(a, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


# --- figure layer ---------------------------------------------------------------------------

@dataclass
class Line:
    """One curve: its own time base, values, legend label and matplotlib style."""

    t: Any
    y: Any
    label: Optional[str] = None
    style: dict = field(default_factory=dict)


@dataclass
class Panel:
    """One axes of a stacked time-series figure."""

    ylabel: str
    lines: list = field(default_factory=list)              # [Line]
    hlines: list = field(default_factory=list)             # [(y, label, style)]
    legend: bool = True
    legend_kw: dict = field(default_factory=dict)           # e.g. outside placement


def _figure(figsize) -> Figure:
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, out_path: str) -> str:
    d = os.path.dirname(os.path.abspath(out_path))
    os.makedirs(d, exist_ok=True)
    try:
        fig.savefig(out_path, format="png", pil_kwargs={"compress_level": 3})
    finally:
        fig.clear()          # release the artists now, not at the next GC
    return out_path


def _finite(y) -> bool:
    y = np.asarray(y, dtype=float)
    return y.size > 0 and bool(np.isfinite(y).any())


def plot_time_series(out_path: str, panels: Sequence[Panel], title: str,
                     xlabel: str = r"$t$ [s]", panel_height: float = 1.9,
                     width: float = 8.0) -> str:
    """Stacked panels sharing the time axis; the building block of the other figures."""
    panels = list(panels)
    if not panels:
        raise ValueError("no panels to plot")
    with matplotlib.rc_context(STYLE):
        fig = _figure((width, max(2.6, 0.7 + panel_height * len(panels))))
        axs = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
        for ax, p in zip(axs, panels):
            for ln in p.lines:
                y = np.asarray(ln.y, dtype=float)
                ax.plot(np.asarray(ln.t, dtype=float), y, label=ln.label, **ln.style)
            for y, label, style in p.hlines:
                ax.axhline(y, label=label, **({**LIMIT, **(style or {})}))
            ax.set_ylabel(p.ylabel)
            if p.legend and (any(ln.label for ln in p.lines) or any(h[1] for h in p.hlines)):
                ax.legend(**({"loc": "best"} | p.legend_kw))
        axs[-1].set_xlabel(xlabel)
        fig.suptitle(title)
        return _save(fig, out_path)


def _cols(a, k: Optional[int] = None) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim == 1:
        a = a[:, None]
    if k is not None and a.shape[1] < k:
        raise ValueError(f"expected {k} columns, got {a.shape[1]}")
    return a


def _plot_paths(out_path: str, tracks: Mapping[str, Mapping[str, Any]], title: str, unit: str,
                dims: int) -> str:
    """Paths in 3D (``dims`` 3) or in the plane (2, equal axes): desired dashed, actual solid,
    start o, end x, one colour per track."""
    with matplotlib.rc_context(STYLE):
        fig = _figure((7.0, 6.0))
        ax = fig.add_subplot(projection="3d") if dims == 3 else fig.add_subplot()
        colors = STYLE["axes.prop_cycle"].by_key()["color"]
        for i, (label, tr) in enumerate(tracks.items()):
            c = colors[i % len(colors)]
            act, des = tr.get("actual"), tr.get("desired")
            if des is not None and len(des):
                des = _cols(des, dims)
                ax.plot(*des.T[:dims], linestyle="--", color=c, alpha=0.65, linewidth=0.9,
                        label=tr.get("desired_label", f"{label} desired"))
            if act is not None and len(act):
                act = _cols(act, dims)
                ax.plot(*act.T[:dims], linestyle="-", color=c, label=tr.get("actual_label", f"{label} actual"))
                ax.scatter(*([x] for x in act[0, :dims]), marker="o", color=c, s=14)
                ax.scatter(*([x] for x in act[-1, :dims]), marker="x", color=c, s=18)
        if dims == 3:
            ax.set_zlabel(rf"$p_z$ [{unit}]")
        else:
            ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel(rf"$p_x$ [{unit}]")
        ax.set_ylabel(rf"$p_y$ [{unit}]")
        ax.legend(loc="upper left")
        ax.set_title(title + "  (o start, x end)")
        return _save(fig, out_path)


def plot_trajectory_3d(out_path: str, tracks: Mapping[str, Mapping[str, Any]],
                       title: str = "3D trajectory", unit: str = "m") -> str:
    """Figs 4.5/5.6/5.7: paths in 3D. ``tracks[label] = {"actual": (N,3), "desired": (M,3)}``
    (either may be missing); "actual_label"/"desired_label" override the legend."""
    return _plot_paths(out_path, tracks, title, unit, 3)


def plot_paths_2d(out_path: str, tracks: Mapping[str, Mapping[str, Any]],
                  title: str = "Lateral paths", unit: str = "m") -> str:
    """Figs 6.2/6.7: planar paths (p_x, p_y), equal axes; ``tracks`` as for
    :func:`plot_trajectory_3d`."""
    return _plot_paths(out_path, tracks, title, unit, 2)


def plot_position_tracking(out_path: str, t, p, p_d, t_d=None, title: str = "Position tracking",
                           axes: Sequence[str] = AXES, unit: str = "m",
                           actual_label: str = "actual", desired_label: str = "desired") -> str:
    """Fig 4.10: each axis, desired vs actual. ``p``, ``p_d``: (N, k) arrays."""
    p, p_d = _cols(p, len(axes)), _cols(p_d, len(axes))
    t_d = t if t_d is None else t_d
    panels = [Panel(rf"$p_{a}$ [{unit}]",
                    [Line(t_d, p_d[:, i], rf"$p_{{{a},d}}$ {desired_label}", DESIRED),
                     Line(t, p[:, i], rf"$p_{a}$ {actual_label}", ACTUAL)])
              for i, a in enumerate(axes)]
    return plot_time_series(out_path, panels, title)


def plot_tracking_errors(out_path: str, t, e, bounds: Optional[Mapping[int, tuple]] = None,
                         title: str = "Tracking errors", axes: Sequence[str] = AXES,
                         unit: str = "m", bound_note: str = "") -> str:
    """Figs 4.3/4.4/4.9: e = p - p_d per axis; ``bounds[i] = (t_b, upper, lower[, note])``
    draws the PPB funnel delta_up*rho(t) and -delta_low*rho(t) (lower given as a negative
    number; the optional note is appended to the legend)."""
    e = _cols(e, len(axes))
    panels = []
    for i, a in enumerate(axes):
        lines = [Line(t, e[:, i], rf"$e_{a} = p_{a} - p_{{{a},d}}$", ACTUAL)]
        if bounds and i in bounds:
            tb, up, lo, *rest = bounds[i]
            note = rest[0] if rest else bound_note
            lines.append(Line(tb, up, r"$\bar{\delta}\rho(t)$" + note, BOUND))
            lines.append(Line(tb, lo, r"$-\underline{\delta}\rho(t)$" + note,
                              {**BOUND, "linestyle": "-."}))
        panels.append(Panel(rf"$e_{a}$ [{unit}]", lines))
    return plot_time_series(out_path, panels, title)


def plot_attitude_tracking(out_path: str, t, euler, euler_d, t_d=None,
                           title: str = "Attitude tracking", unit: str = "rad") -> str:
    """Figs 4.6/4.11: phi, theta, psi vs phi_d, theta_d, psi_d. (N, 3) arrays."""
    euler, euler_d = _cols(euler, 3), _cols(euler_d, 3)
    t_d = t if t_d is None else t_d
    panels = [Panel(rf"${EULER_TEX[a]}$ [{unit}]",
                    [Line(t_d, euler_d[:, i], rf"${EULER_TEX[a]}_d$ desired", DESIRED),
                     Line(t, euler[:, i], rf"${EULER_TEX[a]}$ actual", ACTUAL)])
              for i, a in enumerate(EULER)]
    return plot_time_series(out_path, panels, title)


def plot_attitude_errors(out_path: str, t, err, title: str = "Attitude tracking errors",
                         unit: str = "rad") -> str:
    """Figs 3.13/3.14/3.18: e_phi = phi - phi_d etc. (psi wrapped to [-pi, pi))."""
    err = _cols(err, 3)
    panels = [Panel(rf"$e_{{{EULER_TEX[a]}}}$ [{unit}]",
                    [Line(t, err[:, i], rf"${EULER_TEX[a]} - {EULER_TEX[a]}_d$", ACTUAL)])
              for i, a in enumerate(EULER)]
    return plot_time_series(out_path, panels, title)


def plot_attitude_estimation(out_path: str, t, euler_est, t_true, euler_true,
                             title: str = "Attitude estimation", unit: str = "rad",
                             est_label: str = "estimate", true_label: str = "true") -> str:
    """Figs 3.11/3.12: the filter's phi/theta/psi against the plant's."""
    euler_est, euler_true = _cols(euler_est, 3), _cols(euler_true, 3)
    panels = [Panel(rf"${EULER_TEX[a]}$ [{unit}]",
                    [Line(t, euler_est[:, i], rf"$\hat{{{EULER_TEX[a]}}}$ {est_label}", ACTUAL),
                     Line(t_true, euler_true[:, i], rf"${EULER_TEX[a]}$ {true_label}",
                          {**TRUE, "zorder": 3})])
              for i, a in enumerate(EULER)]
    return plot_time_series(out_path, panels, title)


def plot_theta_hat(out_path: str, t, estimates: Mapping[str, Any],
                   true_values: Optional[Mapping[str, float]] = None,
                   groups: Optional[Sequence[tuple[str, Sequence[str]]]] = None,
                   labels: Optional[Mapping[str, str]] = None,
                   title: str = "LS estimates of the uncertain parameters") -> str:
    """Figs 3.10/4.7/4.12/5.13: theta-hat over time, with the true value (dash-dot) when
    known. ``groups`` = [(ylabel, [names])] puts several estimates in one panel; default
    one panel per estimate."""
    true_values = true_values or {}
    labels = labels or {}
    groups = groups or [(labels.get(n, n), [n]) for n in estimates]
    colors = STYLE["axes.prop_cycle"].by_key()["color"]
    panels = []
    for ylabel, names in groups:
        lines = []
        for j, n in enumerate(names):
            if n not in estimates:
                continue
            c = colors[j % len(colors)]
            lines.append(Line(t, estimates[n], labels.get(n, n) + " estimate",
                              {"color": c, "linestyle": "-"}))
            tv = true_values.get(n)
            if tv is not None and math.isfinite(tv):
                lines.append(Line([t[0], t[-1]] if len(t) else [], [tv, tv] if len(t) else [],
                                  labels.get(n, n).replace(r"\hat{\theta}", r"\theta^*")
                                  + f" true = {tv:.4g}",
                                  {"color": c, "linestyle": "-.", "linewidth": 1.0}))
        if lines:
            panels.append(Panel(ylabel, lines))
    return plot_time_series(out_path, panels, title)


def plot_control_inputs(out_path: str, t, u, names: Sequence[str] = ("phi", "theta", "psi", "z"),
                        limits: Optional[Mapping[int, float]] = None,
                        title: str = "Control inputs", unit: str = "PWM") -> str:
    """Figs 3.15/3.16/3.19: u_phi, u_theta, u_psi, u_z; ``limits[i]`` draws +-limit."""
    u = _cols(u, len(names))
    panels = []
    for i, n in enumerate(names):
        sym = EULER_TEX.get(n, n)
        hl = []
        if limits and i in limits and limits[i] is not None:
            hl = [(limits[i], r"$\pm u_{max}$", None), (-limits[i], None, None)]
        panels.append(Panel(rf"$u_{{{sym}}}$ [{unit}]", [Line(t, u[:, i], rf"$u_{{{sym}}}$", ACTUAL)],
                            hl))
    return plot_time_series(out_path, panels, title)


def plot_motor_pwm(out_path: str, t, pwm, pwm_range: Optional[tuple[float, float]] = PWM_RANGE,
                   title: str = "Motor PWM inputs") -> str:
    """Figs 3.17/4.13: v_1..v_4 with the admissible range."""
    pwm = _cols(pwm)
    panels = []
    for i in range(pwm.shape[1]):
        hl = []
        if pwm_range is not None:
            hl = [(pwm_range[1], "limits", None), (pwm_range[0], None, None)]
        panels.append(Panel(rf"$v_{i + 1}$ [PWM]", [Line(t, pwm[:, i], rf"$v_{i + 1}$", ACTUAL)], hl))
    return plot_time_series(out_path, panels, title, panel_height=1.6)


def plot_bump_weights(out_path: str, t, weights: Mapping[str, Mapping[int, Any]],
                      title: str = "AMC mixing (bump) weights") -> str:
    """Fig 5.12: kappa^h over time, one panel per axis. ``weights[axis][h] = array``."""
    panels = []
    for axis, ws in weights.items():
        sym = EULER_TEX.get(axis, axis)
        hs = sorted(ws)
        cmap = matplotlib.colormaps["viridis"]
        lines = [Line(t, ws[h], rf"$\kappa^{{{h}}}_{{{sym}}}$",
                      {"color": cmap(k / max(1, len(hs) - 1))}) for k, h in enumerate(hs)]
        panels.append(Panel(rf"$\kappa^h_{{{sym}}}$", lines,
                            legend_kw={"loc": "upper left", "bbox_to_anchor": (1.01, 1.0),
                                       "ncol": 1 if len(hs) <= 8 else 2, "fontsize": 7}))
    return plot_time_series(out_path, panels, title, panel_height=2.4, width=9.0)


def plot_ratios(out_path: str, t, ratios: Mapping[str, Any], title: str = "PPB error ratios",
                ylabel: str = r"$|e_j| / \delta\rho$") -> str:
    """PPB: error relative to its one-sided bound (< 1 inside the funnel (4.12))."""
    lines = [Line(t, y, name, {}) for name, y in ratios.items()]
    return plot_time_series(out_path, [Panel(ylabel, lines, [(1.0, "bound", BOUND)])], title)


def plot_formation_distances(out_path: str, distances: Mapping[tuple, tuple],
                             d_star: Mapping[tuple, float],
                             title: str = "Formation distances", unit: str = "m",
                             source: str = "") -> str:
    """Figs 5.8/5.9/6.8: d_ij(t) (solid) against d*_ij (dashed, same colour).
    ``distances[(i, j)] = (t, d)``."""
    colors = STYLE["axes.prop_cycle"].by_key()["color"]
    lines, hl = [], []
    for k, ((i, j), (t, d)) in enumerate(distances.items()):
        c = colors[k % len(colors)]
        lines.append(Line(t, d, rf"$d_{{{i}{j}}}${source}", {"color": c}))
        ds = d_star.get((i, j))
        if ds is not None:
            hl.append((ds, rf"$d^*_{{{i}{j}}} = {ds:g}$", {"color": c, "linestyle": "--"}))
    return plot_time_series(out_path, [Panel(rf"$d_{{ij}}$ [{unit}]", lines, hl)], title,
                            panel_height=3.6)


def plot_mean_square_errors(out_path: str, mse: Mapping[str, tuple],
                            title: str = "Mean-square tracking errors",
                            ylabel: str = r"MSE $\|p - p_d\|^2$ [m$^2$]") -> str:
    """Figs 4.16/4.20/5.10/5.11: ``mse[label] = (t, y)``, one curve per vehicle."""
    lines = [Line(t, y, label, {}) for label, (t, y) in mse.items()]
    return plot_time_series(out_path, [Panel(ylabel, lines)], title, panel_height=3.2)


# --- streaming decimation -------------------------------------------------------------------

class Envelope:
    """Min/max decimation of k series on one time base, fed in chunks.

    Frames are grouped in buckets of B frames; each bucket keeps its first/last time and,
    per series, its min and max (NaN ignored) and which came first. When there are more
    than ``2 * target`` buckets, neighbours merge and B doubles, so memory stays
    O(target * k). ``result()`` gives 2 points per bucket (first extreme at the bucket's
    first time, the other at its last), or the exact samples while B is 1.
    """

    def __init__(self, k: int, target: int = TARGET_POINTS):
        self.k, self.target = k, target
        self.B = 1
        self.n = 0
        z = np.zeros((0, k))
        self.tf = np.zeros(0)
        self.tl = np.zeros(0)
        self.mn, self.mx, self.tmn, self.tmx = z, z.copy(), z.copy(), z.copy()
        self._pt = np.zeros(0)
        self._pY = np.zeros((0, k))

    @staticmethod
    def _reduce(tb: np.ndarray, Yb: np.ndarray):
        """tb (m, B), Yb (m, B, k) -> tf, tl, mn, mx, tmn, tmx."""
        nan = np.isnan(Yb)
        imn = np.where(nan, np.inf, Yb).argmin(axis=1)
        imx = np.where(nan, -np.inf, Yb).argmax(axis=1)
        mn = np.take_along_axis(Yb, imn[:, None, :], axis=1)[:, 0, :]
        mx = np.take_along_axis(Yb, imx[:, None, :], axis=1)[:, 0, :]
        rows = np.arange(tb.shape[0])[:, None]
        return tb[:, 0], tb[:, -1], mn, mx, tb[rows, imn], tb[rows, imx]

    def add(self, t, Y) -> None:
        t = np.asarray(t, dtype=float).ravel()
        if not len(t):
            return
        Y = np.asarray(Y, dtype=float).reshape(len(t), self.k)
        self.n += len(t)
        if len(self._pt):
            t = np.concatenate([self._pt, t])
            Y = np.concatenate([self._pY, Y])
        m = len(t) // self.B
        if m:
            nB = m * self.B
            tf, tl, mn, mx, tmn, tmx = self._reduce(t[:nB].reshape(m, self.B),
                                                    Y[:nB].reshape(m, self.B, self.k))
            self.tf = np.concatenate([self.tf, tf])
            self.tl = np.concatenate([self.tl, tl])
            self.mn = np.concatenate([self.mn, mn])
            self.mx = np.concatenate([self.mx, mx])
            self.tmn = np.concatenate([self.tmn, tmn])
            self.tmx = np.concatenate([self.tmx, tmx])
            while len(self.tf) > 2 * self.target:
                self._halve()
        else:
            nB = 0
        self._pt = t[nB:].copy()
        self._pY = Y[nB:].copy()

    def _halve(self) -> None:
        n = len(self.tf)
        h = n // 2
        a, b = slice(0, 2 * h, 2), slice(1, 2 * h, 2)

        def pick(va, vb, ta, tb_, better):
            take_a = np.isnan(vb) | better(va, vb)
            return np.where(take_a, va, vb), np.where(take_a, ta, tb_)

        mn, tmn = pick(self.mn[a], self.mn[b], self.tmn[a], self.tmn[b], np.less_equal)
        mx, tmx = pick(self.mx[a], self.mx[b], self.tmx[a], self.tmx[b], np.greater_equal)
        tail = slice(2 * h, n)
        self.tf = np.concatenate([self.tf[a], self.tf[tail]])
        self.tl = np.concatenate([self.tl[b], self.tl[tail]])
        self.mn = np.concatenate([mn, self.mn[tail]])
        self.mx = np.concatenate([mx, self.mx[tail]])
        self.tmn = np.concatenate([tmn, self.tmn[tail]])
        self.tmx = np.concatenate([tmx, self.tmx[tail]])
        self.B *= 2

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        tf, tl, mn, mx, tmn, tmx = self.tf, self.tl, self.mn, self.mx, self.tmn, self.tmx
        if len(self._pt):
            p = self._reduce(self._pt[None, :], self._pY[None, :, :])
            tf, tl, mn, mx, tmn, tmx = (np.concatenate([u, v]) for u, v in
                                        zip((tf, tl, mn, mx, tmn, tmx), p))
        if self.B == 1:
            return tf.copy(), mn.copy()
        first_min = tmn <= tmx
        t = np.empty(2 * len(tf))
        t[0::2], t[1::2] = tf, tl
        Y = np.empty((2 * len(tf), self.k))
        Y[0::2] = np.where(first_min, mn, mx)
        Y[1::2] = np.where(first_min, mx, mn)
        return t, Y


class Sampler:
    """Every n-th row of a stream (n doubling as it grows), plus the last row: for paths,
    where the columns must stay together."""

    def __init__(self, k: int, target: int = PATH_POINTS):
        self.k, self.target = k, target
        self.stride = 1
        self.n = 0
        self.idx = np.zeros(0, dtype=np.int64)
        self.rows = np.zeros((0, k))
        self.last: Optional[np.ndarray] = None

    def add(self, Y) -> None:
        Y = np.asarray(Y, dtype=float)
        if not len(Y):
            return
        Y = Y.reshape(len(Y), self.k)
        i = np.arange(self.n, self.n + len(Y))
        keep = i % self.stride == 0
        self.idx = np.concatenate([self.idx, i[keep]])
        self.rows = np.concatenate([self.rows, Y[keep]])
        self.n += len(Y)
        self.last = Y[-1].copy()
        while len(self.idx) > 2 * self.target:
            self.stride *= 2
            k2 = self.idx % self.stride == 0
            self.idx, self.rows = self.idx[k2], self.rows[k2]

    def result(self) -> np.ndarray:
        if self.last is None:
            return np.zeros((0, self.k))
        if len(self.idx) and self.idx[-1] == self.n - 1:
            return self.rows.copy()
        return np.concatenate([self.rows, self.last[None, :]])


class _Stats:
    """Sum of squares, max and count of |e| per component and of the norm."""

    def __init__(self, k: int):
        self.k = k
        self.n = 0
        self.ss = np.zeros(k)
        self.mx = np.zeros(k)
        self.ssn = 0.0
        self.mxn = 0.0

    def add(self, E: np.ndarray) -> None:
        E = np.asarray(E, dtype=float).reshape(-1, self.k)
        E = E[np.isfinite(E).all(axis=1)]
        if not len(E):
            return
        self.n += len(E)
        self.ss += (E * E).sum(axis=0)
        self.mx = np.maximum(self.mx, np.abs(E).max(axis=0))
        nn = (E * E).sum(axis=1)
        self.ssn += float(nn.sum())
        self.mxn = max(self.mxn, float(np.sqrt(nn.max())))

    def as_dict(self, names: Sequence[str], unit: str = "m") -> Optional[dict]:
        if not self.n:
            return None
        rms = np.sqrt(self.ss / self.n)
        return {"frames": self.n,
                f"rms_{unit}": math.sqrt(self.ssn / self.n), f"max_{unit}": self.mxn,
                f"rms_axis_{unit}": {a: float(v) for a, v in zip(names, rms)},
                f"max_axis_{unit}": {a: float(v) for a, v in zip(names, self.mx)}}


# --- streaming several logs together --------------------------------------------------------

class _Stream:
    def __init__(self, path: str, chunk_bytes: int = CHUNK_BYTES):
        self.path = path
        self.header = flightlog.read_header(path)
        n = max(256, chunk_bytes // self.header.record_size)
        self._it = flightlog.iter_chunks(path, n)
        self.buf: Optional[np.ndarray] = None
        self._carry: Optional[np.ndarray] = None
        self.done = False

    def fill(self) -> None:
        """Next chunk, minus the rows of its last time stamp, which are carried over: the
        truth log writes one row per vehicle per frame and a chunk may split a frame."""
        while not self.done and (self.buf is None or not len(self.buf)):
            try:
                c = next(self._it)
            except StopIteration:
                self.done = True
                self.buf, self._carry = self._carry, None
                break
            if self._carry is not None and len(self._carry):
                c = np.concatenate([self._carry, c])
            t = c["t"]
            other = np.nonzero(t != t[-1])[0]
            k = int(other[-1]) + 1 if len(other) else 0
            self.buf, self._carry = c[:k], c[k:]
        if self.buf is not None and not len(self.buf):
            self.buf = None

    @property
    def last_t(self) -> float:
        return float(self.buf["t"][-1])

    def take(self, t_cut: Optional[float]) -> np.ndarray:
        b = self.buf
        if t_cut is None:
            self.buf = None
            return b
        over = b["t"] > t_cut
        k = int(np.argmax(over)) if over.any() else len(b)
        self.buf = b[k:]
        return b[:k]


def _windows(streams: Sequence[_Stream]):
    """Yield {stream: rows} for consecutive time windows: each window holds every row of
    every stream up to the same time, so logs can be joined frame by frame."""
    while True:
        for s in streams:
            s.fill()
        live = [s for s in streams if s.buf is not None]
        if not live:
            return
        smin = min(live, key=lambda s: s.last_t)
        t_cut = smin.last_t
        yield {s: s.take(None if s is smin else t_cut) for s in live}


def _usec(t) -> np.ndarray:
    return np.rint(np.asarray(t, dtype=float) * 1e6).astype(np.int64)


def _join(ta, tb):
    """Indices of the frames common to two time columns (exact to the microsecond)."""
    _, ia, ib = np.intersect1d(_usec(ta), _usec(tb), return_indices=True)
    return ia, ib


# --- per-vehicle accumulation ---------------------------------------------------------------

def _mode_label(custom_mode: int) -> str:
    try:
        return FlightMode.from_custom_mode(int(custom_mode)).label
    except ValueError:
        return f"custom:{int(custom_mode):#x}"


def _sysid_of(path: str, header) -> Optional[int]:
    sid = header.meta.get("sysid") if header is not None else None
    if isinstance(sid, int):
        return sid
    m = re.search(r"(\d+)", os.path.basename(path))
    return int(m.group(1)) if m else None


class _Transitions:
    """Changes of one discrete column, streamed."""

    def __init__(self, decode=lambda v: v):
        self.decode = decode
        self.prev = None
        self.first = None
        self.list: list[dict] = []
        self.count = 0
        self.seen: list = []
        self.frames: dict = {}

    def add(self, t: np.ndarray, v: np.ndarray) -> None:
        if not len(v):
            return
        if self.first is None:
            self.first = v[0]
        vals, counts = np.unique(v, return_counts=True)
        for a, c in zip(vals.tolist(), counts.tolist()):
            self.frames[a] = self.frames.get(a, 0) + c
        ch = np.nonzero(v[1:] != v[:-1])[0] + 1
        if self.prev is not None and v[0] != self.prev:
            ch = np.concatenate([[0], ch])
        if self.prev is None and v[0] not in self.seen:
            self.seen.append(v[0].item())
        for i in ch.tolist():
            a = self.prev if i == 0 else v[i - 1]
            b = v[i]
            self.count += 1
            if b.item() not in self.seen:
                self.seen.append(b.item())
            if len(self.list) < MAX_LISTED:
                self.list.append({"t": float(t[i]), "from": self.decode(a), "to": self.decode(b)})
        self.prev = v[-1]


class VehicleData:
    """What ``scan`` keeps of one vehicle: exact statistics and decimated series."""

    def __init__(self, sysid: int, path: Optional[str], header, mission=None,
                 target: int = TARGET_POINTS, path_points: int = PATH_POINTS):
        self.sysid = sysid
        self.log = path
        self.header = header
        meta = header.meta if header is not None else {}
        self.meta = meta
        self.controller = meta.get("controller")
        self.attitude_filter = meta.get("attitude_filter")
        self.params = meta.get("params") or {}
        self.tasks = list(meta.get("tasks") or TASKS)
        self.event_names = list(meta.get("events") or EVENTS)
        names = [c[0] for c in header.columns] if header is not None else []
        self.columns = set(names)
        self.terms = [n[5:] for n in names if n.startswith("term_")]
        has = self.columns.issuperset
        self.series_names: list[str] = []
        for group in ((f"p_{a}" for a in AXES), (f"ref_{a}" for a in AXES), EULER,
                      (f"{a}_d" for a in EULER), (f"u_{a}" for a in (*EULER, "z")),
                      (f"pwm{i}" for i in range(1, 5))):
            g = list(group)
            if has(g):
                self.series_names += g
        self.has_pos = has([f"p_{a}" for a in AXES] + [f"ref_{a}" for a in AXES])
        self.has_att = has(list(EULER) + [f"{a}_d" for a in EULER])
        if self.has_pos:
            self.series_names += [f"e_{a}" for a in AXES] + ["mse"]
        if self.has_att:
            self.series_names += [f"e_{a}" for a in EULER]
        self.series_names += [f"term_{k}" for k in self.terms]
        self.env = Envelope(len(self.series_names), target) if self.series_names else None
        self.path_sampler = Sampler(6, path_points) if self.has_pos else None
        self.truth_env = Envelope(6, target)
        self.truth_path = Sampler(3, path_points)
        self.truth_frames = 0
        # statistics
        self.records = 0
        self.t_start: Optional[float] = None
        self.t_end: Optional[float] = None
        self.period: Optional[float] = None
        self._last_tu: Optional[int] = None
        self.gaps = {"count": 0, "frames_missing": 0, "largest_s": 0.0, "backwards": 0,
                     "duplicates": 0, "list": []}
        self.modes = _Transitions(_mode_label)
        self.task_tr = _Transitions(lambda v: self.tasks[int(v)] if int(v) < len(self.tasks)
                                    else f"task{int(v)}")
        self.armed_tr = _Transitions(lambda v: bool(v))
        self.event_counts = {n: 0 for n in self.event_names}
        self.items_reached: list[int] = []
        self._holding: Optional[int] = None
        self._last_nc: Optional[int] = None
        self.reached_xy: list[tuple] = []
        self._start_xy: Optional[tuple] = None
        self.track = _Stats(3)
        self.track_truth = _Stats(3)
        self.est_pos = _Stats(3)
        self.est_att = _Stats(3)
        self.sat_flight = 0
        self.sat_all = 0
        self.flight_frames = 0
        self.flight_starts: list[float] = []
        self._prev_flight = False
        self._mse_tail_a = np.zeros(0)
        self._mse_tail_c = np.zeros(0)
        self.mission = mission
        self.truncated = False
        flight_ids = [i for i, n in enumerate(self.tasks) if n in FLIGHT_TASKS]
        self._flight_ids = np.array(flight_ids, dtype=np.int64)
        self._mission_ids = np.array([i for i, n in enumerate(self.tasks)
                                      if n in ("mission", "mission_takeoff")], dtype=np.int64)
        self._land_ids = np.array([i for i, n in enumerate(self.tasks) if n in ("land", "rtl")],
                                  dtype=np.int64)

    # -- onboard rows ------------------------------------------------------------------------
    def _col(self, d: np.ndarray, name: str) -> np.ndarray:
        return d[name].astype(float)

    def add_onboard(self, d: np.ndarray) -> Optional[np.ndarray]:
        """Consume a window of onboard rows; returns the flight mask (or None)."""
        n = len(d)
        if not n:
            return None
        cols = self.columns
        t = d["t"].astype(float)
        self.records += n
        if self.t_start is None:
            self.t_start = float(t[0])
        self.t_end = float(t[-1])
        self._gaps(d, t)
        if "mode" in cols:
            self.modes.add(t, d["mode"])
        if "task" in cols:
            self.task_tr.add(t, d["task"])
        if "armed" in cols:
            self.armed_tr.add(t, d["armed"])
        flight = np.zeros(n, dtype=bool)
        if "armed" in cols and "task" in cols:
            flight = (d["armed"] != 0) & np.isin(d["task"].astype(np.int64), self._flight_ids)
        elif "armed" in cols:
            flight = d["armed"] != 0
        self.flight_frames += int(flight.sum())
        rise = np.nonzero(flight & ~np.concatenate([[self._prev_flight], flight[:-1]]))[0]
        self.flight_starts += [float(t[i]) for i in rise]
        self._prev_flight = bool(flight[-1])
        if "saturated" in cols:
            s = d["saturated"] != 0
            self.sat_all += int(s.sum())
            self.sat_flight += int((s & flight).sum())
        if "events" in cols:
            self._events(d, t)
        E = None
        if self.has_pos:
            P = np.column_stack([self._col(d, f"p_{a}") for a in AXES])
            R = np.column_stack([self._col(d, f"ref_{a}") for a in AXES])
            E = P - R
            self.track.add(E[flight])
            self.path_sampler.add(np.column_stack([P, R]))
        if self.env is not None:
            parts = []
            for name in self.series_names:
                if name in cols:
                    parts.append(self._col(d, name))
                elif name.startswith("e_") and name[2:] in AXES:
                    parts.append(E[:, AXES.index(name[2:])])
                elif name.startswith("e_") and name[2:] in EULER:
                    a = name[2:]
                    v = self._col(d, a) - self._col(d, f"{a}_d")
                    parts.append(wrap_pi(v) if a == "psi" else v)
                elif name == "mse":
                    parts.append(self._mse(t, E, flight))
                else:
                    parts.append(np.full(n, np.nan))
            self.env.add(t, np.column_stack(parts))
        return flight

    def _gaps(self, d: np.ndarray, t: np.ndarray) -> None:
        if "time_usec" in self.columns:
            tu = d["time_usec"].astype(np.int64)
        else:
            tu = _usec(t)
        seq = tu if self._last_tu is None else np.concatenate([[self._last_tu], tu])
        self._last_tu = int(tu[-1])
        if len(seq) < 2:
            return
        diff = np.diff(seq)
        if self.period is None:
            pos = diff[diff > 0]
            if len(pos):
                self.period = float(np.median(pos)) * 1e-6
        g = self.gaps
        g["backwards"] += int((diff < 0).sum())
        g["duplicates"] += int((diff == 0).sum())
        if self.period is None:
            return
        per_us = self.period * 1e6
        big = np.nonzero(diff > 1.5 * per_us)[0]
        if len(big):
            missing = np.rint(diff[big] / per_us).astype(np.int64) - 1
            g["count"] += len(big)
            g["frames_missing"] += int(missing.sum())
            g["largest_s"] = max(g["largest_s"], float(diff[big].max()) * 1e-6)
            base = seq[:-1]
            for i, m in zip(big.tolist(), missing.tolist()):
                if len(g["list"]) < MAX_LISTED:
                    g["list"].append({"t": float(base[i]) * 1e-6, "frames_missing": int(m),
                                      "gap_s": float(diff[i]) * 1e-6})

    def _events(self, d: np.ndarray, t: np.ndarray) -> None:
        ev = d["events"].astype(np.int64)
        names = self.event_names
        for b, name in enumerate(names):
            self.event_counts[name] += int(((ev >> b) & 1).sum())
        bit = {name: 1 << i for i, name in enumerate(names)}
        task = d["task"].astype(np.int64) if "task" in self.columns else None
        if self._start_xy is None and task is not None and self.has_pos:
            im = np.nonzero(np.isin(task, self._mission_ids))[0]
            if len(im):
                self._start_xy = (float(d["ref_x"][im[0]]), float(d["ref_y"][im[0]]))
        if "reached" not in bit or "nav_current" not in self.columns:
            return
        nc = d["nav_current"].astype(np.int64)
        prev = np.concatenate([[self._last_nc if self._last_nc is not None else nc[0]], nc[:-1]])
        self._last_nc = int(nc[-1])
        for i in np.nonzero(ev & bit["reached"])[0].tolist():
            # every advance of the current item follows its "reached" (navigator.py), and
            # several items can complete in one frame (a DO item, a waypoint then a land):
            # items prev..cur-1 are done; no advance means the item is reached and holding
            c0, c1 = int(prev[i]), int(nc[i])
            seqs = list(range(c0, c1)) if c1 > c0 else [c1]
            xy = ((float(d["ref_x"][i]), float(d["ref_y"][i])) if self.has_pos else None)
            land = task is not None and int(task[i]) in self._land_ids.tolist()
            holding, self._holding = self._holding, (c1 if c1 <= c0 else None)
            for k, seq in enumerate(seqs):
                if seq == holding:       # reached earlier, held, advanced now
                    continue
                self.items_reached.append(seq)
                # only the last item of the frame can be the land/RTL that started
                self.reached_xy.append((seq, xy, land and k == len(seqs) - 1))

    def _mse(self, t: np.ndarray, E: np.ndarray, flight: np.ndarray) -> np.ndarray:
        """Moving mean of |e|^2 over the flight frames of the last MSE_WINDOW_S."""
        n = len(t)
        W = max(1, int(round(MSE_WINDOW_S / (self.period or 0.005))))
        e2 = (E * E).sum(axis=1)
        ok = flight & np.isfinite(e2)
        a = np.concatenate([self._mse_tail_a, np.where(ok, e2, 0.0)])
        c = np.concatenate([self._mse_tail_c, ok.astype(float)])
        L = len(self._mse_tail_a)
        cs = np.concatenate([[0.0], np.cumsum(a)])
        cc = np.concatenate([[0.0], np.cumsum(c)])
        i = np.arange(L, L + n)
        lo = np.maximum(i + 1 - W, 0)
        s, k = cs[i + 1] - cs[lo], cc[i + 1] - cc[lo]
        out = np.where(ok & (k > 0), s / np.maximum(k, 1), np.nan)
        self._mse_tail_a, self._mse_tail_c = a[-(W - 1):] if W > 1 else a[:0], \
            c[-(W - 1):] if W > 1 else c[:0]
        return out

    # -- truth rows --------------------------------------------------------------------------
    def add_truth(self, tv: np.ndarray, d: Optional[np.ndarray], flight: Optional[np.ndarray]) -> None:
        if not len(tv):
            return
        names = tv.dtype.names
        if not set(TRUTH_P + TRUTH_EULER).issubset(names):
            return
        self.truth_frames += len(tv)
        tt = tv["t"].astype(float)
        TP = np.column_stack([tv[c].astype(float) for c in TRUTH_P])
        TE = np.column_stack([tv[c].astype(float) for c in TRUTH_EULER])
        self.truth_env.add(tt, np.column_stack([TP, TE]))
        self.truth_path.add(TP)
        if d is None or not len(d):
            return
        io, it = _join(d["t"], tt)
        if not len(io):
            return
        cols = self.columns
        if {f"p_{a}" for a in AXES} <= cols:
            P = np.column_stack([d[f"p_{a}"][io].astype(float) for a in AXES])
            self.est_pos.add(P - TP[it])
        if set(EULER) <= cols:
            A = np.column_stack([d[a][io].astype(float) for a in EULER])
            self.est_att.add(wrap_pi(A - TE[it]))
        if self.has_pos and flight is not None:
            f = flight[io]
            R = np.column_stack([d[f"ref_{a}"][io].astype(float) for a in AXES])
            self.track_truth.add((TP[it] - R)[f])

    # -- results -----------------------------------------------------------------------------
    def series(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        if self.env is None or not self.env.n:
            return np.zeros(0), {}
        t, Y = self.env.result()
        return t, {n: Y[:, i] for i, n in enumerate(self.series_names)}

    def truth_series(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        if not self.truth_env.n:
            return np.zeros(0), {}
        t, Y = self.truth_env.result()
        return t, {n: Y[:, i] for i, n in enumerate(TRUTH_P + TRUTH_EULER)}

    def param(self, suffix: str) -> Optional[float]:
        pre = CONTROLLER_PREFIX.get(self.controller or "")
        if pre is None:
            return None
        v = self.params.get(f"{pre}_{suffix}")
        return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else None

    def waypoints_reached(self) -> tuple[int, str]:
        """Positional waypoints among the reached items: exact from the mission (argument or
        ``meta["mission"]``), else a heuristic from the reference at each reached event."""
        items = _mission_items(self.mission if self.mission is not None else self.meta.get("mission"))
        if items is not None:
            wp = {s for s, is_wp in items.items() if is_wp}
            return len(set(self.items_reached) & wp), "mission"
        # heuristic: a waypoint moves the horizontal reference; takeoff (vertical), DO items,
        # delays and land/RTL (reached when they start) do not
        prev = self._start_xy
        count = 0
        seen = set()
        for seq, xy, land in self.reached_xy:
            if xy is None or land or seq in seen:
                continue
            seen.add(seq)
            if prev is None or math.dist(xy, prev) > 0.01:
                count += 1
            prev = xy
        return count, "heuristic"


def _mission_items(mission) -> Optional[dict[int, bool]]:
    """{seq: is a positional waypoint} from MissionItem list, Plan, or list of dicts."""
    if mission is None:
        return None
    if hasattr(mission, "mission"):
        mission = mission.mission
    from protocol.mission import horizontal_unset
    out = {}
    for it in mission:
        if isinstance(it, Mapping):
            seq, cmd = int(it["seq"]), int(it["command"])
            horiz = bool(it.get("horizontal", True))
        else:
            seq, cmd = int(it.seq), int(it.command)
            horiz = not horizontal_unset(it)
        out[seq] = cmd in (16, 19) and horiz           # NAV_WAYPOINT, NAV_LOITER_TIME
    return out


@dataclass
class FlightData:
    """Everything ``scan`` kept: per-vehicle data, formation distances, warnings."""

    vehicles: dict[int, VehicleData]
    logs: list[str]
    truth_log: Optional[str]
    truth_header: Any = None
    edges: list = field(default_factory=list)
    formation: dict = field(default_factory=dict)       # (i, j) -> Envelope
    formation_stats: dict = field(default_factory=dict)  # (i, j) -> _Stats(1)
    formation_source: str = ""
    warnings: list[str] = field(default_factory=list)


def scan(log_paths: Sequence[str], truth_path: Optional[str] = None,
         edges: Optional[Sequence[tuple[int, int, float]]] = None, mission=None,
         target: int = TARGET_POINTS) -> FlightData:
    """Stream the onboard logs (and the truth log) once, in time windows.

    Vehicles are keyed by system id (``meta["sysid"]``, else the digits of the file name);
    the truth log's ``vehicle`` column is sysid - 1. ``edges`` = [(i, j, d*_ij)] by system
    id. Damaged or truncated logs are read up to the damage; the reader's warning is
    re-issued and listed in ``FlightData.warnings``.
    """
    edges = [(int(i), int(j), float(ds)) for i, j, ds in (edges or [])]
    caught: list = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        data = _scan(list(log_paths), truth_path, edges, mission, target)
    for w in caught:
        msg = str(w.message)
        data.warnings.append(msg)
        for v in data.vehicles.values():
            if v.log and v.log in msg:
                v.truncated = True
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return data


def _scan(log_paths, truth_path, edges, mission, target) -> FlightData:
    streams: list[_Stream] = []
    vehicles: dict[int, VehicleData] = {}
    by_stream: dict[_Stream, VehicleData] = {}
    for k, path in enumerate(log_paths):
        s = _Stream(path)
        sid = _sysid_of(path, s.header)
        if sid is None:
            sid = k + 1
        if sid in vehicles:
            raise ValueError(f"{path}: system id {sid} already given by {vehicles[sid].log}; "
                             "pass the logs of one flight")
        v = VehicleData(sid, path, s.header, mission, target)
        vehicles[sid] = v
        by_stream[s] = v
        streams.append(s)
    truth = None
    if truth_path is not None:
        truth = _Stream(truth_path)
        streams.append(truth)
    data = FlightData(vehicles, list(log_paths), truth_path,
                      truth.header if truth is not None else None, edges)
    use_truth = truth is not None and "vehicle" in [c[0] for c in truth.header.columns]
    data.formation_source = "true" if use_truth else "estimated"
    for i, j, _ in edges:
        data.formation[(i, j)] = Envelope(1, target)
        data.formation_stats[(i, j)] = _Stats(1)
    for win in _windows(streams):
        rows: dict[int, np.ndarray] = {}
        flights: dict[int, Optional[np.ndarray]] = {}
        for s, d in win.items():
            if s is truth:
                continue
            v = by_stream[s]
            rows[v.sysid] = d
            flights[v.sysid] = v.add_onboard(d)
        tw = win.get(truth) if truth is not None else None
        tby: dict[int, np.ndarray] = {}
        if use_truth and tw is not None and len(tw):
            vid = tw["vehicle"].astype(np.int64)
            for idx in np.unique(vid).tolist():
                sid = idx + 1
                tby[sid] = tw[vid == idx]
                if sid not in vehicles:
                    vehicles[sid] = VehicleData(sid, None, None, mission, target)
                vehicles[sid].add_truth(tby[sid], rows.get(sid), flights.get(sid))
        for i, j, ds in edges:
            src = tby if use_truth else rows
            a, b = src.get(i), src.get(j)
            if a is None or b is None or not len(a) or not len(b):
                continue
            if use_truth:
                pa = np.column_stack([a[c].astype(float) for c in TRUTH_P])
                pb = np.column_stack([b[c].astype(float) for c in TRUTH_P])
            else:
                if not (vehicles[i].has_pos and vehicles[j].has_pos):
                    continue
                pa = np.column_stack([a[f"p_{x}"].astype(float) for x in AXES])
                pb = np.column_stack([b[f"p_{x}"].astype(float) for x in AXES])
            ia, ib = _join(a["t"], b["t"])
            if not len(ia):
                continue
            dist = np.linalg.norm(pa[ia] - pb[ib], axis=1)
            data.formation[(i, j)].add(a["t"][ia].astype(float), dist[:, None])
            data.formation_stats[(i, j)].add((dist - ds)[:, None])
    return data


# --- figures from logs ----------------------------------------------------------------------

def true_params_from(params=None) -> dict[str, float]:
    """The true values of the logged estimates for a Qball parameter record
    (sitl.qball.QballParams, default nominal): th_phi/th_theta = 1/J (chapters 3, 5) and
    a1..a3 per axis = theta*_i of (4.35) (chapter 4)."""
    from sitl.qball import QballParams
    from onboard.control.adaptive_attitude import abar
    p = params or QballParams()
    out = {"th_phi": 1.0 / p.inertia_kgm2[0], "th_theta": 1.0 / p.inertia_kgm2[1]}
    for axis, th in zip(EULER, abar(p)):
        for k, val in enumerate(th):
            out[f"a{k + 1}_{axis}"] = float(val)
    return out


def _vname(v: VehicleData) -> str:
    c = f" ({v.controller})" if v.controller else ""
    return f"vehicle {v.sysid}{c}"


def _ppb_bounds(v: VehicleData, t: np.ndarray, S: dict) -> dict:
    """{axis index: (t, upper, lower)} from the logged rho terms, else rebuilt from the
    controller's PPB parameters and the controller's start times (rho restarts at reset)."""
    if v.controller not in PPB_CONTROLLERS and not ({"rho_l", "rho_z"} & set(v.terms)):
        return {}
    out: dict[int, tuple] = {}
    for axes_idx, group, rho_term in (((0, 1), "PL", "rho_l"), ((2,), "PA", "rho_z")):
        du, dl = v.param(f"{group}_DELTA_UP"), v.param(f"{group}_DELTA_LOW")
        if du is None or dl is None:
            continue
        note = ""
        if f"term_{rho_term}" in S and _finite(S[f"term_{rho_term}"]):
            r = S[f"term_{rho_term}"]
        else:
            r0, rinf, k = v.param(f"{group}_RHO0"), v.param(f"{group}_RHO_INF"), v.param(f"{group}_K")
            if None in (r0, rinf, k) or not v.flight_starts:
                continue
            starts = np.asarray(v.flight_starts)
            j = np.searchsorted(starts, t, side="right") - 1
            tau = t - starts[np.maximum(j, 0)]
            r = np.where(j >= 0, (r0 - rinf) * np.exp(-k * np.maximum(tau, 0.0)) + rinf, np.nan)
            note = " (from parameters)"
        for i in axes_idx:
            out[i] = (t, du * r, -dl * r, note)
    return out


_THETA_RE = re.compile(r"^(th|a[123])_(phi|theta|psi)$")
_KAPPA_RE = re.compile(r"^kappa_(phi|theta|psi)_(\d+)$")
_PPB_RE = re.compile(r"^ppb_([xyz])$")


def _theta_figure(v: VehicleData, t, S, true_params, path) -> Optional[str]:
    est = {}
    keys = [k for k in v.terms if _THETA_RE.match(k)]
    keys.sort(key=lambda k: (_THETA_RE.match(k).group(1), EULER.index(_THETA_RE.match(k).group(2))))
    for k in keys:
        if _finite(S[f"term_{k}"]):
            est[k] = S[f"term_{k}"]
    if not est:
        return None
    tv = {}
    for k in est:
        for key in (k, f"term_{k}"):
            if true_params and key in true_params:
                tv[k] = float(true_params[key])
    labels, groups = {}, []
    for k in est:
        kind, axis = _THETA_RE.match(k).groups()
        sym = EULER_TEX[axis]
        labels[k] = (rf"$\hat{{\theta}}_{{{sym}}}$" if kind == "th"
                     else rf"$\hat{{\theta}}_{{{sym},{kind[1]}}}$")
    kinds = sorted({_THETA_RE.match(k).group(1) for k in est})
    for kind in kinds:
        names = [k for k in est if _THETA_RE.match(k).group(1) == kind]
        if kind == "th":
            for n in names:
                groups.append((labels[n] + r" [1/(kg m$^2$)]", [n]))
        else:
            groups.append((rf"$\hat{{\theta}}_{{i,{kind[1]}}}$", names))
    return plot_theta_hat(path, t, est, tv, groups, labels,
                          title=f"LS estimates " + r"$\hat{\theta}$" + f" — {_vname(v)}")


#: the stems of the figures ``plot_flight`` draws (per-vehicle ones get ``_v<sysid>``)
FIGURES = ("trajectory_3d", "position_tracking", "tracking_errors", "attitude_tracking",
           "attitude_errors", "attitude_estimation", "theta_hat", "control_inputs", "motor_pwm",
           "bump_weights", "ppb_ratios", "formation_distances", "mean_square_errors")


def _vehicle_figures(v: VehicleData, out_dir: str, true_params, want) -> list[str]:
    out: list[str] = []
    t, S = v.series()
    if not len(t):
        return out
    sfx = f"_v{v.sysid}"
    name = _vname(v)
    P = lambda stem: os.path.join(out_dir, f"{stem}{sfx}.png")  # noqa: E731
    if v.has_pos and want("position_tracking"):
        p = np.column_stack([S[f"p_{a}"] for a in AXES])
        r = np.column_stack([S[f"ref_{a}"] for a in AXES])
        out.append(plot_position_tracking(P("position_tracking"), t, p, r,
                                          title=f"Position tracking — {name}"))
    if v.has_pos and want("tracking_errors"):
        e = np.column_stack([S[f"e_{a}"] for a in AXES])
        bounds = _ppb_bounds(v, t, S)
        out.append(plot_tracking_errors(P("tracking_errors"), t, e, bounds,
                                        title=f"Tracking errors{' and PPB bounds' if bounds else ''}"
                                              f" — {name}"))
    if v.has_att:
        eu = np.column_stack([S[a] for a in EULER])
        ed = np.column_stack([S[f"{a}_d"] for a in EULER])
        filt = f", {v.attitude_filter} filter" if v.attitude_filter else ""
    if v.has_att and want("attitude_tracking"):
        out.append(plot_attitude_tracking(P("attitude_tracking"), t, eu, ed,
                                          title=f"Attitude tracking — {name}"))
    if v.has_att and want("attitude_errors"):
        ee = np.column_stack([S[f"e_{a}"] for a in EULER])
        out.append(plot_attitude_errors(P("attitude_errors"), t, ee,
                                        title=f"Attitude tracking errors — {name}{filt}"))
    if v.has_att and want("attitude_estimation"):
        tt, T = v.truth_series()
        if len(tt):
            out.append(plot_attitude_estimation(
                P("attitude_estimation"), t, eu, tt, np.column_stack([T[c] for c in TRUTH_EULER]),
                title=f"Attitude estimation{filt} vs truth — {name}",
                est_label=f"({v.attitude_filter})" if v.attitude_filter else "estimate"))
    th = _theta_figure(v, t, S, true_params, P("theta_hat")) if want("theta_hat") else None
    if th:
        out.append(th)
    u_names = [f"u_{a}" for a in (*EULER, "z")]
    if all(n in S for n in u_names) and want("control_inputs"):
        lim = v.param("U_ATT_MAX") or v.param("A_U_ATT_MAX") or U_ATT_MAX
        limits = {0: lim, 1: lim, 2: lim}
        out.append(plot_control_inputs(P("control_inputs"), t, np.column_stack([S[n] for n in u_names]),
                                       limits=limits, title=f"Control inputs u — {name}"))
    pw = [f"pwm{i}" for i in range(1, 5)]
    if all(n in S for n in pw) and want("motor_pwm"):
        out.append(plot_motor_pwm(P("motor_pwm"), t, np.column_stack([S[n] for n in pw]),
                                  title=f"Motor PWM inputs " + r"$v_r$" + f" — {name}"))
    kap: dict[str, dict[int, np.ndarray]] = {}
    for k in v.terms:
        m = _KAPPA_RE.match(k)
        if m and _finite(S[f"term_{k}"]):
            kap.setdefault(m.group(1), {})[int(m.group(2))] = S[f"term_{k}"]
    if kap and want("bump_weights"):
        out.append(plot_bump_weights(P("bump_weights"), t, kap,
                                     title=f"AMC bump weights " + r"$\kappa^h$" + f" — {name}"))
    ratios = {rf"$e_{m.group(1)}$": S[f"term_{k}"] for k in v.terms
              if (m := _PPB_RE.match(k)) and _finite(S[f"term_{k}"])}
    if ratios and want("ppb_ratios"):
        out.append(plot_ratios(P("ppb_ratios"), t, ratios,
                               title=f"PPB error ratios (< 1 inside the bounds) — {name}"))
    return out


def plot_flight(log_paths: list[str], out_dir: str, truth_path: Optional[str] = None,
                true_params: Optional[dict] = None,
                edges: Optional[list[tuple[int, int, float]]] = None,
                data: Optional[FlightData] = None,
                figures: Optional[Sequence[str]] = None) -> list[str]:
    """Every figure that applies to the logs, as PNGs in ``out_dir``; returns their paths.

    ``true_params`` maps estimate names (the controller's term names: th_phi, a1_phi, ...)
    to their true values (see ``true_params_from``); ``edges`` = [(i, j, d*_ij)] by system
    id draws the formation distances. ``data`` reuses an earlier ``scan`` (its edges are
    used); ``figures`` limits the output to those stems of ``FIGURES``.
    """
    if figures is not None:
        unknown = set(figures) - set(FIGURES)
        if unknown:
            raise ValueError(f"unknown figures {sorted(unknown)}; choose from {', '.join(FIGURES)}")

    def want(stem: str) -> bool:
        return figures is None or stem in figures

    if data is None:
        data = scan(log_paths, truth_path, edges)
    os.makedirs(out_dir, exist_ok=True)
    out: list[str] = []
    vs = [data.vehicles[k] for k in sorted(data.vehicles)]
    tracks = {}
    for v in vs:
        act = v.truth_path.result() if v.truth_path.n else None
        des = None
        if v.path_sampler is not None and v.path_sampler.n:
            rows = v.path_sampler.result()
            des = rows[:, 3:6]
            if act is None:
                act = rows[:, 0:3]
                alabel = f"$p_{{{v.sysid}}}$ estimated"
            else:
                alabel = f"$p_{{{v.sysid}}}$ true"
        else:
            alabel = f"$p_{{{v.sysid}}}$ true"
        if act is None and des is None:
            continue
        tracks[f"V{v.sysid}"] = {"actual": act, "desired": des, "actual_label": alabel,
                                 "desired_label": f"$p_{{{v.sysid},d}}$ desired"}
    if tracks and want("trajectory_3d"):
        n = len(tracks)
        title = "3D motion" if n == 1 else f"3D formation motion ({n} vehicles)"
        out.append(plot_trajectory_3d(os.path.join(out_dir, "trajectory_3d.png"), tracks, title=title))
    for v in vs:
        out += _vehicle_figures(v, out_dir, true_params, want)
    dist = {}
    dstar = {}
    for (i, j, ds) in data.edges:
        env = data.formation.get((i, j))
        if env is not None and env.n:
            t, Y = env.result()
            dist[(i, j)] = (t, Y[:, 0])
            dstar[(i, j)] = ds
    if dist and want("formation_distances"):
        out.append(plot_formation_distances(os.path.join(out_dir, "formation_distances.png"), dist,
                                            dstar, title=f"Formation distances ({data.formation_source})",
                                            source=f" {data.formation_source}"))
    mse = {}
    for v in vs:
        t, S = v.series()
        if "mse" in S and _finite(S["mse"]):
            mse[_vname(v)] = (t, S["mse"])
    if mse and want("mean_square_errors"):
        out.append(plot_mean_square_errors(
            os.path.join(out_dir, "mean_square_errors.png"), mse,
            title=f"Mean-square tracking errors ({MSE_WINDOW_S:g} s moving window)"))
    return out


# --- summary --------------------------------------------------------------------------------

def _vehicle_summary(v: VehicleData) -> dict:
    per = v.period or 0.0
    wp, src = v.waypoints_reached()
    modes_s = {}
    for m, c in v.modes.frames.items():
        lab = _mode_label(m)
        modes_s[lab] = modes_s.get(lab, 0.0) + c * per
    gaps = dict(v.gaps)
    gaps["list"] = list(gaps["list"])
    out = {
        "log": v.log, "sysid": v.sysid, "controller": v.controller,
        "attitude_filter": v.attitude_filter, "terms": list(v.terms),
        "records": v.records, "t_start": v.t_start, "t_end": v.t_end,
        "duration_s": (v.t_end - v.t_start) if v.t_start is not None else 0.0,
        "frame_period_s": v.period, "truncated": v.truncated, "gaps": gaps,
        "modes": [_mode_label(m) for m in v.modes.seen],
        "mode_transitions": v.modes.list, "mode_transitions_total": v.modes.count,
        "time_in_mode_s": modes_s,
        "tasks": [v.task_tr.decode(x) for x in v.task_tr.seen],
        "task_transitions": v.task_tr.list,
        "arming": v.armed_tr.list,
        "armed_s": v.armed_tr.frames.get(1, 0) * per,
        "flight_s": v.flight_frames * per,
        "events": dict(v.event_counts),
        "items_reached": list(v.items_reached),
        "waypoints_reached": wp, "waypoints_reached_source": src,
        "tracking": v.track.as_dict(AXES),
        "saturation_fraction": (v.sat_flight / v.flight_frames) if v.flight_frames else None,
        "saturation_fraction_all": (v.sat_all / v.records) if v.records else None,
    }
    if v.truth_frames:
        out["truth_frames"] = v.truth_frames
        out["tracking_truth"] = v.track_truth.as_dict(AXES)
        out["estimation_truth"] = {"position": v.est_pos.as_dict(AXES),
                                   "attitude": v.est_att.as_dict(EULER, "rad")}
    return out


def summary(log_paths: Sequence[str], truth_path: Optional[str] = None, *,
            mission=None, edges: Optional[Sequence[tuple[int, int, float]]] = None,
            data: Optional[FlightData] = None) -> dict:
    """Numbers of a flight, streamed (JSON-serialisable).

    Per vehicle (``"per_vehicle"``, keyed by system id as a string): duration, records,
    frame period, gaps in time_usec (frames missing), PX4 modes and their transitions,
    tasks, arming, event counts, items reached (sequence numbers inferred from
    ``nav_current`` at each "reached" event) and the waypoints among them (exact when
    ``mission`` -- a MissionItem list or Plan -- or ``meta["mission"]`` is available,
    else a heuristic), tracking error |p - ref| over the flight frames (armed, flight
    task), saturation fraction; with a truth log also tracking against truth and the
    estimation errors. Top level: vehicles, controller(s), overall duration, warnings,
    formation distance errors for ``edges``.
    """
    if data is None:
        data = scan(log_paths, truth_path, edges, mission)
    elif mission is not None:
        for v in data.vehicles.values():
            v.mission = mission
    per = {str(k): _vehicle_summary(data.vehicles[k]) for k in sorted(data.vehicles)}
    onboard = [s for s in per.values() if s["log"]]
    ctrls = {k: s["controller"] for k, s in per.items() if s["log"]}
    names = set(ctrls.values())
    starts = [s["t_start"] for s in onboard if s["t_start"] is not None]
    ends = [s["t_end"] for s in onboard if s["t_end"] is not None]
    out = {
        "logs": list(data.logs), "truth_log": data.truth_log,
        "vehicles": [int(k) for k in per],
        "controller": names.pop() if len(names) == 1 else None,
        "controllers": ctrls,
        "t_start": min(starts) if starts else None,
        "t_end": max(ends) if ends else None,
        "duration_s": max((s["duration_s"] for s in onboard), default=0.0),
        "waypoints_reached": sum(s["waypoints_reached"] for s in onboard),
        "warnings": list(data.warnings),
        "per_vehicle": per,
    }
    if data.edges:
        fm = {}
        for (i, j, ds) in data.edges:
            st = data.formation_stats[(i, j)]
            d = st.as_dict(["d"])
            fm[f"{i}-{j}"] = {"d_star_m": ds, "frames": st.n,
                              "rms_error_m": d["rms_m"] if d else None,
                              "max_error_m": d["max_m"] if d else None}
        out["formation"] = {"source": data.formation_source, "edges": fm}
    return out
