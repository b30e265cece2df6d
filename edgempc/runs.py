"""Run folders: what makes a folder a run of ours, getting one ready to be (re)written, and
flying one run as a child `edgempc fly` (for sweeps and benchmarks)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

from configs.loader import ConfigError

# A folder holding one of these is a run of ours (a fleet's top folder: fleet.json).
RUN_MARKERS = ("vehicle.mcap", "edge.mcap", "summary.json", "fleet.json")
# The figures the report draws (edgempc.figures names its files from this).
FIGURES = (
    "latency_per_step.png",
    "latency_distribution.png",
    "trajectory_3d.png",
    "axes_and_error.png",
    "hover_thrust.png",
)
# Everything a run writes: cleared before a run of ours is written again, so nothing of the
# old run (a figure the new one does not draw, a report of a run that then crashed) stays.
RUN_FILES = (
    *RUN_MARKERS,
    "report.md",
    "latency.csv",
    "vehicle.log",
    "edge.log",
    "replay_resolve.json",
    "settings.json",  # the run's resolved settings, which its children flew
    "vehicle.toml",  # a fleet vehicle's own configs, before settings.json held them
    "controller.toml",
    *FIGURES,
)
_FLEET_MEMBER = re.compile(r"vehicle_\d+")


class RunDirError(ConfigError):
    """A run folder (`--out`) that cannot or must not be written."""


def is_run(path: Path) -> bool:
    return any((path / name).is_file() for name in RUN_MARKERS)


def ensure_dir(path: Path, flag: str = "--out") -> Path:
    """Create the folder (and parents) and check that files can be made in it: a read-only or
    pseudo file system (/proc) is one error here, not a traceback from a log writer later."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except FileExistsError:
        raise RunDirError(f"{flag} {path}: exists and is not a folder") from None
    except OSError as exc:
        raise RunDirError(f"{flag} {path}: cannot write there ({exc.strerror or exc})") from None
    return path


def clear_run(path: Path) -> list[str]:
    """Delete a run's own files (RUN_FILES, also in a fleet's vehicle_<i> folders, which go
    when nothing else is left in them); anything else stays. The names deleted."""
    gone = []
    for name in RUN_FILES:
        f = path / name
        if f.is_file():
            f.unlink()
            gone.append(name)
    for sub in sorted(path.iterdir()):
        if sub.is_dir() and _FLEET_MEMBER.fullmatch(sub.name) and is_run(sub):
            gone += [f"{sub.name}/{n}" for n in clear_run(sub)]
            if not any(sub.iterdir()):
                sub.rmdir()
    return gone


def prepare_run_dir(path: Path, force: bool = False) -> Path:
    """Get `--out` ready for a new run: created if missing; a run of ours is rewritten (its
    old files cleared first); a non-empty folder that is not a run of ours is refused unless
    `force` (then its other files are left alone beside the run)."""
    path = Path(path)
    if path.is_dir() and any(path.iterdir()):
        if is_run(path):
            clear_run(path)
        elif not force:
            raise RunDirError(
                f"--out {path}: not empty and not a run folder (no {', '.join(RUN_MARKERS[:3])}):"
                " pick another folder or pass --force to write the run into it"
            )
    return ensure_dir(path)


def fly_cell(out: Path, *args: str, timeout_s: float | None = None) -> dict:
    """Run `edgempc fly --out OUT ARGS...`; the summary, or {"completed": False, "error": ...}."""
    cmd = [sys.executable, "-m", "edgempc.cli", "fly", "--out", str(out), *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    summary = out / "summary.json"
    if not summary.exists():
        return {"completed": False, "error": proc.stderr[-2000:]}
    return json.loads(summary.read_text())
