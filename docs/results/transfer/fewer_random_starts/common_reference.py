import json, glob, sys
import numpy as np
files = sorted(glob.glob("task_*.json"))
tasks = [json.load(open(f)) for f in files]
arms = list(tasks[0]["robots"][0]["arms"])
for real in ("moderate", "large"):
    res = {a: [] for a in arms}; b20 = {a: [] for a in arms}; b10={a: [] for a in arms}
    for t in tasks:
        if t["reality"] != real: continue
        per = {a: [] for a in arms}; p20={a: [] for a in arms}; p10={a: [] for a in arms}
        for r in t["robots"]:
            best = max(max(r["arms"][a]["true"]) for a in arms)
            for a in arms:
                tr = np.asarray(r["arms"][a]["true"])
                hit = np.flatnonzero(tr >= 0.9 * best)
                per[a].append(hit[0] + 1 if hit.size else 21)
                p20[a].append(tr.max()); p10[a].append(tr[:10].max())
        for a in arms:
            res[a].append(np.median(per[a])); b20[a].append(np.median(p20[a])); b10[a].append(np.median(p10[a]))
    for a in arms:
        print(real, a, "to90(common ref)", np.median(res[a]), res[a], "best10", round(np.median(b10[a]),1), "best20", round(np.median(b20[a]),1))
