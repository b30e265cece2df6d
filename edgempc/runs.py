"""Fly one run as a child `edgempc fly` and read its summary (for sweeps and benchmarks)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path


def fly_cell(out: Path, *args: str, timeout_s: float | None = None) -> dict:
    """Run `edgempc fly --out OUT ARGS...`; the summary, or {"completed": False, "error": ...}."""
    cmd = [sys.executable, "-m", "edgempc.cli", "fly", "--out", str(out), *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    summary = out / "summary.json"
    if not summary.exists():
        return {"completed": False, "error": proc.stderr[-2000:]}
    return json.loads(summary.read_text())
