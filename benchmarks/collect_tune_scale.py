"""Collect the at-scale tuning study (docs/tuning.md) into benchmarks/results/tune_scale.{json,md}:

python benchmarks/collect_tune_scale.py /work/runs   # the folder holding scale/, scale_settle*/, scale_curriculum/
"""

import argparse
import json
import sys
from pathlib import Path

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("runs", nargs="?", type=Path, default=Path("/work/runs"), help="the folder of the study's runs")
R = ap.parse_args().runs
if not R.is_dir():
    sys.exit(f"collect_tune_scale.py: {R} is not a folder (the one holding scale/, scale_settle*/, scale_curriculum/)")
RESULTS = Path(__file__).resolve().parent / "results"
runs = {
    "settle_weight 1": [R / "scale/adam-1", R / "scale/adam-2", R / "scale/cmaes-1"],
    "settle_weight 10": [
        R / "scale_settle/adam-1",
        R / "scale_settle_s2/adam-2",
        R / "scale_settle_s3/adam-3",
        R / "scale_settle/random-1",
        R / "scale_settle_s2/random-2",
        R / "scale_settle/cmaes-1",
        R / "scale_settle_s2/cmaes-2",
    ],
    "settle_weight 10, curriculum 0.5 from 0.25": [R / "scale_curriculum/adam-1"],
}
out = {"runs": []}
for objective, folders in runs.items():
    for f in folders:
        if not (f / "validation.json").exists():
            continue
        v = json.loads((f / "validation.json").read_text())
        fig5 = json.loads((f / "fig5_tuned.json").read_text()) if (f / "fig5_tuned.json").exists() else None
        out["runs"].append(
            {"objective": objective, "folder": f.name, "budget": v["budget"], "rows": v["rows"], "fig5": fig5}
        )
if not out["runs"]:  # never write an empty study over the committed one
    sys.exit(f"collect_tune_scale.py: no run of the study (a validation.json) under {R}; nothing written")
out["tables"] = {}
for name, path in (
    ("settle_weight 1, seed 1", R / "scale1.log"),
    ("settle_weight 1, seed 2", R / "scale2.log"),
    ("settle_weight 10, seed 1 (with the sweeps)", R / "scale_settle/compare.md"),
    ("settle_weight 10, seed 2 (searches: seed 1's gradient seconds)", R / "scale_settle_s2/compare.md"),
    ("settle_weight 10, seed 3", R / "scale_settle_s3/compare.md"),
    ("settle_weight 10, curriculum 0.5 from 0.25, seed 1", R / "scale_curriculum/compare.md"),
):
    if path.exists():
        text = path.read_text()
        out["tables"][name] = text[text.index("Budget:") :] if "Budget:" in text else text
(RESULTS / "tune_scale.json").write_text(json.dumps(out, indent=1, default=float))
md = [
    "# Tuning at the issue's scale (batches of 512, 200 iterations; 2026-12-17, two sessions)",
    "",
    "Collected from the runs of docs/tuning.md's section \"At the issue's scale\" (`benchmarks/tune_compare.py`).",
    "",
]
for name, text in out["tables"].items():
    md += [f"## {name}", "", text.strip(), ""]
(RESULTS / "tune_scale.md").write_text("\n".join(md))
print(len(out["runs"]), list(out["tables"]))
