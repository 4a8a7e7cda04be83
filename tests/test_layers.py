"""The package's layers, read from its source (every import, at module level or inside a function):
no import cycles, and the planning layers (sdf, dynamics, robots, planners) never reach MuJoCo, the
simulator, the evaluation, the pictures or the command line."""
import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "torchcontact"
LOWER = ("torchcontact.sdf", "torchcontact.dynamics", "torchcontact.robots", "torchcontact.planners")
UPPER = ("mujoco", "torchcontact.sim", "torchcontact.evaluate", "torchcontact.viz", "torchcontact.cli",
         "torchcontact.demo", "torchcontact.studies", "torchcontact.open_loop", "torchcontact.sysid")


def _modules() -> dict:
    """Module name -> its source file, for every module of the package."""
    out = {}
    for path in PKG.rglob("*.py"):
        parts = path.relative_to(PKG.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


def _imports(name: str, path: Path, modules: dict) -> set:
    """The modules ``name`` imports anywhere in its source: package modules resolved, others by their top
    name (``mujoco``)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[:len(anchor) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            # "from pkg import sub" imports the submodule where one exists
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        else:
            continue
        for n in names:
            if n.startswith("torchcontact"):
                while n not in modules:  # an attribute of a module: the module
                    n = n.rpartition(".")[0]
                found.add(n)
            else:
                found.add(n.split(".")[0])
    found.discard(name)
    return found


def _graph():
    modules = _modules()
    return {m: _imports(m, p, modules) for m, p in modules.items()}


def _within(name: str, prefixes) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def test_the_package_has_no_import_cycles():
    graph = _graph()
    # a package's __init__ re-exporting its submodules is not a cycle with them: only edges between modules
    # count, with "a.b imports a" (its own package) left out
    edges = {m: {d for d in deps if d in graph and not m.startswith(d + ".")} for m, deps in graph.items()}
    index, low, stack, on, cycles = {}, {}, [], set(), []

    def visit(v):  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    assert not cycles, f"import cycles: {cycles}"


@pytest.mark.parametrize("layer", LOWER)
def test_planning_layers_never_reach_the_simulator_or_the_front_ends(layer):
    graph = _graph()
    bad = []
    for start in [m for m in graph if _within(m, (layer,))]:
        seen, todo = {start}, [start]
        while todo:  # everything it imports, directly or through other package modules
            for d in graph.get(todo.pop(), ()):
                if d not in seen:
                    seen.add(d)
                    todo.append(d)
        bad += [(start, d) for d in sorted(seen) if _within(d, UPPER)]
    assert not bad, f"{layer} reaches {bad}"


def test_the_walk_sees_imports_inside_functions():
    graph = _graph()
    assert "torchcontact.polygons" in graph["torchcontact.planners.gcs.modes"]  # imported inside a method
    assert "mujoco" in graph["torchcontact.sim.flipup"]


def test_every_shipped_planner_implements_the_closed_loop_interface():
    import inspect

    from torchcontact.planners.base import ClosedLoopPlanner
    from torchcontact.planners.factory import PLANNERS

    assert set(PLANNERS) == {"mppi", "crisp-mppi", "gcs-mppi", "crisp-ik"}
    for name, cls in PLANNERS.items():
        assert issubclass(cls, ClosedLoopPlanner), name
        assert not inspect.isabstract(cls), name
        assert list(inspect.signature(cls.act).parameters) == ["self", "state", "goal"], name


def test_the_planners_setting_counts_do_not_grow():
    """The fields a planner's YAML sections can set, counted from the dataclasses they fill. Issue 41 asks
    for at most 30 user-facing fields per planner; these are today's counts, so a new field has to come
    with evidence (and a lower number here when one goes)."""
    import dataclasses

    from torchcontact.planners.costs import PushingCostConfig
    from torchcontact.planners.crisp import CRISPConfig
    from torchcontact.planners.crisp_mppi import CRISPPlanConfig
    from torchcontact.planners.gcs import GCSConfig
    from torchcontact.planners.mppi import MPPIConfig

    n = lambda cls: len(dataclasses.fields(cls)) - (1 if "crisp" in {f.name for f in dataclasses.fields(cls)} else 0)  # noqa: E731
    mppi, costs, plan, crisp, gcs = (n(c) for c in (MPPIConfig, PushingCostConfig, CRISPPlanConfig, CRISPConfig, GCSConfig))
    counts = {"mppi": mppi + costs, "crisp-mppi": mppi + costs + plan + crisp, "crisp-ik": plan + crisp,
              "gcs-mppi": mppi + costs + plan + gcs + crisp}
    assert counts == {"mppi": 38, "crisp-mppi": 91, "crisp-ik": 53, "gcs-mppi": 125}, counts
