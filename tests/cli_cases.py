"""Helpers for tests that run the CLI in a fresh process on a shortened shipped task."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def cli_command(args) -> list:
    """The command line of ``torchcontact ARGS`` (the installed script, else ``python -m torchcontact``)."""
    exe = shutil.which("torchcontact") or sys.executable
    return ([exe] if exe != sys.executable else [sys.executable, "-m", "torchcontact"]) + list(args)


def run_cli(args, cwd, timeout=600):
    """``torchcontact ARGS`` in a fresh process in ``cwd``, one torch thread: ``(returncode, stdout, stderr)``."""
    p = subprocess.run(cli_command(args), cwd=cwd, capture_output=True, text=True, timeout=timeout,
                       env=dict(os.environ, OMP_NUM_THREADS="1"))
    return p.returncode, p.stdout, p.stderr


def short_task(tmp_path, name="push_box.yaml", **fields):
    """A shipped task file with ``fields`` replaced (a shorter ``time_limit``, say), written to ``tmp_path``."""
    data = yaml.safe_load((ROOT / "configs" / "tasks" / name).read_text())
    data.update(fields)
    path = tmp_path / f"short_{name}"
    path.write_text(yaml.safe_dump(data))
    return path
