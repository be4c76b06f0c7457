"""Per-seed final successes of the Map3 pools (mean ± std a seed) and gpu_fast against the default.

cd docs/results && python gpu_2026-12-23c/per_seed.py > gpu_2026-12-23c/per_seed.txt

(The run directories' metrics.jsonl are stored gzipped: gunzip them first, docs/RESULTS.md.)
"""

import json
import math

import numpy as np


def finals(*dirs):
    acc = []
    for d in dirs:
        rows = [json.loads(line) for line in open(f"{d}/metrics.jsonl")]
        acc += [
            r["successes"]
            for r in rows
            if r.get("event") == "final_test" and r.get("stage") == 0 and r.get("test_map") == "map3"
        ]
    return np.array(acc, float)


A, B, C = "gpu_2026-12-22", "gpu_2026-12-22b", "gpu_2026-12-23c"
D = finals(
    f"{A}/map3_default/map3/sf_rl",
    f"{B}/map3_default_s345/map3/sf_rl",
    f"{B}/map3_default_s6to11/map3/sf_rl",
    f"{C}/map3_default_s12/sf_rl",
)
S = finals(f"{C}/map3_sr_s0/sf_rl", f"{C}/map3_sr_s12/sf_rl")
pools = {
    "default 0-11": D[:12],
    "default 12-23": D[12:],
    "default 0-23": D,
    "gpu_fast 0-23": S,
}
for name, x in pools.items():
    print(f"{name}: {x.sum():.0f}/{50 * len(x)}, {x.mean():.1f} ± {x.std(ddof=1):.1f} a seed")
diff, se = S.mean() - D.mean(), math.sqrt(S.var(ddof=1) / len(S) + D.var(ddof=1) / len(D))
print(
    f"gpu_fast - default: {diff:+.1f} successes a seed, Welch t {diff / se:+.2f}, "
    f"95% about {diff - 2.01 * se:+.1f} to {diff + 2.01 * se:+.1f} (t quantile 2.01, ~46 dof)"
)
