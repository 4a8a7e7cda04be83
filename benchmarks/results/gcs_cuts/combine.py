"""The tight bound's gaps on the plans of the earlier runs (how these figures were computed).

GCSConfig(tight_bound=True) keeps the candidates' relaxation, so its plans are the earlier runs'
(gcs_polish/*_polish12_*.json: same code path, same seeds); only the reported bound changes, to the
tight relaxation's value (or the first one's, where that came out higher within the solver's tolerance), which the runs with the cuts and pinned pose in the candidates' relaxation
(gcs_cuts/*_cuts*.json) recorded as their relaxed_cost. Tee pair 39 rounded only on the two-layer
fallback graph: its tight bound (tee_pair39_layers2.json) is that graph's.

    python benchmarks/results/gcs_cuts/combine.py
"""
import json
import statistics as st
from pathlib import Path

here = Path(__file__).resolve().parent
polish = here.parent / "gcs_polish"


def load(paths):
    out = {}
    for p in paths:
        out.update({r["pair"]: r for r in json.loads(Path(p).read_text())["rows"]})
    return out


for name, old, tight in (("box", ["box_polish12_0.json", "box_polish12_1.json"], ["box_cuts.json"]),
                         ("tee", ["tee_polish12_0.json", "tee_polish12_1.json"], ["tee_cuts_0.json", "tee_cuts_1.json"])):
    o = load([polish / f for f in old])
    t = load([here / f for f in tight])
    bound = {i: t[i]["relaxed_cost"] for i in t}
    if name == "tee":
        bound[39] = json.loads((here / "tee_pair39_layers2.json").read_text())["tight_bound"]
    bound = {i: max(b, o[i]["relaxed_cost"]) for i, b in bound.items()}  # the planner reports the larger
    before = [o[i]["gap"] for i in sorted(o)]
    after = [o[i]["rounded_cost"] / bound[i] - 1 for i in sorted(o)]
    rise = [bound[i] / o[i]["relaxed_cost"] - 1 for i in sorted(o)]
    print(f"{name}: {len(o)} pairs; gap mean {100 * st.mean(before):.1f} % (median {100 * st.median(before):.1f}) with the "
          f"candidates' bound -> {100 * st.mean(after):.1f} % (median {100 * st.median(after):.1f}, max {100 * max(after):.0f}) "
          f"with the tight bound; bound higher by mean {100 * st.mean(rise):.1f} % (median {100 * st.median(rise):.1f}, "
          f"max {100 * max(rise):.0f}); gaps below -0.2 %: {sum(a < -2e-3 for a in after)}")
