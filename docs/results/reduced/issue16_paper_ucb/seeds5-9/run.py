"""Scratch script of the seeds 5-9 check (README.md here): contextual HPC-BBO on the reduced preset
for the seeds given, cut after ``wafers`` cycles, two processes. The bench CLI runs seeds 0..N-1 only.

    python run.py OUT 5,6,7,8,9 WAFERS [--resume]

Run from a checkout (its directory first on PYTHONPATH): the shipped search from this one, the paper's
GP-UCB from a checkout of c71f1ca with ``optimizer/`` of 8b1f32f. To go from W to more wafers, copy
OUT_W/rows/*.jsonl to NEW_OUT/rows/*.jsonl.part and pass ``--resume`` (the logged rows are replayed).
"""

import dataclasses
import sys
from pathlib import Path

from fabloop.bench.compare_presets import PRESETS
from fabloop.bench.compare_run import run_compare

if __name__ == "__main__":
    out, seeds, wafers = sys.argv[1], [int(s) for s in sys.argv[2].split(",")], int(sys.argv[3])
    preset = dataclasses.replace(PRESETS["reduced"], n_wafers=wafers)
    run = run_compare(
        Path(out),
        preset,
        ["hpc-bbo-contextual"],
        seeds,
        jobs=2,
        resume="--resume" in sys.argv,
        argv=sys.argv,
        show_progress=False,
    )
    print(run["out"], len(run["runs"]))
