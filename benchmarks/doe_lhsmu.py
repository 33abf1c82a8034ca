"""doeflow's ``lhsmu`` Latin hypercube against pyDOE3's, in the same run.

``--json`` prints ``{"sizes": {N: {"pydoe3_s", "doeflow_s", "speedup"}}, "spread":
{"pydoe3", "doeflow", "random"}}``: the seconds each takes for N runs in 4 factors (the
same candidates and removals, doe/lhsmu.py), their ratio, and the median over seeds of the
smallest distance between two runs of 30 in 3 factors, beside a random Latin hypercube's
(pyDOE3 pairs its strata with other points than the ones it kept).

Usage: ``python benchmarks/doe_lhsmu.py --json [--sizes 50,100,150]``.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import pyDOE3
from scipy.spatial.distance import pdist

from doeflow.doe.lhsmu import lhsmu


def _seconds(call) -> float:
    start = time.perf_counter()
    call()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--sizes", default="50,100,150")
    parser.add_argument("--seeds", type=int, default=12)
    args = parser.parse_args()
    sizes = {}
    for n in (int(v) for v in args.sizes.split(",")):
        theirs = _seconds(lambda: pyDOE3.lhs(4, samples=n, criterion="lhsmu", seed=np.random.default_rng(0)))
        ours = _seconds(lambda: lhsmu(4, n, np.random.default_rng(0)))
        sizes[str(n)] = {"pydoe3_s": round(theirs, 3), "doeflow_s": round(ours, 4), "speedup": round(theirs / ours, 1)}
    least = {"pydoe3": [], "doeflow": [], "random": []}
    for seed in range(args.seeds):
        least["pydoe3"].append(pdist(pyDOE3.lhs(3, samples=30, criterion="lhsmu", seed=np.random.default_rng(seed))).min())
        least["doeflow"].append(pdist(lhsmu(3, 30, np.random.default_rng(seed))).min())
        least["random"].append(pdist(pyDOE3.lhs(3, samples=30, seed=np.random.default_rng(seed))).min())
    out = {"sizes": sizes, "spread": {k: round(float(np.median(v)), 4) for k, v in least.items()}}
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
