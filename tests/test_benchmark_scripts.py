"""The benchmark scripts' own logic (medians, refusals), without running their workloads."""
import pytest


def test_crisp_vs_ipopt_repeats_report_the_median_and_refuse_differing_solves():
    """benchmarks/crisp_vs_ipopt.py --repeat: a problem's repeated solves give one row with the median
    time; repeats that disagree on anything but the time are an error, not a row."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "crisp_vs_ipopt.py"
    spec = importlib.util.spec_from_file_location("crisp_vs_ipopt", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    run = dict(solver="crisp-piqp", status="converged", iterations=40, cost=9.2, success=True)
    row = script._median_run([dict(run, time_s=t) for t in (0.9, 0.5, 0.6)])
    assert row["time_s"] == 0.6 and row["times_s"] == [0.9, 0.5, 0.6] and row["iterations"] == 40
    with pytest.raises(RuntimeError, match="differ"):
        script._median_run([dict(run, time_s=0.5), dict(run, time_s=0.5, iterations=41)])
