"""gcs/plots.py: thesis-style figures and the log summary, on a real flight and on
hand-made logs with known answers (docs/plots.md)."""

import json
import math
import os

import numpy as np
import pytest

from gcs import missions, plots
from gcs.fly import fly
from gcs.launcher import SwarmSpec
from onboard.recorder import BASE_COLUMNS, EVENTS, TASKS
from protocol import flightlog
from protocol.flightlog import FlightLogWriter
from protocol.modes import FlightMode

pytestmark = pytest.mark.timeout(120)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
DT = 0.005


def assert_png(path, min_bytes=10_000):
    assert os.path.exists(path), path
    with open(path, "rb") as f:
        head = f.read(8)
    assert head == PNG_MAGIC, path
    assert os.path.getsize(path) > min_bytes, (path, os.path.getsize(path))


# --- a real flight ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("plots")
    plan = missions.load_default()
    out = fly(plan.mission, plan.home, SwarmSpec(port_offset=310, log_dir=str(tmp / "logs")))
    assert out["error"] is None, out["error"]
    out["plan"] = plan
    out["fig_dir"] = str(tmp / "figs")
    return out


@pytest.fixture(scope="module")
def flight_figures(flight):
    return plots.plot_flight(flight["flight_logs"], flight["fig_dir"], truth_path=flight["truth_log"],
                             true_params=plots.true_params_from())


def test_flight_figures_are_valid_pngs(flight, flight_figures):
    names = {os.path.basename(p) for p in flight_figures}
    expected = {"trajectory_3d.png", "position_tracking_v1.png", "tracking_errors_v1.png",
                "attitude_tracking_v1.png", "attitude_errors_v1.png", "attitude_estimation_v1.png",
                "control_inputs_v1.png", "motor_pwm_v1.png", "mean_square_errors.png"}
    assert expected <= names, expected - names
    for p in flight_figures:
        assert os.path.dirname(p) == flight["fig_dir"]
        assert_png(p)


def test_flight_summary_matches_the_flight_and_the_log(flight):
    logs = flight["flight_logs"]
    s = plots.summary(logs, flight["truth_log"])
    json.dumps(s)                                       # JSON-serialisable as it is
    _, d = flightlog.read(logs[0])
    v = s["per_vehicle"]["1"]
    assert s["vehicles"] == [1] and s["controller"] == flight["controller"] == "baseline"
    assert v["records"] == len(d)
    span = float(d["t"][-1] - d["t"][0])
    assert abs(s["duration_s"] - span) <= DT
    assert abs(v["frame_period_s"] - DT) < 1e-9
    assert v["gaps"]["count"] == 0 and v["gaps"]["frames_missing"] == 0
    # every item of the plan reached (takeoff, 4 waypoints, land), of which 4 waypoints:
    # as the flight reported, both from the mission and from the log alone
    assert v["items_reached"] == [it.seq for it in flight["plan"].mission]
    assert v["waypoints_reached"] == flight["waypoints_reached"] == 4
    assert v["waypoints_reached_source"] == "heuristic"
    exact = plots.summary(logs, mission=flight["plan"].mission)["per_vehicle"]["1"]
    assert exact["waypoints_reached"] == 4 and exact["waypoints_reached_source"] == "mission"
    # PX4 semantics: a mission's own NAV_LAND is flown in Mission mode (the navigator's
    # task is "land"); Hold before the mission and after the landing
    assert "Mission" in v["modes"] and "Hold" in v["modes"]
    assert [m["to"] for m in v["mode_transitions"]] == ["Mission", "Hold"]
    assert "land" in v["tasks"] and "mission" in v["tasks"]
    assert v["events"]["landed"] == 1
    assert [a["to"] for a in v["arming"]] == [True, False]
    assert 0.0 <= v["saturation_fraction"] <= 1.0
    tr, tt = v["tracking"], v["tracking_truth"]
    assert 0.0 < tr["rms_m"] <= tr["max_m"] < 0.5
    assert abs(tt["rms_m"] - tr["rms_m"]) < 0.02        # the estimate is close to the truth
    assert v["estimation_truth"]["position"]["rms_m"] < 0.02
    # the onboard log may hold a frame past the last the sitl logged
    assert len(d) - 1 <= v["estimation_truth"]["attitude"]["frames"] <= len(d)


# --- hand-made logs -----------------------------------------------------------------------------

PARAMS = {"PBI_PL_DELTA_UP": 0.7, "PBI_PL_DELTA_LOW": 0.7, "PBI_PA_DELTA_UP": 1.0,
          "PBI_PA_DELTA_LOW": 0.4, "PBI_PL_RHO0": 3.58, "PBI_PL_RHO_INF": 0.7, "PBI_PL_K": 0.2,
          "PBI_PA_RHO0": 1.25, "PBI_PA_RHO_INF": 0.04, "PBI_PA_K": 0.3}


def write_log(path, n, row_fn, terms=(), controller="amc", sysid=1, skip=()):
    """One record per frame k (t = k*DT) from ``row_fn(k, t) -> {column: value}``;
    frames in ``skip`` are left out (a gap)."""
    cols = BASE_COLUMNS + [(f"term_{k}", "<f8") for k in terms]
    meta = {"sysid": sysid, "controller": controller, "attitude_filter": "kalman",
            "tasks": TASKS, "events": EVENTS, "terms": list(terms), "params": PARAMS}
    with FlightLogWriter(str(path), cols, meta) as w:
        for k in range(n):
            if k in skip:
                continue
            t = k * DT
            row = {"t": t, "time_usec": k * 5000}
            row.update(row_fn(k, t))
            w.write([row.get(c, 0) if dt[1] != "f" else float(row.get(c, 0.0)) for c, dt in cols])
    return str(path)


MISSION = FlightMode.AUTO_MISSION.custom_mode
HOLD = FlightMode.AUTO_LOITER.custom_mode
LAND = FlightMode.AUTO_LAND.custom_mode
A = 0.1           # sinusoid amplitude [m]


def sine_row(k, t):
    """Idle on the ground (error 5 m, not counted) for frames < 200, then a flight task with
    p_x = ref_x + A sin(2 pi t): over whole periods the rms is exactly A/sqrt(2)."""
    flying = 200 <= k < 200 + 2000
    r = {"ref_x": math.cos(0.1 * t), "ref_y": 2.0, "ref_z": 1.0, "p_y": 2.0, "p_z": 1.0,
         "armed": int(flying), "task": TASKS.index("mission" if flying else "idle"),
         "mode": MISSION if flying else (LAND if k >= 2200 else HOLD),
         "nav_current": 0, "phi": 0.01, "phi_d": 0.0, "pwm1": 0.05}
    r["p_x"] = r["ref_x"] + (A * math.sin(2 * math.pi * (k - 200) * DT) if flying else 5.0)
    if k == 1000:
        r["events"] = 0b11       # reached + current: item 0 done
        r["nav_current"] = 1
    elif k > 1000:
        r["nav_current"] = 1
    if k == 1500:
        r["events"] = 0b1        # reached, holding: item 1
    r["saturated"] = int(flying and k % 4 == 0)
    return r


def test_summary_of_a_known_sinusoid_is_exact(tmp_path):
    path = write_log(tmp_path / "vehicle1.qlog", 2400, sine_row, skip=range(2300, 2310))
    s = plots.summary([path])
    v = s["per_vehicle"]["1"]
    tr = v["tracking"]
    assert tr["frames"] == 2000
    assert tr["rms_m"] == pytest.approx(A / math.sqrt(2), rel=1e-12)
    assert tr["rms_axis_m"]["x"] == pytest.approx(A / math.sqrt(2), rel=1e-12)
    assert tr["rms_axis_m"]["y"] == 0.0 and tr["rms_axis_m"]["z"] == 0.0
    assert tr["max_m"] == pytest.approx(A, rel=1e-12)
    assert v["saturation_fraction"] == pytest.approx(0.25)
    assert v["duration_s"] == pytest.approx(2399 * DT)
    assert v["gaps"]["count"] == 1 and v["gaps"]["frames_missing"] == 10
    assert v["gaps"]["list"][0]["t"] == pytest.approx(2299 * DT)
    assert v["modes"] == ["Hold", "Mission", "Land"]
    assert [(m["from"], m["to"]) for m in v["mode_transitions"]] == [("Hold", "Mission"),
                                                                      ("Mission", "Land")]
    assert v["mode_transitions"][0]["t"] == pytest.approx(200 * DT)
    assert v["time_in_mode_s"]["Mission"] == pytest.approx(2000 * DT)
    assert v["items_reached"] == [0, 1]
    assert v["events"]["reached"] == 2 and v["events"]["current"] == 1
    assert v["flight_s"] == pytest.approx(2000 * DT)


def test_envelope_keeps_extremes_and_is_exact_when_short():
    rng = np.random.default_rng(1)
    n = 100_000
    t = np.arange(n) * DT
    y = rng.normal(size=(n, 2))
    y[54_321, 0] = 40.0                  # a one-frame spike
    y[70_000:70_010, 1] = np.nan         # missing values are ignored
    env = plots.Envelope(2, target=500)
    for a in range(0, n, 7_777):         # odd chunk sizes
        env.add(t[a:a + 7_777], y[a:a + 7_777])
    te, ye = env.result()
    assert len(te) <= 4 * 500 + 2 and np.all(np.diff(te) >= 0)
    assert np.nanmax(ye[:, 0]) == 40.0 and te[np.nanargmax(ye[:, 0])] <= t[54_321] + 1e-9 + \
        (te[1] - te[0]) * 2
    assert np.nanmin(ye[:, 1]) == np.nanmin(y[:, 1]) and np.nanmax(ye[:, 1]) == np.nanmax(y[:, 1])
    small = plots.Envelope(2, target=500)
    small.add(t[:300], y[:300])
    ts, ys = small.result()
    assert np.array_equal(ts, t[:300]) and np.array_equal(ys, y[:300])
    s = plots.Sampler(3, target=100)
    s.add(np.arange(3000.0).reshape(1000, 3))
    rows = s.result()
    assert len(rows) <= 201 and rows[0, 0] == 0.0 and rows[-1, 0] == 2997.0


AMC_TERMS = ["th_phi", "th_theta"] + [f"kappa_{a}_{h}" for a in ("phi", "theta") for h in range(1, 12)]
PPB_TERMS = ["rho_l", "rho_z", "ppb_x", "ppb_y", "ppb_z"] + [f"a{k}_{a}" for a in ("phi", "theta", "psi")
                                                           for k in (1, 2, 3)]


def term_row(offset_x):
    def fn(k, t):
        r = {"armed": 1, "task": TASKS.index("mission"), "mode": MISSION,
             "ref_x": math.cos(0.2 * t) + offset_x, "ref_y": math.sin(0.2 * t), "ref_z": 1.0,
             "phi": 0.02 * math.sin(t), "phi_d": 0.02 * math.sin(t - 0.1),
             "u_phi": 0.01 * math.sin(3 * t), "pwm1": 0.05, "pwm2": 0.05}
        r["p_x"] = r["ref_x"] + 0.05 * math.sin(t)
        r["p_y"], r["p_z"] = r["ref_y"], r["ref_z"]
        th = 33.0 + 20.0 * math.exp(-t / 3.0)
        r["term_th_phi"] = r["term_th_theta"] = th
        for h in range(1, 12):
            c = 5 + 7 * (h - 1)
            w = max(0.0, 1.0 - abs(th - c) / 7.0)
            r[f"term_kappa_phi_{h}"] = r[f"term_kappa_theta_{h}"] = w
        rho = (3.58 - 0.7) * math.exp(-0.2 * t) + 0.7
        r["term_rho_l"], r["term_rho_z"] = rho, (1.25 - 0.04) * math.exp(-0.3 * t) + 0.04
        r["term_ppb_x"] = (r["p_x"] - r["ref_x"]) / (0.7 * rho)
        r["term_ppb_y"] = r["term_ppb_z"] = 0.0
        for a in ("phi", "theta", "psi"):
            for j in (1, 2, 3):
                r[f"term_a{j}_{a}"] = 0.01 * j * (1 + math.exp(-t))
        return r
    return fn


def test_controller_terms_formation_and_a_truncated_log_still_plot(tmp_path):
    amc = write_log(tmp_path / "vehicle1.qlog", 1200, term_row(0.0), AMC_TERMS, "amc", 1)
    ppb = write_log(tmp_path / "vehicle2.qlog", 1200, term_row(3.0), PPB_TERMS, "ppb_indirect", 2)
    os.truncate(ppb, os.path.getsize(ppb) - 50)         # the last record cut short
    out = str(tmp_path / "figs")
    wanted = ["theta_hat", "bump_weights", "ppb_ratios", "tracking_errors", "formation_distances"]
    with pytest.warns(UserWarning, match="truncated"):
        paths = plots.plot_flight([amc, ppb], out, true_params={"th_phi": 33.0, "a1_phi": 0.01},
                                  edges=[(1, 2, 3.0)], figures=wanted)
    names = {os.path.basename(p) for p in paths}
    assert names == {"theta_hat_v1.png", "bump_weights_v1.png", "tracking_errors_v1.png",
                     "theta_hat_v2.png", "ppb_ratios_v2.png", "tracking_errors_v2.png",
                     "formation_distances.png"}
    with pytest.raises(ValueError, match="unknown figures"):
        plots.plot_flight([amc], out, figures=["nope"])
    for p in paths:
        assert_png(p)
    with pytest.warns(UserWarning, match="truncated"):
        s = plots.summary([amc, ppb], edges=[(1, 2, 3.0)])
    assert s["per_vehicle"]["2"]["truncated"] and not s["per_vehicle"]["1"]["truncated"]
    assert s["per_vehicle"]["2"]["records"] == 1199 and s["per_vehicle"]["1"]["records"] == 1200
    assert any("truncated" in w for w in s["warnings"])
    f = s["formation"]["edges"]["1-2"]
    assert f["frames"] == 1199 and f["rms_error_m"] < 1e-12   # x offset 3 m on the same path
    assert s["per_vehicle"]["2"]["controller"] == "ppb_indirect"
    # the funnel drawn is delta_up rho(t), -delta_low rho(t) from the logged rho terms
    with pytest.warns(UserWarning, match="truncated"):
        v = plots.scan([ppb]).vehicles[2]
    t, S = v.series()
    b = plots._ppb_bounds(v, t, S)
    assert np.allclose(b[0][1], 0.7 * S["term_rho_l"]) and np.allclose(b[1][2], -0.7 * S["term_rho_l"])
    assert np.allclose(b[2][1], 1.0 * S["term_rho_z"]) and np.allclose(b[2][2], -0.4 * S["term_rho_z"])
    assert b[0][3] == ""                                 # not rebuilt from parameters


TRUTH_COLUMNS = ([("t", "<f8"), ("vehicle", "<u2")] + [(f"x{i}", "<f8") for i in range(16)]
                 + [(f"pwm{i}", "<f4") for i in range(1, 5)] + [("armed", "u1"), ("on_ground", "u1")])


def test_truth_frames_split_across_chunks_are_joined_exactly(tmp_path, monkeypatch):
    """Three vehicles interleaved in the truth log, read in tiny chunks (a frame split
    between two chunks): every frame still joins with each onboard log and each pair."""
    n, V = 700, 3
    logs = []
    for v in range(1, V + 1):
        logs.append(write_log(tmp_path / f"vehicle{v}.qlog", n, lambda k, t, v=v: {
            "armed": 1, "task": TASKS.index("hold"), "mode": HOLD, "p_x": v + 0.01, "ref_x": v,
            "phi": 0.02, "phi_d": 0.0}, sysid=v))
    truth = str(tmp_path / "truth.qlog")
    with FlightLogWriter(truth, TRUTH_COLUMNS, {"source": "sitl", "vehicles": V}) as w:
        for k in range(n):
            for i in range(V):
                x = [0.0] * 16
                x[0], x[3] = float(i + 1), 0.0
                w.write([k * DT, i, *x, 0.0, 0.0, 0.0, 0.0, 1, 0])
    monkeypatch.setattr(plots, "CHUNK_BYTES", 1)         # 256 records a chunk
    edges = [(1, 2, 1.0), (2, 3, 1.0), (1, 3, 2.0)]
    s = plots.summary(logs, truth, edges=edges)
    assert s["formation"]["source"] == "true"
    for e in s["formation"]["edges"].values():
        assert e["frames"] == n and e["rms_error_m"] == 0.0
    for v in s["per_vehicle"].values():
        assert v["truth_frames"] == n
        assert v["estimation_truth"]["position"]["frames"] == n
        assert v["estimation_truth"]["position"]["rms_m"] == pytest.approx(0.01)
        assert v["estimation_truth"]["attitude"]["rms_axis_rad"]["phi"] == pytest.approx(0.02)
        assert v["tracking_truth"]["rms_m"] == pytest.approx(0.0, abs=1e-12)


def test_figure_functions_take_plain_arrays(tmp_path):
    """No log needed: what a fixed-wing run (or any other source) would call."""
    t = np.linspace(0, 20, 800)
    xy = np.column_stack([np.cos(t), np.sin(t)])
    p = plots.plot_position_tracking(str(tmp_path / "fw.png"), t, xy + 0.05, xy, axes=("x", "y"),
                                     title="Lateral tracking — fixed-wing")
    d = plots.plot_formation_distances(str(tmp_path / "d.png"), {(1, 2): (t, 5 + 0.1 * np.sin(t))},
                                       {(1, 2): 5.0})
    th = plots.plot_theta_hat(str(tmp_path / "th.png"), t, {"th_phi": 33 + np.exp(-t)},
                              {"th_phi": 33.0})
    for path in (p, d, th):
        assert_png(path)
    import matplotlib.pyplot as plt
    assert plt.get_fignums() == []                     # nothing left open
