"""The thesis's experiments through the real processes, claims checked (shortened where the
claim already shows)."""

import json
import os
import subprocess
import sys

import pytest

from gcs.scenario import load_scenario, run_scenario

pytestmark = pytest.mark.timeout(600)


def run(name, tmp_path, offset, duration=None, cases=None):
    scn = load_scenario(f"scenarios/{name}.toml")
    if duration is not None:
        scn.duration_s = duration
    if cases is not None:
        scn.cases = [c for c in scn.cases if c.name in cases]
    return run_scenario(scn, out_dir=str(tmp_path / name), port_offset=offset)


def test_ch4_spiral_errors_stay_inside_the_prescribed_bounds(tmp_path):
    r = run("ch4_spiral", tmp_path, 200, duration=30.0)
    m = r["metrics"]
    assert r["failed_cases"] == {}
    assert r["claims"] == {"max_ppb_ratio_below_1_proposed": True, "max_ppb_ratio_below_1_benchmark3": True}
    assert m["max_ppb_ratio_proposed"] < 1 and m["max_ppb_ratio_benchmark3"] < 1
    # every controller converges from the initial error (-1, 1, 0.2) to centimetres
    for c in ("proposed", "benchmark1", "benchmark2", "benchmark3"):
        assert m[f"max_error_m_{c}"] > 1.3            # the initial error really is there
        assert m[f"rms_error_steady_m_{c}"] is None or m[f"rms_error_steady_m_{c}"] < 0.1


def test_ch4_indirect_and_direct_adaptive_both_track(tmp_path):
    r = run("ch4_adaptive", tmp_path, 210, duration=30.0)
    assert r["passed"], r["metrics"]
    assert r["metrics"]["rms_error_after_20s_m_indirect"] < 0.05
    assert r["metrics"]["rms_error_after_20s_m_direct"] < 0.05


def test_ch6_fixed_wing_commands_stay_within_table_6_1(tmp_path):
    r = run("ch6_fixedwing", tmp_path, 220)
    m = r["metrics"]
    assert r["passed"]
    assert m["v_c_range_lqt"][0] >= 5.0 and m["v_c_range_lqt"][1] <= 7.0
    assert max(abs(x) for x in m["w_c_range_lqt"]) <= 1.2
    assert 0 < m["rms_lateral_error_m"] < 30.0


def test_gcs_run_json_has_the_documented_shape(tmp_path):
    scn = tmp_path / "short.toml"
    text = open("scenarios/ch6_fixedwing.toml").read().replace("duration_s = 60.0", "duration_s = 5.0")
    scn.write_text(text)
    p = subprocess.run([sys.executable, "-m", "gcs.cli", "run", str(scn), "--json", "--port-offset", "235",
                        "-o", str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
    out = json.loads(p.stdout)
    assert {"scenario", "passed", "metrics", "figures"} <= set(out)
    assert out["scenario"] == "ch6_fixedwing" and isinstance(out["passed"], bool)
    assert p.returncode == (0 if out["passed"] else 1)
    assert all(os.path.exists(f) for f in out["figures"])


def test_a_bad_scenario_file_is_refused_by_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[scenario]\ntype = "ch4_spiral"\nduration_s = -1\n[reference]\nkind = "spiral"\n')
    p = subprocess.run([sys.executable, "-m", "gcs.cli", "run", str(bad)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "scenario.duration_s" in p.stderr


def test_ch6_three_aircraft_hold_the_formation(tmp_path):
    r = run("ch6_formation", tmp_path, 240)
    m = r["metrics"]
    assert r["failed_cases"] == {} and r["passed"], m
    assert m["edge_error_max_first_60s_m_lqt"] > 30.0       # the initial shape really is off
    assert m["worst_relative_edge_error_after_60s_lqt"] < 0.15
    assert m["edge_error_rms_after_60s_m_lqt"] < 10.0
    assert all(os.path.exists(f) for f in r["figures"]) and len(r["figures"]) == 2


def test_ch3_kalman_beats_complementary_and_theta_hat_converges(tmp_path):
    r = run("ch3_attitude", tmp_path, 250, duration=40.0)
    m = r["metrics"]
    assert r["failed_cases"] == {} and r["passed"], (m, r["claims"])
    assert m["mse_roll_kalman"] < m["mse_roll_complementary"]
    assert m["mse_pitch_kalman"] < m["mse_pitch_complementary"]
    assert abs(m["theta_hat_final"] - m["theta_true"]) / m["theta_true"] < 0.10
    assert abs(m["theta_true"] - 1 / (1.1 * 0.03)) < 1e-9


def test_ch5_alqc_and_amc_recover_the_initial_error_alike(tmp_path):
    # the thesis's "AMC smoother" does not show: both inputs agree within a few percent
    # (docs/controllers.md); what holds is that both fly the transient without blowing up
    r = run("ch5_transient", tmp_path, 260, duration=30.0, cases=("alqc", "amc"))
    m = r["metrics"]
    assert r["failed_cases"] == {}
    for c in ("alqc", "amc"):
        assert 1.3 < m[f"peak_error_{c}_m"] < 1.6        # the initial error, never exceeded
        assert m[f"rms_error_{c}_m"] < 0.35
    assert abs(m["control_tv_ratio_amc_to_alqc"] - 1.0) < 0.05
    assert r["claims"]["amc_smoother_than_alqc"] is False


def test_ch5_five_quadrotors_converge_to_the_formation(tmp_path):
    scn = load_scenario("scenarios/ch5_formation.toml")
    scn.duration_s, scn.settings["transient_s"] = 40.0, 30.0
    scn.cases = [c for c in scn.cases if c.name == "alqc"]
    r = run_scenario(scn, out_dir=str(tmp_path / "ch5f"), port_offset=270)
    m = r["metrics"]
    assert r["failed_cases"] == {} and r["passed"], m
    assert m["edge_error_max_first_30s_m_alqc"] > 5.0          # from the 5.8.4 initial positions
    assert m["worst_relative_edge_error_after_30s_alqc"] < 0.05
