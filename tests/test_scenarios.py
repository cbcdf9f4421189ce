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
    p = subprocess.run([sys.executable, "-m", "gcs.cli", "run", str(scn), "--json", "--port-offset", "230",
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
