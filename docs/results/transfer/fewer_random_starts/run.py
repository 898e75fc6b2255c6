"""Scratch (issue 15, 2026-12-17): the prior arm with 0, 1, 2 or 4 random physical controllers after the
simulated start, seeds 5-9 of the reduced preset at 20 physical experiments. Run from the project root:
``.venv/bin/python docs/results/transfer/fewer_random_starts/run.py 5,6,7,8,9`` (writes task_*.json
in the current directory). ``seeds5-9/`` was made with the same script and ``4 50`` after the seeds
(the shipped rule only, 50 physical experiments)."""
import json, sys, time
from concurrent.futures import ProcessPoolExecutor
import numpy as np

#: Random physical controllers after the simulated start (4 = shipped), and physical experiments;
#: argv[2] (e.g. "4") and argv[3] (e.g. "50") override them.
VARIANTS = [int(v) for v in sys.argv[2].split(",")] if len(sys.argv) > 2 else [0, 1, 2, 4]
PHYSICAL = int(sys.argv[3]) if len(sys.argv) > 3 else 20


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
    p = dataclasses.replace(T.PRESETS["reduced"], physical=PHYSICAL)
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
