"""Planner configs (``torchcontact/configs/planners/*.yaml``, package data) and the shipped closed-loop
planners (:class:`~torchcontact.planners.base.ClosedLoopPlanner`: ``reset(B, seeds)``, ``act(state, goal)``).
"""
from __future__ import annotations

import math
import dataclasses
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import torch

from ..config import ConfigError, apply_overrides, from_dict, load_yaml
from .base import ClosedLoopPlanner, check_goal
from .costs import PushingCostConfig, PushingObjective
from .hybrid_objective import Guidance, HybridObjective
from .mppi import MPPI, MPPIConfig
from .supervisor import Supervisor

ARM_OFF_PLANE_NOISE = 0.3  # fraction of the arm's joint noise left on the height and tilt directions
CONFIG_DIR = Path(str(resources.files("torchcontact") / "configs" / "planners"))  # the shipped planner configs
# planners that make one open-loop plan (torchcontact plan), with the closed-loop planners that follow theirs
OPEN_LOOP = {"crisp": ("crisp-mppi", "crisp-ik"), "gcs": ("gcs-mppi",)}
# the config sections each planner reads
SECTIONS = {"mppi": ("mppi", "costs", "arm_costs"), "crisp-mppi": ("mppi", "costs", "crisp", "arm_costs"),
            "gcs-mppi": ("mppi", "costs", "crisp", "gcs"), "crisp-ik": ("crisp",), "crisp": ("crisp",), "gcs": ("gcs",)}


@dataclass
class PlannerConfig:
    name: str = "mppi"
    mppi: dict = field(default_factory=dict)
    costs: dict = field(default_factory=dict)
    crisp: dict = field(default_factory=dict)  # CRISPPlanConfig fields, for crisp-mppi and crisp-ik
    arm_costs: dict = field(default_factory=dict)  # ArmCostConfig fields, for tasks with the xArm6
    gcs: dict = field(default_factory=dict)  # GCSConfig fields, for gcs-mppi
    source: str = ""  # the file it was read from (set by load_planner_config)


class MPPIPlanner(ClosedLoopPlanner):
    """MPPI on the task's torch model with the pushing objective."""

    def __init__(self, task, cfg: PlannerConfig, device: str = "cpu"):
        self.model = task.model()
        self.task_tolerance = (float(task.tolerance.position), float(task.tolerance.orientation))  # m, rad
        arm = self.arm = task.robot.kind == "xarm6"
        if arm and device != "cpu":
            self.model.kin = task.robot.kinematics(device=device)
        self.mppi_cfg = mppi_config(task, cfg, device)
        self.cost_cfg = cost_config(task, cfg)
        if arm:
            from .arm_costs import ArmObjective

            self.arm_cfg = arm_cost_config(cfg)
            self.objective = ArmObjective(self.model, task.push_height, self.cost_cfg, self.arm_cfg,
                                          task.obstacle_list())
        else:
            self.objective = PushingObjective(self.model, self.cost_cfg, task.obstacle_list())
        self.mppi = MPPI(self.model, self.objective, self.mppi_cfg)
        self.last = None

    def reset(self, batch_size: int, seeds=None):
        self.mppi.reset(batch_size, seeds)

    def act(self, state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        check_goal(goal, state.shape[0])
        with torch.no_grad():
            self.last = self.mppi.command(state, self.context(state, goal), diagnostics=False)
        return self.last.action

    def context(self, state: torch.Tensor, goal: torch.Tensor) -> dict:
        """MPPI's context at ``state (B, nx)``: the goal ``(B, 3)`` and, for the arm, the joint noise map."""
        ctx = {"goal": goal}
        if self.arm:
            # joint noise on the directions that keep the tip's height and the stick vertical: random
            # joint velocities otherwise mostly lift, sink or tilt the tip, and those samples all lose
            # (some noise stays off them, or a drift of the height could never be corrected)
            P = self.model.kin.planar_projector(state[:, 3:9]).to(state)
            ctx["noise_map"] = P + ARM_OFF_PLANE_NOISE * (torch.eye(6, dtype=P.dtype, device=P.device) - P)
        return ctx


def plan_section(task, cfg: PlannerConfig) -> dict:
    """The config's ``crisp`` section for ``task``: its ``with_obstacles`` subsection (settings for
    scenes with obstacles) merged over the rest when the task has obstacles, dropped otherwise. So in a
    scene with obstacles a setting there wins over the same one outside it: override it as
    ``crisp.with_obstacles.NAME=VALUE``."""
    plan = dict(cfg.crisp)
    extra = plan.pop("with_obstacles", None) or {}
    if not isinstance(extra, dict):
        raise ConfigError(f"planner.crisp.with_obstacles must be a mapping of crisp settings, got {extra!r}")
    return {**plan, **extra} if task.obstacles else plan


def mppi_config(task, cfg: PlannerConfig, device: str = "cpu") -> MPPIConfig:
    """``cfg``'s ``mppi`` section for ``task``: the task's dt and the robot's speed bounds unless it sets them."""
    vmax = task.robot.joint_speed if task.robot.kind == "xarm6" else task.robot.max_speed
    mcfg = dict(cfg.mppi)
    mcfg.setdefault("dt", task.dt)
    mcfg.setdefault("u_min", -vmax)
    mcfg.setdefault("u_max", vmax)
    mcfg["device"] = device
    return from_dict(MPPIConfig, mcfg, "planner", "mppi")


def cost_config(task, cfg: PlannerConfig) -> PushingCostConfig:
    """``cfg``'s ``costs`` section for ``task``: no orientation term where the goal has no orientation."""
    costs = dict(cfg.costs)
    if task.tolerance.orientation >= math.pi:  # orientation is not part of the goal (a disk, say)
        costs.setdefault("orientation_scale", 0.0)
    return from_dict(PushingCostConfig, costs, "planner", "costs")


def arm_cost_config(cfg: PlannerConfig):
    from .arm_costs import ArmCostConfig

    return from_dict(ArmCostConfig, dict(cfg.arm_costs), "planner", "arm_costs")


def resolved_config(task, cfg: PlannerConfig) -> dict:
    """``cfg`` as ``task``'s planner runs it: every section its planner reads, with the defaults filled in
    (what a results file records)."""
    out = {"name": cfg.name, "source": cfg.source}
    if cfg.name in ("mppi", "crisp-mppi", "gcs-mppi"):
        out["mppi"] = dataclasses.asdict(mppi_config(task, cfg))
        out["costs"] = dataclasses.asdict(cost_config(task, cfg))
        if task.robot.kind == "xarm6":
            out["arm_costs"] = dataclasses.asdict(arm_cost_config(cfg))
    if cfg.name == "gcs-mppi":
        out["crisp"] = dataclasses.asdict(gcs_plan_config(cfg))
    elif cfg.name in ("crisp-mppi", "crisp"):
        margin = cost_config(task, cfg).d_safe if cfg.name == "crisp-mppi" else None
        out["crisp"] = dataclasses.asdict(crisp_plan_config(task, cfg, margin))
    elif cfg.name == "crisp-ik":
        out["crisp"] = dataclasses.asdict(crisp_ik_plan_config(task, cfg))
    if cfg.name in ("gcs", "gcs-mppi"):
        from .gcs import GCSConfig

        out["gcs"] = dataclasses.asdict(from_dict(GCSConfig, dict(cfg.gcs), "planner", "gcs"))
    return out


def crisp_ik_plan_config(task, cfg: PlannerConfig):
    """crisp-ik's plan: ``cfg``'s ``crisp`` section for ``task`` over ``CRISPPlanConfig``'s defaults."""
    from .crisp_mppi import CRISPPlanConfig

    return from_dict(CRISPPlanConfig, plan_section(task, cfg), "planner", "crisp")


def gcs_plan_config(cfg: PlannerConfig):
    """gcs-mppi's reference grid and re-planning: ``cfg``'s ``crisp`` section over ``gcs_mppi.GCS_REFERENCE_DEFAULTS``."""
    from .crisp_mppi import CRISPPlanConfig
    from .gcs_mppi import GCS_REFERENCE_DEFAULTS

    return from_dict(CRISPPlanConfig, {**GCS_REFERENCE_DEFAULTS, **dict(cfg.crisp)}, "planner", "crisp")


def crisp_plan_config(task, cfg: PlannerConfig, obstacle_margin: float | None = None):
    """The :class:`~torchcontact.planners.crisp_mppi.CRISPPlanConfig` of ``cfg``'s ``crisp`` section for
    ``task``. The plan keeps the object ``obstacle_margin`` (m; default J_SDF's ``d_safe``) from obstacles
    unless the section sets its own."""
    from .crisp_mppi import CRISPPlanConfig

    margin = PushingCostConfig().d_safe if obstacle_margin is None else obstacle_margin
    return from_dict(CRISPPlanConfig, {"obstacle_margin": margin, **plan_section(task, cfg)}, "planner", "crisp")


class CRISPMPPIPlanner(MPPIPlanner):
    """MPPI with the hybrid reward J = alpha J_CRISP + (1 - alpha) J_SDF around a CRISP plan."""

    def __init__(self, task, cfg: PlannerConfig, device: str = "cpu"):
        from .reference import CRISPReference

        super().__init__(task, cfg, device)
        # the plan keeps the object as far from obstacles as J_SDF's clearance term (d_safe) unless the
        # crisp section says otherwise (docs/design/crisp_mppi.md, obstacle_margin)
        self.plan_cfg = crisp_plan_config(task, cfg, self.cost_cfg.d_safe)
        self.reference = CRISPReference(task, self.plan_cfg, self.model)
        self.objective = HybridObjective(self.objective, self.plan_cfg, slice(9, 11) if self.arm else slice(3, 5))
        self.mppi = MPPI(self.model, self.objective, self.mppi_cfg)
        self.supervisor = Supervisor(self.plan_cfg, self.task_tolerance)

    def reset(self, batch_size: int, seeds=None):
        super().reset(batch_size, seeds)
        self.reference.reset(batch_size)
        self.supervisor.reset(batch_size)

    def act(self, state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        check_goal(goal, state.shape[0])
        ctx = self.context(state, goal)
        with torch.no_grad():
            self.last = self.mppi.command(state, ctx, diagnostics=False)
        self.reference.tick()
        return self.last.action

    def context(self, state: torch.Tensor, goal: torch.Tensor) -> dict:
        """Re-plan the problems that need it and return MPPI's context at ``state (B, nx)``, ``goal
        (B, 3)``: the goal and the :class:`~torchcontact.planners.hybrid_objective.Guidance` (the plan's
        window over the horizon and the hand-over state). The plans' clocks advance in :meth:`act`."""
        planar = planar_state(self.model, state)
        self.reference.update(planar, goal, self.model.dt)
        restart = self.supervisor.step(planar, goal)
        if restart:  # a fresh plan, from where the object stands
            self.reference.restart(restart)
        ref, kw = self.reference.follower, dict(device=state.device, dtype=state.dtype)
        on = self.supervisor.plan_on(state, goal)
        guidance = Guidance(
            window=ref.window(self.mppi_cfg.horizon, state.dtype, state.device),
            # a problem without a plan (a GCS plan that failed) is J_SDF's alone: tracking its resting
            # reference would hold the object where the planner gave up
            on=(on & ref.planned.to(on.device)).to(state.dtype),
            engaged=ref.ever_engaged.to(**kw), blocked=ref.blocked.to(**kw), waiting=(~ref.engaged).to(**kw),
            contact_now=ref.contact_now().to(**kw))
        return {**super().context(state, goal), "guidance": guidance}


class GCSMPPIPlanner(CRISPMPPIPlanner):
    """crisp-mppi's hybrid reward around a GCS plan (:mod:`~torchcontact.planners.gcs_mppi`): GCS
    picks the contact modes, MPPI tracks the plan. The ``crisp`` section sets the reference grid and
    re-planning (defaults: ``gcs_mppi.GCS_REFERENCE_DEFAULTS``), ``gcs`` the GCS planner."""

    def __init__(self, task, cfg: PlannerConfig, device: str = "cpu"):
        from .gcs import GCSConfig
        from .gcs_mppi import GCSReference

        if task.robot.kind != "pusher":
            raise ConfigError(f"gcs-mppi plans for a disk pusher; task {task.name!r} has robot.kind {task.robot.kind!r}")
        MPPIPlanner.__init__(self, task, cfg, device)
        self.plan_cfg = gcs_plan_config(cfg)
        self.reference = GCSReference(task, self.plan_cfg, self.model, from_dict(GCSConfig, dict(cfg.gcs), "planner", "gcs"))
        self.objective = HybridObjective(self.objective, self.plan_cfg)
        self.mppi = MPPI(self.model, self.objective, self.mppi_cfg)
        self.supervisor = Supervisor(self.plan_cfg, self.task_tolerance)


class CRISPIKPlanner(ClosedLoopPlanner):
    """The seed's CRISP + IK baseline: execute the plan's contact trajectory
    (:class:`~torchcontact.planners.contact_tracking.ContactTracker`), re-planning as crisp-mppi does.
    For the pusher the IK is the identity; the arm follows the tip commands by resolved rates."""

    def __init__(self, task, cfg: PlannerConfig, device: str = "cpu"):
        from .contact_tracking import ContactTracker
        from .reference import CRISPReference

        self.model = task.model()
        self.arm = task.robot.kind == "xarm6"
        self.plan_cfg = crisp_ik_plan_config(task, cfg)
        self.reference = CRISPReference(task, self.plan_cfg, self.model)
        self.tracker = ContactTracker(self.reference.follower, self.model, task.robot.max_speed, self.model.dt)
        if self.arm:
            from ..robots.ik import ResolvedRate

            self.ik = ResolvedRate(task.robot.kinematics(torch.float64), task.push_height, task.robot.joint_speed,
                                   self.model.dt)

    def reset(self, batch_size: int, seeds=None):
        self.reference.reset(batch_size)

    def act(self, state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        check_goal(goal, state.shape[0])
        planar = planar_state(self.model, state)
        self.reference.update(planar, goal, self.model.dt)
        v, engaged = self.tracker.act(planar.detach().double().cpu())
        self.reference.tick(engaged)
        if self.arm:
            v = self.ik.joint_velocities(state[:, 3:9].detach().double().cpu(), v)
        return v.to(state)


def planar_state(model, state: torch.Tensor) -> torch.Tensor:
    """``(B, 5)`` object pose and pusher position: the state itself for a pusher, the tip's (x, y) by
    forward kinematics for the arm."""
    if state.shape[-1] == 5:
        return state
    tip = model.kin.tip(state[..., 3:9]).to(state)
    return torch.cat((state[..., :3], tip[..., :2]), dim=-1)


PLANNERS = {"mppi": MPPIPlanner, "crisp-mppi": CRISPMPPIPlanner, "crisp-ik": CRISPIKPlanner, "gcs-mppi": GCSMPPIPlanner}


def load_planner_config(name_or_path: str = "mppi", overrides=(), robot: str | None = None) -> PlannerConfig:
    """A planner config by name (``NAME.yaml`` in :data:`CONFIG_DIR`; for ``robot="xarm6"``,
    ``xarm6-NAME.yaml`` where it exists) or path, with ``--set`` overrides written ``planner.FIELD=VALUE``
    or ``FIELD=VALUE`` (``mppi.num_samples=512``)."""
    p = Path(name_or_path)
    names = sorted(set(PLANNERS) | set(OPEN_LOOP))
    if not p.suffix:
        p = CONFIG_DIR / f"{name_or_path}.yaml"
        if robot is not None and robot != "pusher" and (CONFIG_DIR / f"{robot}-{name_or_path}.yaml").is_file():
            p = CONFIG_DIR / f"{robot}-{name_or_path}.yaml"  # the config validated for that robot
        if not p.is_file():
            raise ConfigError(f"unknown planner '{name_or_path}': no {p}; expected one of {names} or a path")
        else:
            data = _extended(load_yaml(p), p)
    else:
        data = _extended(load_yaml(p), p)
    ov = [_route(o.split("planner.", 1)[1] if o.startswith("planner.") else o) for o in overrides]
    data = apply_overrides(data, ov, "--set")
    cfg = from_dict(PlannerConfig, data, str(p))
    if cfg.name not in PLANNERS and cfg.name not in OPEN_LOOP:
        raise ConfigError(f"{p}: unknown planner name '{cfg.name}'; expected one of {names}")
    cfg.source = str(p)
    read = SECTIONS.get(cfg.name, ())
    for section in ("mppi", "costs", "crisp", "arm_costs", "gcs"):
        if getattr(cfg, section) and section not in read:
            raise ConfigError(f"{p} (with --set {list(overrides)}): planner '{cfg.name}' does not read a '{section}' "
                              f"section (it reads {', '.join(read)}); remove it, or choose a planner that uses it")
    return cfg


def check_closed_loop(cfg: PlannerConfig, command: str = "validate") -> None:
    """Refuse an open-loop planner (``crisp``, ``gcs``) where a closed loop runs, naming the ones that follow it."""
    if cfg.name in OPEN_LOOP:
        raise ConfigError(f"planner '{cfg.name}' makes one open-loop plan (torchcontact plan TASK --planner "
                          f"{cfg.name}); '{command}' runs a closed loop: use {' or '.join(OPEN_LOOP[cfg.name])}, which "
                          f"follow its plans")


def check_memory(task, cfg: PlannerConfig, batch_size: int, device: str = "cpu") -> None:
    """A ConfigError, with the estimate, when the MPPI update of ``cfg`` for ``batch_size`` problems of
    ``task`` cannot fit in the device's memory (checked before any trial runs; every closed-loop planner
    samples with the same ``mppi`` section)."""
    planner = MPPIPlanner(task, cfg, device)
    state = torch.tensor(task.start_state(), dtype=planner.mppi.dtype, device=planner.mppi.device)
    state = state.expand(batch_size, -1).clone()
    goal = torch.tensor(task.goal, dtype=state.dtype, device=state.device).expand(batch_size, -1).clone()
    try:
        planner.mppi.check_memory(state, planner.context(state, goal))
    except ValueError as e:
        raise ConfigError(f"{task.name} / {cfg.name}: {e}") from None


def _extended(data: dict, path: Path, depth: int = 0) -> dict:
    """``extends: OTHER.yaml`` (relative to the file): OTHER's fields, with this file's on top (nested
    sections merged key by key)."""
    base = data.pop("extends", None) if isinstance(data, dict) else None
    if base is None:
        return data
    if depth > 8:
        raise ConfigError(f"{path}: 'extends' nests more than 8 files deep (a cycle?)")
    bp = path.parent / str(base)
    if not bp.is_file():
        raise ConfigError(f"{path}: extends '{base}', but {bp} is not a file")

    def merge(a, b):
        return {**a, **{k: merge(a[k], v) if isinstance(v, dict) and isinstance(a.get(k), dict) else v
                        for k, v in b.items()}}

    return merge(_extended(load_yaml(bp), bp, depth + 1), data)


def _route(item: str) -> str:
    """``num_samples=512`` -> ``mppi.num_samples=512``, ``approach=2`` -> ``costs.approach=2``: a bare
    field goes to the section that has it."""
    import dataclasses

    key = item.split("=", 1)[0].strip()
    if "." in key or key in {f.name for f in dataclasses.fields(PlannerConfig)}:
        return item
    if key in {f.name for f in dataclasses.fields(MPPIConfig)}:
        return "mppi." + item
    if key in {f.name for f in dataclasses.fields(PushingCostConfig)}:
        return "costs." + item
    from .crisp_mppi import CRISPPlanConfig

    if key in {f.name for f in dataclasses.fields(CRISPPlanConfig)}:
        return "crisp." + item
    return item


def make_planner(task, cfg: PlannerConfig, device: str = "cpu"):
    """The closed-loop planner of ``cfg`` for ``task`` (``reset(B, seeds)``, ``act(state, goal)``)."""
    check_closed_loop(cfg)
    return PLANNERS[cfg.name](task, cfg, device)
