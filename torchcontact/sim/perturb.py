"""A simulated world that differs from the planner's model: the MuJoCo scene's frictions and mass drawn
per trial from stated ranges (``--sim-perturb``), seeded, recorded with each trial."""
from __future__ import annotations

import dataclasses

import numpy as np

from ..config import ConfigError

# perturbable fields: name -> (spec, field) of the task
FIELDS = {"friction": ("object", "friction"), "pusher_friction": ("robot", "friction"), "mass": ("object", "mass")}


def parse_perturb(spec: str | dict | None) -> dict[str, float]:
    """``"friction=0.3,pusher_friction=0.3,mass=0.2"`` (or such a dict) -> ``{field: fraction}``: each field
    is scaled by a factor drawn uniformly from [1 - fraction, 1 + fraction]. ``None`` or ``""``: none."""
    if isinstance(spec, dict):
        spec = ",".join(f"{k}={v}" for k, v in spec.items())
    out: dict[str, float] = {}
    for item in (spec or "").split(","):
        item = item.strip()
        if not item:
            continue
        if "=" not in item:
            raise ConfigError(f"--sim-perturb: expected FIELD=FRACTION, got {item!r} (fields: {', '.join(FIELDS)})")
        k, v = (x.strip() for x in item.split("=", 1))
        if k not in FIELDS:
            raise ConfigError(f"--sim-perturb: unknown field {k!r}; expected one of {', '.join(FIELDS)}")
        try:
            f = float(v)
        except ValueError:
            raise ConfigError(f"--sim-perturb: {k} must be a fraction in [0, 1), got {v!r}") from None
        if not 0 <= f < 1:
            raise ConfigError(f"--sim-perturb: {k} must be a fraction in [0, 1), got {f}")
        out[k] = f
    return out


def perturbed_tasks(task, trials: int, spec: dict[str, float], seed: int):
    """``(tasks, drawn)``: per trial a copy of ``task`` with each field of ``spec`` scaled by its own
    factor, and the values drawn (``{field: value}``). Seeded by ``seed`` and the trial's index."""
    tasks, drawn = [], []
    for i in range(trials):
        rng = np.random.default_rng([int(seed), i, 7])
        values, parts = {}, {"object": task.object, "robot": task.robot}
        for k, frac in spec.items():
            part, field = FIELDS[k]
            v = getattr(parts[part], field) * float(rng.uniform(1 - frac, 1 + frac))
            parts[part] = dataclasses.replace(parts[part], **{field: v})
            values[k] = v
        tasks.append(dataclasses.replace(task, **parts) if spec else task)
        drawn.append(values)
    return tasks, drawn
