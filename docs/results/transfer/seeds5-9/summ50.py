import json, glob, sys, dataclasses
sys.path.insert(0, "../../../..")
from fabloop.bench import transfer as T
p = dataclasses.replace(T.PRESETS["reduced"], physical=50)
tasks = [json.load(open(f)) for f in sorted(glob.glob("task_*.json"))]
for t in tasks:
    for r in t["robots"]:
        r["arms"] = {"sim_prior": r["arms"]["prior_r4"], "physical_only": r["arms"]["physical_only"]}
real = sorted({t["reality"] for t in tasks})
p = dataclasses.replace(p, realities=tuple(real))
s = T.summarise(tasks, p)
for name, arms in s.items():
    if not isinstance(arms, dict): continue
    a, b = arms["sim_prior"], arms["physical_only"]
    print(name, "to90", a["to_90pct"], "vs", b["to_90pct"], f"= {a['to_90pct']/b['to_90pct']:.2f}x", "per seed", a["per_seed"]["to_90pct"], "/", b["per_seed"]["to_90pct"], "best5", round(a["best_after_5"],1), round(b["best_after_5"],1))
