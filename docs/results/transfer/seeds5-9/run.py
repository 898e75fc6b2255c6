"""Scratch (issue 15, 2026-12-17): both arms of the reduced preset (50 physical experiments, the shipped
rule) on seeds 5-9. Run from docs/results/transfer/seeds5-9 with the project root on PYTHONPATH:
``PYTHONPATH=../../../.. ../../../../.venv/bin/python run.py 5,6,7,8,9``; ``summ50.py`` prints the
summary (summary.txt)."""
import json, sys, time
from concurrent.futures import ProcessPoolExecutor
import numpy as np

VARIANTS = [4]  # the shipped rule only


def task(args):
    reality_name, seed = args
    from fabloop._threads import pin_threads
    pin_threads(1)
    import optimizer.engine as eng
    from fabloop.bench import transfer as T
    from optimizer import PAPER_MORPHOLOGY_SPACE
    from sim.config import SimConfig
    from sim.reality import RealityEvaluator
    from sim.rollout import SimEvaluator

    orig = eng.ControllerSearch.in_random_phase
    state = {"r": None}

    def patched(self):
        if state["r"] is not None and len(self._sim_own) > 0:
            seen = self.n_own
            return seen < 1 + state["r"]
        return orig(self)

    eng.ControllerSearch.in_random_phase = patched
    import dataclasses
    p = dataclasses.replace(T.PRESETS["reduced"], physical=50)
    t0 = time.perf_counter()
    robots = []
    base = SimConfig()
    with SimEvaluator(base) as sim, RealityEvaluator(reality_name, base) as reality:
        morph_rng = np.random.default_rng([seed, 7])
        for r in range(p.robots):
            morphology = PAPER_MORPHOLOGY_SPACE.from_unit(morph_rng.random(PAPER_MORPHOLOGY_SPACE.dim))
            X_sim, y_sim = T._pretune(T.robot_search(morphology, np.random.default_rng([seed, r, 1])), morphology, sim, p.simulated)
            arms = {}
            for v in VARIANTS:
                state["r"] = v
                prior = T.robot_search(morphology, np.random.default_rng([seed, r, 2]))
                prior.tell(X_sim, y_sim, fidelity="simulated")
                arms[f"prior_r{v}"] = T._tune_physical(prior, morphology, reality, p.physical, np.random.default_rng([seed, r, 3]))
            state["r"] = None
            arms["physical_only"] = T._tune_physical(T.robot_search(morphology, np.random.default_rng([seed, r, 4])), morphology, reality, p.physical, np.random.default_rng([seed, r, 5]))
            robots.append({"robot": r, "morphology": [float(v) for v in morphology], "sim_best": float(y_sim.max()), "arms": arms})
    out = {"reality": reality_name, "seed": seed, "robots": robots, "wall_s": round(time.perf_counter() - t0, 1)}
    with open(f"task_{reality_name}_{seed}.json", "w") as f:
        json.dump(out, f)
    return out


if __name__ == "__main__":
    seeds = [int(s) for s in sys.argv[1].split(",")]
    work = [(r, s) for r in ("moderate", "large") for s in seeds]
    with ProcessPoolExecutor(2) as ex:
        for t in ex.map(task, work):
            print(t["reality"], t["seed"], t["wall_s"], flush=True)
