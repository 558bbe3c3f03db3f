"""The joint search (filter settings with the loop-detector thresholds) against the defaults
and the threshold search alone, on held-out missions with realistic sensors.

    python experiments/joint_tuning.py                                   # one_loop, lhs and cem
    python experiments/joint_tuning.py --scenarios one_loop three_loops --methods lhs
    python experiments/joint_tuning.py --missions 32 --filter-candidates 24

Each (scenario, filter searcher) is one ``jaxslam tune --search all --realistic`` run: B
training missions filtered with every candidate filter setting, the thresholds searched on
each setting's passes, the chosen setting scored on B fresh test missions beside the
defaults and the thresholds-only search (the base config's thresholds searched on its own
passes). A run interrupted is resumed (``--resume``) when the script is started again; a
finished one is read back, not rerun. Writes experiments/results/joint/*.report.json,
experiments/results/joint_tuning.json and .md.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import common

from jaxslam import cli
from jaxslam.argtypes import count

SCENARIOS = ("one_loop", "three_loops", "lawnmower", "figure_eight")


def run_one(folder: Path, scenario: str, method: str, args) -> dict:
    out = folder / f"{scenario}_{method}.json"
    report = out.with_name(out.stem + ".report.json")
    if not report.is_file():
        argv = [
            "tune",
            "--scenario",
            scenario,
            "--realistic",
            "--missions",
            str(args.missions),
            "--search",
            "all",
            "--filter-method",
            method,
            "--filter-candidates",
            str(args.filter_candidates),
            "--per-round",
            str(args.per_round),
            "--seed",
            str(args.seed),
            "--out",
            str(out),
        ]
        if out.with_name(out.name + ".work").exists():
            argv.append("--resume")
        t0 = time.perf_counter()
        status = cli.main(argv)
        if status != 0:
            raise SystemExit(status)
        wall = time.perf_counter() - t0
        data = json.loads(report.read_text())
        data["wall_seconds"] = wall
        common.write_json(report, data, indent=2)
    return json.loads(report.read_text())


def main() -> None:
    ap = common.parser(__doc__)
    ap.add_argument("--scenarios", nargs="+", default=["one_loop"], choices=SCENARIOS)
    ap.add_argument("--methods", nargs="+", default=["lhs", "cem"], choices=("lhs", "cem", "grad"))
    ap.add_argument("--missions", type=count(1), default=32, help="training = test missions")
    ap.add_argument("--filter-candidates", type=count(1), default=24)
    ap.add_argument("--per-round", type=count(1), default=8)
    common.add_seed(ap)
    common.add_out(ap)
    args = ap.parse_args()
    common.enable_x64()
    folder = Path(args.out) / "joint"
    for scenario in args.scenarios:
        for method in args.methods:
            run_one(folder, scenario, method, args)
    rows, table = [], []
    # the table: every run in the folder (earlier invocations' too), in scenario order
    for scenario in SCENARIOS:
        for method in ("lhs", "cem", "grad"):
            path = folder / f"{scenario}_{method}.report.json"
            if not path.is_file():
                continue
            r = json.loads(path.read_text())
            row = {
                "scenario": scenario,
                "method": method,
                "missions": r["missions"],
                "events": r["events"],
                "train": r["train"],
                "test": r["test"],
                "joint": r["joint"],
                "evaluations": r["evaluations"],
                "filter_passes": r["filter_passes"],
                "search_seconds": r["search_seconds"],
                "wall_seconds": r.get("wall_seconds"),
            }
            rows.append(row)
            te, tr = r["test"], r["train"]
            table.append(
                [
                    scenario,
                    method,
                    f"{r['missions']['train']} + {r['missions']['test']}",
                    f"{te['default']['f1']:.3f}",
                    f"{te['thresholds_only']['f1']:.3f}",
                    f"{te['joint']['f1']:.3f}",
                    f"{tr['joint']['f1']:.3f}",
                    f"{te['default']['ate_m']:.2f}",
                    f"{te['joint']['ate_m']:.2f}",
                    f"{te['joint']['ate_m'] / te['default']['ate_m']:.3f}",
                    r["evaluations"],
                    r["filter_passes"],
                    f"{(r.get('wall_seconds') or r['search_seconds']) / 60:.1f}",
                ]
            )
    header = [
        "scenario",
        "filter searcher",
        "missions",
        "F1 default (test)",
        "thresholds only",
        "joint",
        "joint (train)",
        "ATE default [m]",
        "ATE joint [m]",
        "ATE ratio",
        "filter settings",
        "filter passes",
        "wall [min]",
    ]
    lines = [
        "Realistic sensors, B training and B fresh test missions per scenario (`missions`), "
        "`jaxslam tune --search all` (F1 of loop events pooled over the missions; ATE: mean "
        "over the test missions):",
        "",
        *common.md_table(header, table),
    ]
    common.write_json(Path(args.out) / "joint_tuning.json", rows, indent=2)
    common.write_text(Path(args.out) / "joint_tuning.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
