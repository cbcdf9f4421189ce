"""Evaluators of the thesis's experiments: metrics, claims and figures from the logs.

Each takes the scenario, the per-case data (gcs.scenario.CaseData, the tracking window
with ground truth) and the output directory, and returns (metrics, claims, figures).
Claims are the thesis's statements, checked on this run; a claim that does not hold
is reported as false, never tuned into holding.
"""

from __future__ import annotations

import math
import os
from typing import Callable

import numpy as np

from gcs.scenario import CaseData, Scenario
from onboard.control import registry
from onboard.control.gains import with_overrides
from onboard.parameters import VehicleParameters
from sitl.config import world_from_dict


def _errors(d: CaseData, scn: Scenario) -> np.ndarray:
    """p - p_d(t) (4.10) against the analytic reference, per frame."""
    pd = np.array([scn.reference.sample(t)[0] for t in d.t])
    return d.p - pd


def _true_params(d: CaseData):
    return world_from_dict(d.world, 1).params[0]


def _case_gains(d: CaseData, scn: Scenario):
    """The gains dataclass the case's controller flew with (defaults + the case's params)."""
    case = next(c for c in scn.cases if c.name == d.name)
    vp = VehicleParameters(case.controller)
    for k, v in case.params.items():
        vp.store.set(k, v)
    return with_overrides(registry.GAINS[case.controller](), vp.controller_gains(case.controller))


def ppb_ratio(e: np.ndarray, t: np.ndarray, lateral, altitude) -> np.ndarray:
    """|e_j| over its one-sided bound of (4.12), rho of (4.11), per frame and axis."""
    out = np.empty_like(e)
    for j, pp in ((0, lateral), (1, lateral), (2, altitude)):
        rho = (pp.rho0_m - pp.rho_inf_m) * np.exp(-pp.k_1ps * t) + pp.rho_inf_m
        ej = e[:, j]
        out[:, j] = np.where(ej >= 0, ej / (pp.delta_up * rho), -ej / (pp.delta_low * rho))
    return out


def batch_inertia_ls(d: CaseData, axis: int, P, lam: float = 2.0) -> float:
    """theta = 1/J fitted by batch least squares to the same parametric model (3.22) the
    online identifier uses, on the logged estimated rate and applied input: what the data
    over the whole window can tell, for comparison with the online estimate."""
    from onboard.control.ls_identification import DiscreteFilter, _poly
    b, sK, h = P.motor_bandwidth_radps, 2.0 * P.arm_length_m * P.armature_gain_N, 0.005
    log = d.log
    rate = log["dphi"] if axis == 0 else log["dtheta"]
    u = (log["pwm1"] - log["pwm2"]) / 2 if axis == 0 else (log["pwm3"] - log["pwm4"]) / 2
    fz = DiscreteFilter([1.0, 0.0], [1.0, lam], h, "foh")
    fp = DiscreteFilter([sK * b], _poly([-lam, -b]), h, "zoh")
    z = np.array([fz.step(float(r), h) for r in rate])
    ph = np.array([fp.step(float(x), h) for x in np.r_[0.0, u[:-1]]])
    z, ph = z[200:], ph[200:]
    return float(np.dot(z, ph) / np.dot(ph, ph))


def total_variation(x: np.ndarray) -> float:
    return float(np.abs(np.diff(x)).sum())


def _figures(scn: Scenario, data: dict[str, CaseData], out_dir: str, **kw) -> list[str]:
    from gcs import scenario_figures
    return scenario_figures.draw(scn, data, out_dir, **kw)


# --- Chapter 3: attitude tracking, Kalman vs complementary --------------------------------------

def ch3_attitude(scn: Scenario, data: dict[str, CaseData], out_dir: str):
    settle = float(scn.settings.get("settle_s", 10.0))
    metrics: dict = {}
    for name, d in data.items():
        ed = np.array([scn.reference.attitude(t) for t in d.t])
        w = d.t >= settle
        err = d.euler - ed
        dt = np.diff(d.t, prepend=d.t[0])
        P = _true_params(d)
        metrics[f"mse_roll_{name}"] = float(np.mean(err[w, 0] ** 2))
        metrics[f"mse_pitch_{name}"] = float(np.mean(err[w, 1] ** 2))
        # Table 3.4's "average consumption by u_phi": mean |u| over the tracking window
        metrics[f"effort_roll_{name}"] = float(np.sum(np.abs(d.u[w, 0]) * dt[w]) / np.sum(dt[w]))
        metrics[f"effort_pitch_{name}"] = float(np.sum(np.abs(d.u[w, 1]) * dt[w]) / np.sum(dt[w]))
        th = d.term("th_phi")
        if th is not None:
            metrics[f"theta_hat_final_{name}"] = float(th[-1])
            metrics[f"theta_hat_final_pitch_{name}"] = float(d.term("th_theta")[-1])
        metrics[f"theta_batch_ls_{name}"] = batch_inertia_ls(d, 0, P)
        metrics["theta_true"] = 1.0 / P.inertia_kgm2[0]
        metrics["theta_true_pitch"] = 1.0 / P.inertia_kgm2[1]
    k, c = scn.settings.get("kalman_case", "kalman"), scn.settings.get("complementary_case", "complementary")
    theta_ok = all(abs(metrics[f"theta_hat_final_{n}"] - metrics["theta_true"]) <= 0.1 * metrics["theta_true"]
                   for n in data if f"theta_hat_final_{n}" in metrics)
    metrics["theta_hat_final"] = metrics.get(f"theta_hat_final_{k}")
    claims = {
        "kalman_mse_below_complementary_roll": metrics[f"mse_roll_{k}"] < metrics[f"mse_roll_{c}"],
        "kalman_mse_below_complementary_pitch": metrics[f"mse_pitch_{k}"] < metrics[f"mse_pitch_{c}"],
        "theta_hat_within_10pct_of_true": theta_ok,
    }
    return metrics, claims, _figures(scn, data, out_dir, attitude=True)


# --- Chapter 4: spiral with PPB, proposed vs benchmarks ------------------------------------------

def ch4_spiral(scn: Scenario, data: dict[str, CaseData], out_dir: str):
    metrics: dict = {}
    ppb_cases = scn.settings.get("ppb_cases", ["proposed", "benchmark3"])
    for name, d in data.items():
        e = _errors(d, scn)
        n = np.linalg.norm(e, axis=1)
        metrics[f"rms_error_m_{name}"] = float(np.sqrt(np.mean(n ** 2)))
        metrics[f"max_error_m_{name}"] = float(n.max())
        after = d.t >= float(scn.settings.get("steady_after_s", 30.0))
        metrics[f"rms_error_steady_m_{name}"] = float(np.sqrt(np.mean(n[after] ** 2))) if after.any() else None
        g = _case_gains(d, scn)
        if hasattr(g, "ppb_lateral") and (name in ppb_cases):
            r = ppb_ratio(e, d.t, g.ppb_lateral, g.ppb_altitude)
            metrics[f"max_ppb_ratio_{name}"] = float(r.max())
            metrics[f"max_ppb_ratio_axes_{name}"] = [float(x) for x in r.max(axis=0)]
    claims = {f"max_ppb_ratio_below_1_{n}": metrics[f"max_ppb_ratio_{n}"] < 1.0
              for n in ppb_cases if f"max_ppb_ratio_{n}" in metrics}
    return metrics, claims, _figures(scn, data, out_dir, ppb=True)


def ch4_adaptive(scn: Scenario, data: dict[str, CaseData], out_dir: str):
    """Indirect (4.4.2) vs direct (4.6) adaptive attitude on the spiral: both track."""
    metrics: dict = {}
    tol = float(scn.settings.get("track_rms_m", 0.3))
    after = float(scn.settings.get("steady_after_s", 20.0))
    claims = {}
    for name, d in data.items():
        n = np.linalg.norm(_errors(d, scn), axis=1)
        w = d.t >= after
        metrics[f"rms_error_m_{name}"] = float(np.sqrt(np.mean(n ** 2)))
        metrics[f"rms_error_after_{int(after)}s_m_{name}"] = float(np.sqrt(np.mean(n[w] ** 2)))
        metrics[f"max_error_m_{name}"] = float(n.max())
        claims[f"tracks_{name}"] = metrics[f"rms_error_after_{int(after)}s_m_{name}"] < tol
    return metrics, claims, _figures(scn, data, out_dir)


# --- Chapter 5: ALQC vs AMC transient ------------------------------------------------------------

def ch5_transient(scn: Scenario, data: dict[str, CaseData], out_dir: str):
    window = float(scn.settings.get("transient_s", 50.0))
    metrics: dict = {}
    for name, d in data.items():
        n = np.linalg.norm(_errors(d, scn), axis=1)
        w = d.t <= window
        metrics[f"peak_error_{name}_m"] = float(n[w].max())
        metrics[f"rms_error_{name}_m"] = float(np.sqrt(np.mean(n ** 2)))
        # total variation of the attitude inputs u_phi, u_theta: chattering in the sense of 5.8.4
        metrics[f"control_tv_{name}"] = total_variation(d.u[:, 0]) + total_variation(d.u[:, 1])
        th = d.term("th_phi")
        if th is not None:
            metrics[f"theta_hat_final_{name}"] = float(th[-1])
    a, m = scn.settings.get("alqc_case", "alqc"), scn.settings.get("amc_case", "amc")
    metrics["theta_true"] = 1.0 / _true_params(next(iter(data.values()))).inertia_kgm2[0]
    margin = float(scn.settings.get("smoother_margin", 0.0))
    claims = {}
    for sfx in ("", "_p0_printed"):
        if a + sfx in data and m + sfx in data:
            ratio = metrics[f"control_tv_{m}{sfx}"] / metrics[f"control_tv_{a}{sfx}"]
            metrics[f"control_tv_ratio_amc_to_alqc{sfx}"] = ratio
            claims[f"amc_smoother_than_alqc{sfx}"] = ratio < 1.0 - margin
    return metrics, claims, _figures(scn, data, out_dir, bumps=True)


# --- Chapter 6: fixed-wing spiral surveillance --------------------------------------------------

def ch6_fixedwing(scn: Scenario, data: dict[str, CaseData], out_dir: str):
    """Lateral tracking of the surveillance spiral (6.6.1) by the LQT (6.19)-(6.20)."""
    from sitl.fixedwing import VMAX_BY_ROLE
    metrics: dict = {}
    claims = {}
    settle = float(scn.settings.get("settle_s", 0.0))
    for name, d in data.items():
        pd = np.array([scn.reference.sample(t)[0] for t in d.t])
        w = d.t >= settle
        lat = np.hypot(d.p[:, 0] - pd[:, 0], d.p[:, 1] - pd[:, 1])
        # heading error against the reference heading (6.9) the controller computed
        e_psi = (d.euler[:, 2] - d.euler_d[:, 2] + math.pi) % (2 * math.pi) - math.pi
        metrics[f"rms_lateral_error_m_{name}"] = float(np.sqrt(np.mean(lat[w] ** 2)))
        metrics[f"max_lateral_error_m_{name}"] = float(lat[w].max())
        metrics[f"rms_heading_error_rad_{name}"] = float(np.sqrt(np.mean(e_psi[w] ** 2)))
        v_c, w_c = d.u[:, 0], d.u[:, 1]
        vmax = VMAX_BY_ROLE["leader"]
        metrics[f"v_c_range_{name}"] = [float(v_c.min()), float(v_c.max())]
        metrics[f"w_c_range_{name}"] = [float(w_c.min()), float(w_c.max())]
        claims[f"commands_within_table_6_1_{name}"] = bool(
            v_c.min() >= 5.0 - 1e-6 and v_c.max() <= vmax + 1e-6 and np.abs(w_c).max() <= 1.2 + 1e-6)
    first = next(iter(data))
    metrics["rms_lateral_error_m"] = metrics[f"rms_lateral_error_m_{first}"]
    metrics["rms_heading_error_rad"] = metrics[f"rms_heading_error_rad_{first}"]
    return metrics, claims, _figures(scn, data, out_dir, fixedwing=True)


# --- Chapters 5 and 6: formations ---------------------------------------------------------------

def formation_metrics(scn: Scenario, results: dict, out_dir: str, form):
    """Edge errors |d_ij - d*_ij| per case and edge: max, max and rms over the first
    ``transient_s``, rms and max after it; claims: after the transient every edge within
    ``tolerance`` of d*, and (when both are flown) AMC's first-transient rms errors below
    ALQC's."""
    T = float(scn.settings.get("transient_s", 50.0))
    tol = float(scn.settings.get("tolerance", 0.05))
    dstar = {f"{e.follower}-{e.neighbour}": e.distance for e in form.edges}
    metrics: dict = {}
    claims: dict = {}
    for name, r in results.items():
        t = np.asarray(r["series"]["t"])
        late, early = t >= T, t < T
        worst_rel = 0.0
        per_edge = {}
        for edge, errs in r["series"]["edge_errors"].items():
            e = np.abs(np.asarray(errs))
            per_edge[edge] = {
                "edge_error_max_m": float(e.max()),
                "edge_error_max_first_transient_m": float(e[early].max()) if early.any() else None,
                "edge_error_rms_first_transient_m": float(np.sqrt(np.mean(e[early] ** 2))) if early.any() else None,
                "edge_error_rms_after_transient_m": float(np.sqrt(np.mean(e[late] ** 2))) if late.any() else None,
                "edge_error_max_after_transient_m": float(e[late].max()) if late.any() else None,
                "d_star_m": dstar[edge]}
            if late.any():
                worst_rel = max(worst_rel, float(e[late].max()) / dstar[edge])
        metrics[f"edges_{name}"] = per_edge
        metrics[f"edge_error_max_m_{name}"] = max(v["edge_error_max_m"] for v in per_edge.values())
        metrics[f"edge_error_max_first_{int(T)}s_m_{name}"] = max(
            (v["edge_error_max_first_transient_m"] or 0.0) for v in per_edge.values())
        metrics[f"edge_error_rms_first_{int(T)}s_m_{name}"] = float(np.sqrt(np.mean(
            [(v["edge_error_rms_first_transient_m"] or 0.0) ** 2 for v in per_edge.values()])))
        rms_after = [v["edge_error_rms_after_transient_m"] for v in per_edge.values()
                     if v["edge_error_rms_after_transient_m"] is not None]
        metrics[f"edge_error_rms_after_{int(T)}s_m_{name}"] = float(np.sqrt(np.mean(np.square(rms_after)))) if rms_after else None
        metrics[f"worst_relative_edge_error_after_{int(T)}s_{name}"] = worst_rel
        claims[f"edges_within_{int(tol * 100)}pct_after_{int(T)}s_{name}"] = bool(late.any()) and worst_rel < tol
    if "alqc" in results and "amc" in results:
        # the maximum of the first seconds is the initial shape error (t = 0), the same for
        # both by construction: compare the rms over the transient instead
        a = metrics[f"edge_error_rms_first_{int(T)}s_m_alqc"]
        m = metrics[f"edge_error_rms_first_{int(T)}s_m_amc"]
        claims[f"amc_first_{int(T)}s_errors_below_alqc"] = m < a
    return metrics, claims, _formation_figures(results, out_dir, form)


def _formation_figures(results: dict, out_dir: str, form) -> list[str]:
    """Per case: the vehicles' paths (Figs 5.6/5.7/6.7) and d_ij(t) against d*_ij (5.8/5.9/6.8)."""
    from gcs import plots
    figs = []
    for name, r in results.items():
        t = np.asarray(r["series"]["t"])
        pos = r["series"]["positions"]
        if not len(t):
            continue
        tracks = {f"V{i}": {"actual": np.array([row[i] for row in pos if i in row])} for i in form.ids}
        plot = plots.plot_paths_2d if form.dimension == 2 else plots.plot_trajectory_3d
        figs.append(plot(os.path.join(out_dir, f"{name}_paths.png"), tracks, title=f"{name}: formation paths"))
        dist, dstar = {}, {}
        for e in form.edges:
            d = [math.dist(row[e.follower], row[e.neighbour]) for row in pos]
            dist[(e.follower, e.neighbour)] = (t, np.asarray(d))
            dstar[(e.follower, e.neighbour)] = e.distance
        figs.append(plots.plot_formation_distances(os.path.join(out_dir, f"{name}_distances.png"),
                                                   dist, dstar, title=f"{name}: formation distances"))
    return figs


EXPERIMENTS: dict[str, Callable] = {
    "ch5_formation": formation_metrics,
    "ch6_formation": formation_metrics,
    "ch6_fixedwing": ch6_fixedwing,
    "ch3_attitude": ch3_attitude,
    "ch4_spiral": ch4_spiral,
    "ch4_adaptive": ch4_adaptive,
    "ch5_transient": ch5_transient,
}
