"""Best-so-far per wafer of both arms, seeds 0-9, and the share of model-based controller coordinates on
a bound (seeds 5-9). Extract first, from this directory: mkdir runs; tar xzf runs.tar.gz -C runs;
tar xzf ../run_contextual_tr04_w6.tar.gz -C runs; tar xzf ../run_contextual_paper_ucb.tar.gz -C runs; then, with the repository first on PYTHONPATH,
.venv/bin/python analyse.py (the controller bounds come from sim.cpg)."""
import json, os, statistics, sys
from sim.cpg import CONTROLLER_PARAMS
LO=[p.low for p in CONTROLLER_PARAMS]; HI=[p.high for p in CONTROLLER_PARAMS]
def rows(p):
    if not os.path.exists(p): p=p+'.part'
    return [json.loads(l) for l in open(p)]
def curve(rs, W=6):
    out=[]
    for w in range(1,W+1):
        v=[r['reward'] for r in rs if r['cycle']<=w]
        out.append(max(v) if sum(r['cycle']==w for r in rs) >= 150 else None)
    return out
def bound_share(rs):
    n=k=0
    for r in rs:
        if r['phase']=='init': continue
        for x,lo,hi in zip(r['theta_c'],LO,HI):
            n+=1; k+= abs(x-lo)<1e-9 or abs(x-hi)<1e-9
    return k,n
src={'shipped':{s:f'runs/run_contextual_tr04_w6/rows/hpc-bbo-contextual__seed{s}.jsonl' for s in range(5)},
     'paper':{s:f'runs/runs_oldopt/rows/hpc-bbo-contextual__seed{s}.jsonl' for s in range(5)}}
W=sys.argv[1] if len(sys.argv)>1 else '6'
for arm in src:
    for s in range(5,10): src[arm][s]=f'runs/{arm}/rows/hpc-bbo-contextual__seed{s}.jsonl'
cur={arm:{s:curve(rows(p)) for s,p in d.items()} for arm,d in src.items()}
for s in range(10):
    f=lambda c:' / '.join('-' if x is None else f'{x:.2f}' for x in c)
    print(f'| {s} | {f(cur["shipped"][s])} | {f(cur["paper"][s])} |')
for name,seeds in (('0-4',range(5)),('5-9',range(5,10)),('0-9',range(10))):
    line=[]
    for arm in ('shipped','paper'):
        meds=[]
        for w in range(6):
            v=[cur[arm][s][w] for s in seeds if cur[arm][s][w] is not None]
            meds.append(f'{statistics.median(v):.2f} (n={len(v)})' if v else '-')
        line.append(' / '.join(meds))
    print(f'| median {name} | '+' | '.join(line)+' |')
for arm in src:
    k=n=0
    for s in range(5,10):
        a,b=bound_share(rows(src[arm][s])); k+=a; n+=b
    print(arm,'bound share seeds 5-9: %d of %d = %.1f%%'%(k,n,100*k/max(n,1)))
