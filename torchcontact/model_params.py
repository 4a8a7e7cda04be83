"""Model parameter files: the pushing model's physical parameters fitted to one object (``torchcontact
fit-model``), named by a task file's ``model:`` and refused for another object or out of range."""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

from .config import ConfigError
from .files import write_json

PARAMS_FORMAT = "torchcontact-model-params/1"


def object_fingerprint(task) -> str:
    """A short hash of the task's object geometry (shape, sizes, mesh bytes): parameters fitted to one
    object are refused for another."""
    o = task.object
    fields = dict(shape=o.shape, size=o.size, radius=o.radius, radii=o.radii, vertices=o.vertices, scale=o.scale,
                  height=o.height)
    h = hashlib.sha256(json.dumps(fields, sort_keys=True, default=str).encode())
    if o.path:
        h.update(Path(o.path).read_bytes())
    return h.hexdigest()[:16]


def residual_path(path) -> Path:
    """Where :func:`save_params` writes a parameter file's residual: beside it, ``NAME.residual.pt``."""
    path = Path(path)
    return path.with_name(path.stem + ".residual.pt")


def save_params(path, task, result) -> None:
    """``result``'s fitted ``rho`` and ``pusher_friction`` (a :class:`~torchcontact.sysid.FitResult`) as
    JSON with the object's fingerprint, for a task file's ``model:``; a kept residual goes to
    :func:`residual_path` first and the JSON names it (relative to its folder)."""
    data = dict(format=PARAMS_FORMAT, task=task.name, object=object_fingerprint(task), rho=result.rho,
                pusher_friction=result.pusher_friction, units=dict(rho="m", pusher_friction="-"))
    if getattr(result, "residual_net", None) is not None:
        net = residual_path(path)
        result.residual_net.save(net)
        data["residual"] = net.name
    write_json(path, data)


def load_params(path, task=None) -> dict:
    """``{"rho": m, "pusher_friction": -, "residual": TwistResidual or None}`` from a parameter file, checked:
    its format, finite values in physical range (rho > 0, friction >= 0), a readable residual fitted at the
    task's dt and speed and, with ``task``, the same object. :class:`ConfigError` names the file and the
    field."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ConfigError(f"{path}: not a model parameter file: {e}") from None
    if not isinstance(data, dict) or data.get("format") != PARAMS_FORMAT:
        raise ConfigError(f"{path}: format must be {PARAMS_FORMAT!r} (a file from torchcontact fit-model)")
    out = {}
    for k, positive in (("rho", True), ("pusher_friction", False)):
        v = data.get(k)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or (v <= 0 if positive else v < 0):
            raise ConfigError(f"{path}: {k} must be a finite number {'> 0' if positive else '>= 0'}, got {v!r}")
        out[k] = float(v)
    if task is not None and data.get("object") != object_fingerprint(task):
        raise ConfigError(f"{path}: fitted to object of task {data.get('task')!r} (fingerprint {data.get('object')}); "
                          f"task {task.name!r} has another object ({object_fingerprint(task)})")
    out["residual"] = None
    if data.get("residual") is not None:
        from .dynamics.residual import TwistResidual

        if not isinstance(data["residual"], str):
            raise ConfigError(f"{path}: residual must be a file name (a TwistResidual beside it), got {data['residual']!r}")
        net_path = path.parent / data["residual"]
        try:
            net = TwistResidual.load(net_path)
        except ValueError as e:
            raise ConfigError(f"{path}: residual: {e}") from None
        if net.meta.get("object") != data.get("object"):
            raise ConfigError(f"{path}: residual {net_path} was fitted to another object (fingerprint "
                              f"{net.meta.get('object')}, this file's {data.get('object')})")
        if task is not None:
            try:
                net.check_scales(task.dt, task.robot.max_speed)
            except ValueError as e:
                raise ConfigError(f"{path}: {net_path}: {e}") from None
        out["residual"] = net
    return out
