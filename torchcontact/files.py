"""Files written whole or not at all: JSON (NaN and infinities as null), text, and a temporary path
beside a target for writers that take a file name (figures, GIFs), renamed into place when done."""
from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path


def writable_dir(path, what: str = "--out") -> Path:
    """``path`` as a folder that exists and takes files (created if missing), checked before any work
    starts; a ConfigError naming ``what`` and the path otherwise."""
    from .config import ConfigError

    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ConfigError(f"{what} {p}: exists and is not a folder")
    try:
        p.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=p, prefix=".write-check-")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise ConfigError(f"{what} {p}: cannot write there ({e.strerror or e})") from None
    return p


def _json_ready(obj):
    """``obj`` with NaN and infinities as None (JSON has neither) and tuples as lists."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_ready(v) for v in obj]
    return obj


PARTIAL = ".partial-"  # the prefix of a file being written (left behind only by a killed process)


def remove_partials(folder) -> int:
    """Delete the half-written files a killed process left in ``folder``; how many there were."""
    gone = 0
    for f in Path(folder).glob(PARTIAL + "*"):
        f.unlink(missing_ok=True)
        gone += 1
    return gone


def atomic_path(path) -> str:
    """A new temporary file beside ``path`` (same suffix, mode 644) to write and then
    ``os.replace(tmp, path)``; its folder is created."""
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=PARTIAL, suffix=os.path.splitext(str(path))[1])
    os.close(fd)
    os.chmod(tmp, 0o644)  # mkstemp makes it private
    return tmp


def write_text(path, text: str) -> None:
    """``text`` to ``path`` through a temporary file, flushed to disk, and a rename: never a half-written
    file, even if the process is killed or the machine stops."""
    tmp = atomic_path(path)
    try:
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path, obj) -> None:
    """``obj`` as indented JSON to ``path``, atomically (see :func:`write_text`); NaN and infinities
    are written as null."""
    write_text(path, json.dumps(_json_ready(obj), indent=1, allow_nan=False))


def append_jsonl(path, objs) -> None:
    """``objs`` appended to ``path`` as one JSON line each, flushed and fsynced before returning: a line
    on disk is a finished one (a killed writer can leave only a torn last line, which
    :func:`read_jsonl` drops)."""
    text = "".join(json.dumps(_json_ready(o), allow_nan=False) + "\n" for o in objs)
    with open(path, "a") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


def read_jsonl(path, repair: bool = False) -> list:
    """The objects of a JSON-lines file (none if it is missing). A last line without its newline was
    torn by a killed writer: dropped, and with ``repair`` cut from the file so that appends start on a
    fresh line. Any other line that is not JSON is a ConfigError naming the file and the line."""
    from .config import ConfigError

    p = Path(path)
    if not p.is_file():
        return []
    text = p.read_text()
    whole, _, torn = text.rpartition("\n")
    if torn and repair:
        with open(p, "r+") as f:
            f.truncate(len(whole.encode()) + 1 if whole else 0)
            f.flush()
            os.fsync(f.fileno())
    out = []
    for n, line in enumerate(whole.split("\n") if whole else [], 1):
        try:
            out.append(json.loads(line))
        except ValueError as e:
            raise ConfigError(f"{p}: line {n} is not a JSON record ({e})") from None
    return out
