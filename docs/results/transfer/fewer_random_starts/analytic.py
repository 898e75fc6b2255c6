import sys, numpy as np
sys.path.insert(0, "/work/main/tests/optimizer")
sys.path.insert(0, "/work/main")
import optimizer.engine as eng
import test_multifidelity_search as T
orig = eng.ControllerSearch.in_random_phase
state = {"r": None}
def patched(self):
    if state["r"] is not None and len(self._sim_own) > 0:
        return self.n_own < 1 + state["r"]
    return orig(self)
eng.ControllerSearch.in_random_phase = patched
for r in (0, 1, 2, None):
    state["r"] = r
    w = []; reg = []; rhos = []
    for seed in T.SEEDS:
        ys, s = T._campaign(seed, T._sim_bump, budget=20)
        w.append(T._trials_to_near_optimum(ys, 20))
        ys, s = T._campaign(seed, T._unrelated, budget=20, n_init=5)
        reg.append((T.OPT - ys.max()) / (T.OPT - T.LOW)); rhos.append(s.correlation)
    print(f"R={r}: related trials {w} mean {np.mean(w):.1f}; unrelated regret {np.round(reg,3)} mean {np.mean(reg):.3f} rho {np.round(rhos,2)}", flush=True)
