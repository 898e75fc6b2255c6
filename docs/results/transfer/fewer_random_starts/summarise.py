import json, glob, sys
import numpy as np
sys.path.insert(0, "/work/main")
from fabloop.bench import transfer as T
import dataclasses
p = dataclasses.replace(T.PRESETS["reduced"], physical=20)  # the run had 20 physical experiments
files = sorted(glob.glob(sys.argv[1] if len(sys.argv) > 1 else "task_*.json"))
tasks = [json.load(open(f)) for f in files]
variants = [k for k in tasks[0]["robots"][0]["arms"] if k != "physical_only"]
for v in variants:
    sub = []
    for t in tasks:
        t2 = dict(t); t2["robots"] = []
        for r in t["robots"]:
            r2 = dict(r); r2["arms"] = {"sim_prior": r["arms"][v], "physical_only": r["arms"]["physical_only"]}
            t2["robots"].append(r2)
        sub.append(t2)
    s = T.summarise(sub, p)
    for real, arms in s.items():
        a, b = arms["sim_prior"], arms["physical_only"]
        print(f"{v:10s} {real:9s} to90 {a['to_90pct']} vs {b['to_90pct']} = {a['to_90pct']/b['to_90pct']:.2f}x  best5 {a['best_after_5']:.1f} vs {b['best_after_5']:.1f}  best20 {a['best_after_20']:.1f} vs {b['best_after_20']:.1f}  per-seed {a['per_seed']['to_90pct']} / {b['per_seed']['to_90pct']}")
