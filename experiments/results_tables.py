"""Print the tables of a `hevjax reproduce --out DIR` run beside the study's numbers (Markdown).

    python experiments/results_tables.py DIR
"""

import json
import os
import sys

STUDY = {  # thesis Tables 3.1 and 4.3-4.6: fuel l/100 km, events/min, final SOC %, gain %
    "3_1": {"pure thermal": (9.35, None, None, None), "PMP": (3.97, 5.14, 50.0, 57.5),
            "SDP unconstrained": (4.37, None, None, None), "SDP": (4.40, 2.00, 43.93, None),
            "ECMS unconstrained": (4.02, None, None, None), "ECMS": (4.15, 1.99, 47.43, None)},
    "4_3": {"SDP": (4.67, 1.10, 44.26, 50.1), "ECMS": (4.89, 1.10, 49.43, 47.7)},
    "4_4": {"SDP": (4.70, 1.16, 44.12, 49.7), "ECMS": (4.82, 1.16, 49.24, 48.4)},
    "4_5": {"SDP": (4.71, 1.04, 44.38, 49.6), "ECMS": (4.84, 1.04, 49.31, 48.2)},
    "4_6": {"SDP": (4.68, 1.14, 44.32, 49.9), "ECMS": (4.83, 1.15, 49.11, 48.3)},
}
STUDY_32 = {"pure thermal": (22.8, None, 100, 22.8), "PMP": (33.1, 21.4, 67.7, 29.3),
            "SDP": (31.2, 21.7, 67.9, 28.2), "ECMS": (33.9, 22.4, 56.2, 28.9)}
STUDY_41 = {("SDP", 0.0): (5.22, 8016, 81.9), ("SDP", 5e-4): (2.0, 2293, 65.3), ("SDP", 1e-3): (1.34, 1288, 55.3),
            ("ECMS", 0.0): (5.25, 9487, 87.9), ("ECMS", 5e-4): (1.99, 3024, 75.7), ("ECMS", 1e-3): (1.32, 1767, 66.9)}


STUDY_THERMAL = 9.35


def f(x, d=2):
    return "-" if x is None else f"{x:.{d}f}"


def main(out):
    # the study does not say how it averaged over its cycles; its gains are 1 - fuel / 9.35
    for key in ("3_1", "4_3", "4_4", "4_5", "4_6"):
        t = json.load(open(os.path.join(out, f"table_{key}.json")))
        print(f"\n{t['title']}\n")
        print("| strategy | l/100km corrected, total/total | corrected, mean of cycles | raw, total/total | events/min "
              "| final SOC % | gain % total/total | gain % mean of cycles | study l/100km | study events/min"
              " | study final SOC % | study gain % |")
        print("|" + "---|" * 12)
        for r in t["rows"]:
            s = STUDY.get(key, {}).get(r["strategy"]) or STUDY["3_1"].get(r["strategy"]) or (None,) * 4
            gain = s[3] if s[3] is not None else (None if s[0] is None else 100 * (1 - s[0] / STUDY_THERMAL))
            print(f"| {r['strategy']} | {f(r['fuel_l_per_100km'], 3)} | {f(r.get('fuel_l_per_100km_cycle_mean'), 3)} | "
                  f"{f(r['fuel_l_per_100km_raw'], 3)} | "
                  f"{f(r['engine_events_per_min'])} | {f(r['final_soc_pct'])} | {f(r['gain_vs_thermal_pct'], 1)} | "
                  f"{f(r.get('gain_vs_thermal_pct_cycle_mean'), 1)} | "
                  f"{f(s[0])} | {f(s[1])} | {f(s[2])} | {f(gain, 1)} |")
    path = os.path.join(out, "table_3_1_kinds.json")
    if os.path.exists(path):
        t = json.load(open(path))
        print(f"\n{t['title']}\n")
        keys = [k for k in t["rows"][0] if k != "strategy"]
        print("| strategy | " + " | ".join(keys) + " |")
        print("|" + "---|" * (len(keys) + 1))
        for r in t["rows"]:
            print(f"| {r['strategy']} | " + " | ".join(f(r.get(k), 1) if not isinstance(r.get(k), int) else str(r[k])
                                                    for k in keys) + " |")
    t = json.load(open(os.path.join(out, "table_3_2.json")))
    print(f"\n{t['title']}\n\n| strategy | eta_direct | eta_indirect | Z_direct | eta_powertrain | study |\n|---|---|---|---|---|---|")
    for r in t["rows"]:
        s = STUDY_32.get(r["strategy"])
        print(f"| {r['strategy']} | {f(r['eta_direct_pct'], 1)} | {f(r['eta_indirect_pct'], 1)} | {f(r['z_direct_pct'], 1)} | "
              f"{f(r['eta_powertrain_pct'], 1)} | {' / '.join(f(x, 1) for x in s) if s else '-'} |")
    for key in ("4_1", "4_2"):
        t = json.load(open(os.path.join(out, f"table_{key}.json")))
        print(f"\n{t['title']}\n\n| strategy | beta (psi) | events/min | dwell < 20 s | share % | study events/min | study "
              "dwell < 20 s | study share % |\n|---|---|---|---|---|---|---|---|")
        for r in t["rows"]:
            s = STUDY_41.get((r["strategy"], r["beta"]), (None,) * 3)
            print(f"| {r['strategy']} | {r['beta']:g} | {f(r['engine_events_per_min'])} | {r['short_dwell_times']} | "
                  f"{f(r['short_dwell_share_pct'], 1)} | {f(s[0])} | {s[1] if s[1] else '-'} | {f(s[2], 1)} |")
    cal = json.load(open(os.path.join(out, "calibration.json")))
    print("\ncalibration:", {k: v for k, v in cal.items() if not isinstance(v, (list, dict))})


if __name__ == "__main__":
    main(sys.argv[1])
