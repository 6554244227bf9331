"""What every command leaves in its output folder to be rerun: ``config.yaml`` and ``run.json``.

``config.yaml`` is the resolved, validated config (every default and override filled in), in
the layout of the command's schema, so ``load_run_config(path, Schema)`` gives back an equal
dataclass. ``run.json`` says what ran it: the package version, the git commit of the source
tree (if it is a git checkout), the command line and the start time.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from retnav.atomic import atomic_write_text

CONFIG_FILE = "config.yaml"
RUN_FILE = "run.json"
_started_unix: float | None = None


def mark_start() -> None:
    """Record now as the command's start time (the entry point calls it first)."""
    global _started_unix
    _started_unix = time.time()


def git_commit(path: str | Path | None = None) -> tuple[str | None, bool | None]:
    """(commit hash, tracked files modified) of the git checkout holding ``path`` (default:
    this package's source); (None, None) outside a checkout or without git."""
    where = Path(path) if path is not None else Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=where, capture_output=True,
                              text=True, timeout=5)
        if head.returncode != 0:
            return None, None
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                                cwd=where, capture_output=True, text=True, timeout=10)
        dirty = bool(status.stdout.strip()) if status.returncode == 0 else None
        return head.stdout.strip(), dirty
    except (OSError, subprocess.SubprocessError):
        return None, None


def run_info(started_unix: float | None = None) -> dict[str, Any]:
    """The ``run.json`` record: version, git commit, command line, start time (UTC, ISO 8601)."""
    import retnav

    t = started_unix or _started_unix or time.time()
    commit, dirty = git_commit()
    return {
        "package": "retnav",
        "version": retnav.__version__,
        "git_commit": commit,
        "git_dirty": dirty,
        "command": [Path(sys.argv[0]).name, *sys.argv[1:]] if sys.argv else [],
        "command_line": shlex.join(sys.argv) if sys.argv else "",
        "started": dt.datetime.fromtimestamp(t, dt.UTC).isoformat(timespec="seconds"),
        "started_unix": round(t, 3),
        "python": sys.version.split()[0],
    }


def config_yaml(cfg: Any) -> str:
    """The resolved YAML of a schema dataclass instance (or an OmegaConf node)."""
    from omegaconf import OmegaConf

    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        node = OmegaConf.structured(cfg)
    else:
        node = OmegaConf.create(cfg)
    return OmegaConf.to_yaml(node, resolve=True)


def write_run_files(output_dir: str | Path, cfg: Any,
                    started_unix: float | None = None) -> dict[str, str]:
    """Write ``output_dir/config.yaml`` (the resolved ``cfg``) and ``output_dir/run.json``.

    Args:
        output_dir: the command's output folder (created if missing).
        cfg: the validated top-level config (a schema dataclass such as ``NavigateApp``).
        started_unix: the start time (s since the epoch); default: :func:`mark_start`'s, else
            now.

    Returns:
        ``{"config_file": "config.yaml", "run_file": "run.json"}``, names relative to
        ``output_dir``, for the command's summary.
    """
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / CONFIG_FILE, config_yaml(cfg))
    atomic_write_text(out / RUN_FILE, json.dumps(run_info(started_unix), indent=1) + "\n")
    return {"config_file": CONFIG_FILE, "run_file": RUN_FILE}


def load_run_config(path: str | Path, schema: type) -> Any:
    """A ``config.yaml`` loaded back into ``schema`` (a dataclass type) and validated.

    Unknown or mistyped keys raise OmegaConf's errors, as a composed config would.
    """
    from omegaconf import OmegaConf

    p = Path(path)
    if p.is_dir():
        p = p / CONFIG_FILE
    node = OmegaConf.merge(OmegaConf.structured(schema), OmegaConf.load(p))
    obj = OmegaConf.to_object(node)
    if hasattr(obj, "validate"):
        obj.validate()
    return obj
