"""Fly every failsafe case of gcs/faults.py and report: one table row per fault, one figure each.

    .venv/bin/python bench/failsafe_report.py -o /tmp/failsafes            # all cases
    .venv/bin/python bench/failsafe_report.py --cases mocap,daq_gap --json

Each case is a lockstep flight through the real processes (sitl + onboard + this ground
station) with one fault injected by its real mechanism (docs/failsafes.md). The table:
when the fault was injected and when the failsafe triggered (sensor time, from the
flight log), what the vehicle did (its navigator tasks from then on), the time from the
trigger until it was landed (the land detector) or disarmed, the largest horizontal
distance from home over the flight and the largest horizontal distance from where the
vehicle was at the trigger (ground truth: the drift of a hold, a descent or a landing;
for a return, the way home), and how it ended. Figures (altitude, position and distance from home against
time, fault and trigger marked, and the DAQ's battery voltage) and ``results.json`` go
to the output directory.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from gcs.faults import CASES, figure, run_case  # noqa: E402


def _f(x, fmt="{:.2f}") -> str:
    return "-" if x is None else fmt.format(x)


def row(r: dict) -> list[str]:
    end = []
    if r["error"]:
        end.append("ERROR")
    end.append("landed" if r["landed"] else "NOT landed")
    if r["final_tilt_deg"] is not None:
        end.append("upright" if r["final_tilt_deg"] < 10 else f"tilt {r['final_tilt_deg']:.0f} deg")
    if r["inside_fence"] is not None:
        end.append("inside fence" if r["inside_fence"] else "OUTSIDE fence")
    return [r["case"], _f(r["fault_t"], "{:.2f} s") if r["fault_t"] is not None else "(develops)",
            _f(r["trigger_t"], "{:.3f} s"), r["action"], _f(r["time_to_landed_s"], "{:.2f} s"),
            _f(r["max_excursion_m"], "{:.2f} m"), _f(r["drift_after_trigger_m"], "{:.2f} m"), ", ".join(end)]


HEAD = ["fault", "injected", "trigger", "action", "to landed", "max excursion", "moved after trigger", "end"]


def table(rows: list[list[str]]) -> str:
    w = [max(len(x) for x in col) for col in zip(HEAD, *rows)]
    line = lambda cells: "| " + " | ".join(c.ljust(n) for c, n in zip(cells, w)) + " |"
    return "\n".join([line(HEAD), "|" + "|".join("-" * (n + 2) for n in w) + "|"] + [line(r) for r in rows])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-o", "--out-dir", help="figures, logs and results.json (default: a new temp dir)")
    ap.add_argument("--cases", default=",".join(CASES), help=f"comma-separated, of: {', '.join(CASES)}")
    ap.add_argument("--port-offset", type=int, default=950, help="first port offset (one per case, step 5)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print the results as JSON instead of the table")
    args = ap.parse_args(argv)
    names = [c.strip() for c in args.cases.split(",") if c.strip()]
    bad = [n for n in names if n not in CASES]
    if bad:
        print(f"unknown case(s): {', '.join(bad)}; choose from {', '.join(CASES)}", file=sys.stderr)
        return 2
    out = args.out_dir or tempfile.mkdtemp(prefix="qball-failsafes-")
    os.makedirs(out, exist_ok=True)
    results, rows, ok = [], [], True
    t0 = time.monotonic()
    for k, name in enumerate(names):
        r = run_case(name, args.port_offset + 5 * k, os.path.join(out, name), seed=args.seed)
        r["figure"] = figure(r, os.path.join(out, f"{name}.png"))
        results.append(r)
        rows.append(row(r))
        ok &= r["error"] is None and r["landed"] and (r["final_tilt_deg"] or 0) < 10 and r["inside_fence"] is not False
    with open(os.path.join(out, "results.json"), "w") as fh:
        json.dump(results, fh, indent=1)
    if args.json:
        print(json.dumps(results))
    else:
        print(table(rows))
        print(f"\n{len(results)} flights in {time.monotonic() - t0:.1f} s wall; figures and results.json in {out}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
