"""The project's own contract: README commands, CI script, public API."""
import re
from pathlib import Path

import torchcontact

ROOT = Path(__file__).resolve().parents[1]


def quickstart_commands():
    text = (ROOT / "README.md").read_text()
    section = text.split("## Quickstart", 1)[1]
    block = re.search(r"```bash\n(.*?)```", section, re.S).group(1)
    return [line for line in block.splitlines() if line.strip()]


def test_readme_has_two_quickstart_commands_and_ci_runs_the_test_one():
    cmds = quickstart_commands()
    assert len(cmds) == 2
    assert "torchcontact demo" in cmds[0] and "pytest" in cmds[1]
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert cmds[1] in ci


def test_public_api_is_documented():
    readme = (ROOT / "README.md").read_text()
    for name in torchcontact.__all__:
        assert f"`{name}" in readme or f"{name}(" in readme, name


def test_planner_configs_ship_inside_the_package():
    """Every planner config is package data (found through importlib.resources, none embedded in code),
    so an installed package plans without the repository."""
    import fnmatch
    import tomllib

    from torchcontact.planners import factory

    pkg_dir = ROOT / "torchcontact" / "configs" / "planners"
    assert factory.CONFIG_DIR == pkg_dir
    globs = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["torchcontact"]
    names = sorted(p.name for p in pkg_dir.glob("*.yaml"))
    assert names and all(any(fnmatch.fnmatch(f"configs/planners/{n}", g) for g in globs) for n in names)
    for n in names:
        cfg = factory.load_planner_config(n[:-5])
        assert Path(cfg.source) == pkg_dir / n
    assert not hasattr(factory, "DEFAULT_CONFIGS")
