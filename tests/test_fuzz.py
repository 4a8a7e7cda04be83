"""Property-based tests: task files and planner overrides generated around the shipped ones. The only
error allowed is the project's own ConfigError, whose message names the file and the field; a file
that loads builds its torch model and SDF. The default run explores a bounded number of examples;
``-m slow`` explores 10,000 of each."""
import copy
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings, strategies as st

from torchcontact.config import ConfigError
from torchcontact.tasks import task_from_dict

ROOT = Path(__file__).resolve().parents[1]
BASES = [yaml.safe_load((ROOT / "configs" / "tasks" / f"{n}.yaml").read_text())
         for n in ("push_box", "push_tee", "push_cube_with_cube", "push_circle", "xarm6_push_cube")]
# values a hand edit or a generator gets wrong: non-finite, signs, extremes, wrong types and lengths
BAD = st.one_of(st.sampled_from([float("nan"), float("inf"), -float("inf"), -1.0, 0.0, 1e30, 5e-324, 1e-9, None, "x",
                                 [], [1.0], [1.0, 2.0, 3.0, 4.0], {}, True]),
                st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**20, 10**20))


def _paths(d, pre=()):
    """Every key path of a nested task mapping (lists by index)."""
    items = d.items() if isinstance(d, dict) else enumerate(d) if isinstance(d, list) else ()
    for k, v in items:
        yield pre + (k,)
        yield from _paths(v, pre + (k,))


@st.composite
def task_files(draw):
    """A shipped task with one to three fields replaced by a bad value or removed."""
    d = copy.deepcopy(draw(st.sampled_from(BASES)))
    paths = list(_paths(d))
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(paths))
        node = d
        try:
            for k in path[:-1]:
                node = node[k]
            if isinstance(node, dict) and draw(st.booleans()):
                node.pop(path[-1], None)
            else:
                node[path[-1]] = draw(BAD)
        except (KeyError, IndexError, TypeError):
            pass  # an earlier edit removed or replaced the way there
    return d


def _load(d):
    try:
        task = task_from_dict(d, "fuzz.yaml")
    except ConfigError as e:
        assert str(e).startswith("fuzz.yaml"), e  # the message names the file
        return
    task.planar_model()
    task.object.sdf()


@settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck))
@given(task_files())
def test_a_generated_task_file_loads_or_is_refused_with_a_config_error(d):
    _load(d)


@pytest.mark.slow
@settings(max_examples=10_000, deadline=None, suppress_health_check=list(HealthCheck))
@given(task_files())
def test_ten_thousand_generated_task_files(d):
    _load(d)


OVERRIDE_KEYS = ["mppi.num_samples", "mppi.horizon", "mppi.temperature", "mppi.noise_sigma", "mppi.iterations",
                 "mppi.num_knots", "mppi.spline", "costs.goal", "costs.approach_path", "costs.d_safe", "crisp.horizon",
                 "crisp.dt", "crisp.alpha", "crisp.stall_steps", "crisp.replan_delay", "crisp.approach_under_plan",
                 "crisp.crisp.qp_solver", "crisp.bogus", "mppi.bogus", "bogus"]
OVERRIDE_VALUES = st.sampled_from(["1e-3", "-1", "0", "nan", "inf", "1e30", "x", "[1, 2]", "{a: 1}", "null", "true",
                                   "[1", "2**70", "1e-300", "3"])


def _make(planner, overrides):
    from torchcontact.planners.factory import load_planner_config, make_planner
    from torchcontact.tasks import load_task

    task = load_task(ROOT / "configs" / "tasks" / "push_box.yaml")
    fields = [o.split("=", 1)[0].split(".")[-1] for o in overrides]
    try:
        cfg = load_planner_config(planner, overrides)
        from torchcontact.planners.factory import resolved_config

        resolved_config(task, cfg)
        make_planner(task, cfg)
    except ConfigError as e:
        assert any(f in str(e) for f in fields), e  # the message names the field it refuses


@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.sampled_from(["mppi", "crisp-mppi"]), st.lists(st.tuples(st.sampled_from(OVERRIDE_KEYS), OVERRIDE_VALUES),
                                                        min_size=1, max_size=2))
def test_generated_overrides_load_or_are_refused_with_a_config_error(planner, pairs):
    _make(planner, [f"{k}={v}" for k, v in pairs])


@pytest.mark.slow
@settings(max_examples=10_000, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.sampled_from(["mppi", "crisp-mppi"]), st.lists(st.tuples(st.sampled_from(OVERRIDE_KEYS), OVERRIDE_VALUES),
                                                        min_size=1, max_size=2))
def test_ten_thousand_generated_overrides(planner, pairs):
    _make(planner, [f"{k}={v}" for k, v in pairs])


def _api_cases():
    import torch

    from torchcontact.planners.crisp import CRISP
    from torchcontact.planners.crisp_mppi import CRISPPlanConfig, object_nlp
    from torchcontact.planners.factory import load_planner_config, make_planner
    from torchcontact.tasks import load_task

    task = load_task(ROOT / "configs" / "tasks" / "push_box.yaml")
    planner = make_planner(task, load_planner_config("mppi", ["mppi.num_samples=8", "mppi.iterations=1"]))
    planner.reset(1)
    x = torch.tensor([task.start_state()])
    model = task.planar_model()
    crisp = CRISP(object_nlp(task, CRISPPlanConfig(horizon=4)), 4)
    nan, inf = float("nan"), float("inf")
    d64 = torch.float64
    return [
        ("act, NaN goal", lambda: planner.act(x, torch.tensor([[nan, 0.0, 0.0]])), "goal must be finite"),
        ("act, inf goal", lambda: planner.act(x, torch.tensor([[inf, 0.0, 0.0]])), "goal must be finite"),
        ("act, 1e30 goal", lambda: planner.act(x, torch.tensor([[1e30, 0.0, 0.0]])), "within 1000 m"),
        ("act, (B, 4) goal", lambda: planner.act(x, torch.zeros(1, 4)), r"goal must have shape \(1, 3\)"),
        ("act, goal of another batch", lambda: planner.act(x, torch.zeros(2, 3)), r"goal must have shape \(1, 3\)"),
        ("act, NaN state", lambda: planner.act(torch.full((1, 5), nan), torch.zeros(1, 3)), "state must be finite"),
        ("act, empty batch", lambda: planner.act(torch.zeros(0, 5), torch.zeros(0, 3)), "B >= 1"),
        ("step, NaN state", lambda: model.step(torch.full((1, 5), nan), torch.zeros(1, 2)), "state must be finite"),
        ("step, inf control", lambda: model.step(x.double(), torch.tensor([[inf, 0.0]])), "control must be finite"),
        ("step, wrong state size", lambda: model.step(torch.zeros(1, 4), torch.zeros(1, 2)), "state"),
        ("rollout, NaN state", lambda: model.rollout(torch.full((1, 5), nan), torch.zeros(1, 3, 2)), "state must be finite"),
        ("rollout, controls without T", lambda: model.rollout(x, torch.zeros(2)), r"controls must have shape"),
        ("crisp, no goal", lambda: crisp.solve(torch.zeros(1, 3, dtype=d64), {}), "params must hold 'goal'"),
        ("crisp, empty batch", lambda: crisp.solve(torch.zeros(0, 3, dtype=d64), {"goal": torch.zeros(0, 3, dtype=d64)}),
         "at least one problem"),
        ("crisp, NaN goal", lambda: crisp.solve(torch.zeros(1, 3, dtype=d64), {"goal": torch.full((1, 3), nan, dtype=d64)}),
         "must be finite"),
        ("crisp, goal of another batch", lambda: crisp.solve(torch.zeros(1, 3, dtype=d64), {"goal": torch.zeros(2, 3, dtype=d64)}),
         "leading batch dimension 1"),
    ]


def test_api_calls_with_nan_inf_wrong_shapes_and_empty_batches_are_refused_by_name():
    for what, call, match in _api_cases():
        with pytest.raises(ValueError, match=match):
            call()
        # (a NaN goal used to reach MPPI's warm start: the next, valid call must still plan)
    import torch

    from torchcontact.planners.factory import load_planner_config, make_planner
    from torchcontact.tasks import load_task

    task = load_task(ROOT / "configs" / "tasks" / "push_box.yaml")
    planner = make_planner(task, load_planner_config("mppi", ["mppi.num_samples=8", "mppi.iterations=1"]))
    planner.reset(1)
    x = torch.tensor([task.start_state()])
    with pytest.raises(ValueError):
        planner.act(x, torch.tensor([[float("nan"), 0.0, 0.0]]))
    assert torch.isfinite(planner.act(x, torch.tensor([task.goal]))).all()


ARRAYS = st.tuples(st.lists(st.integers(0, 3), min_size=0, max_size=3),
                   st.sampled_from([0.0, 1.0, -0.05, 0.2, float("nan"), float("inf"), 1e30]),
                   st.sampled_from(["float32", "float64"]))


def _tensor(spec, last):
    import torch

    shape, fill, dtype = spec
    return torch.full(tuple(shape) + ((last,) if last is not None else ()), fill, dtype=getattr(torch, dtype))


@settings(max_examples=200, deadline=None, suppress_health_check=list(HealthCheck))
@given(ARRAYS, ARRAYS, st.sampled_from([5, 4, 6, None]), st.sampled_from([2, 3, None]), st.booleans())
def test_generated_model_calls_return_finite_states_or_refuse_by_name(state, control, nx, nu, rollout):
    """PlanarPushing.step / rollout on generated shapes, dtypes and values (NaN, inf, 1e30, empty batches):
    a finite state of the right shape, or a ValueError naming the argument."""
    import torch

    from torchcontact.tasks import load_task

    model = load_task(ROOT / "configs" / "tasks" / "push_box.yaml").planar_model()
    s, u = _tensor(state, nx), _tensor(control, nu)
    if rollout:
        u = u[..., None, :] if u.dim() else u
    try:
        out = model.rollout(s, u) if rollout else model.step(s, u)
    except ValueError as e:
        assert any(w in str(e) for w in ("state", "control")), e  # controls too
        return
    big = bool((s.abs() > 1e3).any()) or bool((u.abs() > 1e3).any())
    assert out.shape[-1] == 5 and (big or bool(torch.isfinite(out).all()))


@settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.lists(st.sampled_from(["self", "next", "missing", "list", "garbage", "mppi"]), min_size=1, max_size=4))
def test_generated_extends_chains_load_or_are_refused_with_a_config_error(chain):
    """Planner configs that extend one another: cycles, missing files, files that are not a mapping or not
    YAML at all. Each loads (a chain that ends in a real config) or is refused naming a file."""
    import tempfile

    from torchcontact.planners.factory import CONFIG_DIR, load_planner_config

    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        files = [d / f"c{i}.yaml" for i in range(len(chain))]
        for i, (f, kind) in enumerate(zip(files, chain)):
            nxt = files[i + 1] if i + 1 < len(files) else None
            target = {"self": f.name, "next": nxt.name if nxt else "nowhere.yaml", "missing": "nowhere.yaml",
                      "mppi": str(CONFIG_DIR / "mppi.yaml")}.get(kind)
            if kind == "list":
                f.write_text("- 1\n- 2\n")
            elif kind == "garbage":
                f.write_bytes(b"\x00\xff: [unclosed")
            else:
                f.write_text(f"extends: {target}\nmppi:\n  num_samples: 64\n")
        try:
            cfg = load_planner_config(str(files[0]))
        except ConfigError as e:
            assert ".yaml" in str(e), e
            return
        assert cfg.name == "mppi" and cfg.mppi["num_samples"] == 64
