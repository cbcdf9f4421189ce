"""Thesis-style figures of a scenario run: every case's own figures (gcs.plots.plot_flight)
and the comparisons the thesis draws across controllers (Figs 3.13/3.14, 4.3/4.4, 5.8-5.11)."""

from __future__ import annotations

import math
import os

import numpy as np

from gcs import plots
from sitl.config import world_from_dict


def draw(scn, data: dict, out_dir: str, ppb: bool = False, attitude: bool = False, bumps: bool = False,
         fixedwing: bool = False) -> list[str]:
    figs: list[str] = []
    for name, d in data.items():
        run_dir = os.path.join(out_dir, name)
        flight_log = os.path.join(run_dir, "vehicle1.qlog")
        truth = os.path.join(run_dir, "truth.qlog")
        true = None if fixedwing else plots.true_params_from(world_from_dict(d.world, 1).params[0])
        figs += plots.plot_flight([flight_log], os.path.join(run_dir, "figures"),
                                  truth_path=truth if os.path.exists(truth) else None, true_params=true)
    if not data:
        return figs
    cases = list(data.values())
    if attitude:
        panels = []
        for k, axis in enumerate(("phi", "theta")):
            lines = []
            for d in cases:
                ed = np.array([scn.reference.attitude(t) for t in d.t])
                lines.append(plots.Line(d.t, d.euler[:, k] - ed[:, k], d.label))
            panels.append(plots.Panel(rf"$e_\{axis}$ [rad]", lines))
        figs.append(plots.plot_time_series(os.path.join(out_dir, "attitude_errors_compared.png"), panels,
                                           "Attitude tracking errors (Figs 3.13/3.14)"))
        figs.append(plots.plot_time_series(
            os.path.join(out_dir, "attitude_inputs_compared.png"),
            [plots.Panel(rf"$u_\{a}$", [plots.Line(d.t, d.u[:, k], d.label) for d in cases])
             for k, a in enumerate(("phi", "theta"))],
            "Attitude control inputs (Figs 3.15/3.16)"))
        return figs
    if fixedwing:
        for d in cases:
            pd = np.array([scn.reference.sample(t)[0] for t in d.t])
            figs.append(plots.plot_paths_2d(
                os.path.join(out_dir, f"surveillance_path_{d.name}.png"),
                {d.label: {"actual": d.p, "desired": pd}}, "Spiral surveillance (Fig. 6.2)"))
            figs.append(plots.plot_time_series(
                os.path.join(out_dir, f"commands_{d.name}.png"),
                [plots.Panel(r"$v_c$ [m/s]", [plots.Line(d.t, d.u[:, 0], d.label)],
                             hlines=[(5.0, r"$v_{min}$", None), (7.0, r"$v_{max}$", None)]),
                 plots.Panel(r"$\omega_c$ [rad/s]", [plots.Line(d.t, d.u[:, 1], d.label)],
                             hlines=[(1.2, r"$\pm\omega_{max}$", None), (-1.2, None, None)]),
                 plots.Panel(r"$\psi$, $\psi_d$ [rad]", [plots.Line(d.t, d.euler[:, 2], r"$\psi$"),
                                                        plots.Line(d.t, d.euler_d[:, 2], r"$\psi_d$ (6.9)")])],
                "Commands within Table 6.1 and heading tracking (Figs 6.4-6.6)"))
        return figs
    # position-tracking experiments: errors per axis for every case (Fig. 4.3), with the
    # proposed controller's funnel when PPB applies (Fig. 4.4)
    panels = []
    for k, axis in enumerate("xyz"):
        lines = []
        for d in cases:
            pd = np.array([scn.reference.sample(t)[0] for t in d.t])
            lines.append(plots.Line(d.t, d.p[:, k] - pd[:, k], d.label))
        panels.append(plots.Panel(rf"$e_{axis}$ [m]", lines))
    if ppb:
        from gcs.experiments import _case_gains
        first = cases[0]
        g = _case_gains(first, scn)
        if hasattr(g, "ppb_lateral"):
            for k, pp in ((0, g.ppb_lateral), (1, g.ppb_lateral), (2, g.ppb_altitude)):
                rho = (pp.rho0_m - pp.rho_inf_m) * np.exp(-pp.k_1ps * first.t) + pp.rho_inf_m
                panels[k].lines += [plots.Line(first.t, pp.delta_up * rho, r"$\bar\delta\rho(t)$",
                                               {"color": "k", "linestyle": "--", "linewidth": 0.9}),
                                    plots.Line(first.t, -pp.delta_low * rho, r"$-\underline{\delta}\rho(t)$",
                                               {"color": "k", "linestyle": "-.", "linewidth": 0.9})]
    figs.append(plots.plot_time_series(os.path.join(out_dir, "tracking_errors_compared.png"), panels,
                                       "Tracking errors, all controllers (Figs 4.3/4.4)"))
    tracks = {}
    for d in cases:
        pd = np.array([scn.reference.sample(t)[0] for t in d.t])
        tracks[d.label] = {"actual": d.p, "desired": pd}
    figs.append(plots.plot_trajectory_3d(os.path.join(out_dir, "trajectories_compared.png"), tracks,
                                         f"{scn.description}"))
    if bumps:
        figs.append(plots.plot_time_series(
            os.path.join(out_dir, "attitude_inputs_compared.png"),
            [plots.Panel(rf"$u_\{a}$", [plots.Line(d.t, d.u[:, k], d.label) for d in cases])
             for k, a in enumerate(("phi", "theta"))],
            "Attitude inputs: smoothness of ALQC vs AMC (5.8.4)"))
        est = {}
        for d in cases:
            th = d.term("th_phi")
            if th is not None:
                est[rf"$\hat\theta_\phi$ {d.label}"] = (d.t, th)
        if est:
            true = 1.0 / world_from_dict(cases[0].world, 1).params[0].inertia_kgm2[0]
            figs.append(plots.plot_time_series(
                os.path.join(out_dir, "theta_hat_compared.png"),
                [plots.Panel(r"$\hat\theta$ [1/(kg m$^2$)]", [plots.Line(t, y, lab) for lab, (t, y) in est.items()],
                             hlines=[(true, r"$\theta^*$", None)])],
                "LS estimates (Fig. 5.13)"))
    return figs
