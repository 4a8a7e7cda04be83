"""Merge chunked ``gcs_planar_pushing.py --only ... --json`` runs into one file and summarise it.

Long GCS runs (100 Tee pairs take ~3 h on 2 cores) are made in chunks of a few pairs so that a
cut-off session loses one chunk, not the run. This joins the chunks (rows sorted by pair, a pair
given twice is an error), writes the merged file atomically, and prints the figures that
BENCHMARKS.md quotes: gap (the paper's rounded/relaxed - 1), certified gap (rounded over the
cheapest restriction of any path, where the run recorded ``path_bound``), times, and, with
``--compare``, how the rounded costs moved against an earlier run on the same pairs.

    python benchmarks/merge_gcs_parts.py benchmarks/results/gcs_bb/tee_parts \
        --out benchmarks/results/gcs_bb/tee.json --compare benchmarks/results/gcs_final/tee.json
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import statistics
import tempfile


def load_parts(folder: str) -> dict:
    rows, machines, task = {}, set(), None
    files = sorted(glob.glob(os.path.join(folder, "*.json")))
    if not files:
        raise SystemExit(f"parts folder {folder!r}: no *.json files")
    for f in files:
        d = json.load(open(f))
        if task is not None and d["task"] != task:
            raise SystemExit(f"{f}: task {d['task']!r}, expected {task!r} like the other parts")
        task = d["task"]
        machines.add(d.get("machine", "?"))
        for r in d["rows"]:
            if r["pair"] in rows:
                raise SystemExit(f"{f}: pair {r['pair']} also in another part")
            rows[r["pair"]] = r
    return {"task": task, "machine": sorted(machines), "parts": [os.path.basename(f) for f in files],
            "rows": [rows[k] for k in sorted(rows)]}


def _stats(xs):
    if not xs:
        return "n/a"
    return (f"mean {statistics.mean(xs):.4g}, median {statistics.median(xs):.4g}, "
            f"max {max(xs):.4g} (n={len(xs)})")


def summary(merged: dict, previous: dict | None = None, rel: float = 1e-5) -> str:
    rows = merged["rows"]
    ok = [r for r in rows if r.get("success")]
    out = [f"task {merged['task']}: {len(rows)} pairs ({rows[0]['pair']}..{rows[-1]['pair']}), "
           f"{len(ok)} succeeded"]
    out.append("gap %:            " + _stats([100 * r["gap"] for r in ok]))
    cert = [100 * r["certified_gap"] for r in ok if r.get("certified_gap") is not None]
    out.append("certified gap %:  " + _stats(cert))
    ratio = [r["path_bound"] / r["relaxed_cost"] for r in ok if r.get("path_bound") is not None]
    out.append("path bound/relaxed: " + _stats(ratio))
    out.append("relaxation s:     " + _stats([r["relaxation_time"] for r in rows]))
    out.append("rounding s:       " + _stats([r["rounding_time"] for r in ok]))
    origins: dict = {}
    for r in ok:
        origins[r.get("origin", "?")] = origins.get(r.get("origin", "?"), 0) + 1
    out.append("origin of the plan kept: " + ", ".join(f"{k} {v}" for k, v in sorted(origins.items())))
    if previous is not None:
        prev = {r["pair"]: r for r in previous["rows"]}
        same = [(r, prev[r["pair"]]) for r in ok if r["pair"] in prev and prev[r["pair"]].get("success")]
        cheaper = sum(r["rounded_cost"] < p["rounded_cost"] * (1 - rel) for r, p in same)
        dearer = [(r["pair"], r["rounded_cost"] / p["rounded_cost"] - 1) for r, p in same
                  if r["rounded_cost"] > p["rounded_cost"] * (1 + rel)]
        out.append(f"against the earlier run on the same {len(same)} pairs: {cheaper} cheaper, "
                   f"{len(dearer)} dearer" + (" (" + ", ".join(f"pair {k} +{100 * v:.3g} %"
                                                              for k, v in dearer) + ")" if dearer else ""))
        out.append("  earlier gap %:  " + _stats([100 * p["gap"] for _, p in same]))
        out.append("  this gap %:     " + _stats([100 * r["gap"] for r, _ in same]))
        out.append("  earlier relaxation s: " + _stats([p["relaxation_time"] for _, p in same])
                   + "; rounding s: " + _stats([p["rounding_time"] for _, p in same]))
    worst = sorted(ok, key=lambda r: -r["gap"])[:6]
    out.append("worst gaps: " + ", ".join(f"pair {r['pair']} {100 * r['gap']:.0f} %"
                                          + (f" (cert {100 * r['certified_gap']:.0f} %)"
                                             if r.get("certified_gap") is not None else "")
                                          for r in worst))
    return "\n".join(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("parts", help="folder of chunk JSON files")
    ap.add_argument("--out", help="merged JSON (written to a temporary file and renamed)")
    ap.add_argument("--compare", help="an earlier merged run to compare rounded costs against")
    ap.add_argument("--note", default=None, help="free text stored in the merged file")
    args = ap.parse_args(argv)
    merged = load_parts(args.parts)
    if args.note:
        merged["note"] = args.note
    previous = json.load(open(args.compare)) if args.compare else None
    text = summary(merged, previous)
    merged["summary"] = text.splitlines()
    print(text)
    if args.out:
        fd, tmp = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(args.out)), suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump(merged, f, indent=1)
        os.replace(tmp, args.out)


if __name__ == "__main__":
    main()
