"""Merge ``torchcontact bench`` sweeps of one parameter, run as separate calls, into one table and plot.

    python benchmarks/merge_sweeps.py PARAM OUT RESULTS.json... [--shipped VALUE RESULTS.json...] [--tasks A,B]

Every record of the RESULTS files must carry PARAM (e.g. ``mppi.num_samples``); records of the shipped
configuration, measured without the sweep, are given the value ``--shipped VALUE``. Writes
``OUT/results.json``, ``OUT/summary.md`` and ``OUT/success_vs_<param>.png`` (and the clearance plot
when the records have one), as ``bench`` does.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from torchcontact.metadata import run_metadata  # noqa: E402
from torchcontact.evaluate import plot_sweeps, read_records, summarize, summary_markdown, write_json, write_text  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("param")
    ap.add_argument("out")
    ap.add_argument("results", nargs="+")
    ap.add_argument("--shipped", nargs="+", default=[], metavar="VALUE RESULTS",
                    help="the shipped value, then results files of the shipped configuration")
    ap.add_argument("--tasks", default=None, help="comma-separated task names to keep (default: all)")
    a = ap.parse_args(argv)
    records = []
    for f in a.results:
        for r in read_records(f):
            if a.param not in r:
                raise SystemExit(f"{f}: a record without {a.param!r} (task {r.get('task')}, planner {r.get('planner')})")
            records.append(r)
    if a.shipped:
        value = yaml.safe_load(a.shipped[0])
        for f in a.shipped[1:]:
            records += [dict(r, **{a.param: value}) for r in read_records(f)]
    if a.tasks:
        keep = set(a.tasks.split(","))
        records = [r for r in records if r["task"] in keep]
    out = Path(a.out)
    records.sort(key=lambda r: (r["task"], r["planner"], r[a.param], r["trial"]))
    write_json(out / "results.json", dict(meta=run_metadata(), records=records))
    keys = ("task", "planner", a.param)
    rows = summarize(records, keys)
    write_text(out / "summary.md", f"# Sweep of {a.param}\n\n{summary_markdown(rows, keys)}")
    plot_sweeps(records, a.param, out)
    print((out / "summary.md").read_text())


if __name__ == "__main__":
    main()
