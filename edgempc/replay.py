"""`edgempc replay FILE.mcap`: a recorded flight as a regression check and a what-if tool.

--resolve feeds the logged MPC inputs (state handed to the MPC, reference time, previous input,
and with the disturbance model the disturbance estimate it predicted with) back into a fresh
NMPC, in order, so warm starts evolve as they did, and reports how the new
commands differ from the logged ones (max and RMS per input). With the controller config of the
run this reproduces the logged commands (exactly, for a lockstep run, where no solve missed its
deadline); with another config (`--controller-config`) it shows what that change would have
commanded on the same states.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from configs.loader import from_dict

if TYPE_CHECKING:
    from edge_controller.settings import ControllerConfig
from runlog.reader import LogError, RunLog, read_log

INPUTS = ("T_mps2", "roll_d_rad", "pitch_d_rad")
NEEDED_TOPICS = ("/edge/command", "/edge/mission")


def edge_log(path: Path) -> RunLog:
    """The edge log of a run (a run folder or its edge.mcap), checked for what replay needs."""
    path = Path(path)
    if path.is_dir():
        path = path / "edge.mcap"
    log = read_log(path)
    missing = [m for m in ("controller_config", "mission") if m not in log.metadata]
    missing += [t for t in NEEDED_TOPICS if not log.topic(t)]
    if missing:
        raise LogError(f"{path}: not a replayable edge log: missing {', '.join(missing)}")
    cmds = log.topic("/edge/command")
    if not all(k in cmds[0] for k in ("x0", "u_prev", "t_ref_s")):
        raise LogError(f"{path}: commands lack x0/u_prev/t_ref_s (logged by an older edgempc)")
    return log


def resolve(log: RunLog, cfg: ControllerConfig | None = None) -> dict[str, Any]:
    # Imported here: `edgempc vehicle` builds the same argument parser and needs none of it.
    from edge_controller.mpc import Mpc
    from edge_controller.settings import ControllerConfig
    from edgempc.report import mission_segments

    """Re-solve every logged command; the differences per input, and the new commands."""
    logged_cfg = from_dict(
        ControllerConfig, json.loads(log.metadata["controller_config"]["json"]), "log"
    )
    cfg = cfg or logged_cfg
    segments = mission_segments(log)  # the flight's mission, then any switched to on the bus
    # Timing is not replayable: no deadline, so every step is the solver's own answer.
    mpc = Mpc(cfg.model, dataclasses.replace(cfg.mpc, deadline_s=None), cfg.offset_free)
    same = cfg == logged_cfg
    mpc.warmup()
    offsets = cfg.mpc.reference_offsets_s()
    logged, new, fallbacks = [], [], 0
    for c in log.topic("/edge/command"):
        t_state_s = c["time_boot_ms"] / 1000.0
        mission = next(m for t_begin, m, _ in reversed(segments) if t_begin <= t_state_s)
        x_ref = mission.state_reference(c["t_ref_s"] + offsets)
        x0 = np.asarray(c["x0"])
        if same and c.get("source") != "solve":
            # The run fell back here (a late or failed solve): so does the replay, so that the
            # plan it warm-starts from stays the same as the run's.
            res = mpc.replay_fallback(x0)
            fallbacks += 1
        else:
            # The disturbance estimate the run's MPC took (offset-free runs log it; nominal else).
            d = np.asarray(c["d"]) if "d" in c else None
            res = mpc.step(x0, x_ref, np.asarray(c["u_prev"]), d)
        logged.append(c["u"])
        new.append(res.u)
    d = np.asarray(new) - np.asarray(logged)
    return {
        "commands": len(logged),
        "logged_fallbacks": fallbacks,
        "same_config": same,
        "max_abs": dict(zip(INPUTS, np.abs(d).max(axis=0).tolist(), strict=True)),
        "rms": dict(zip(INPUTS, np.sqrt(np.mean(d**2, axis=0)).tolist(), strict=True)),
        "new_u": np.asarray(new),
        "logged_u": np.asarray(logged),
    }


def add_arguments(p) -> None:
    p.add_argument("log", help="a run folder or its edge.mcap")
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--resolve", action="store_true", help="re-solve the logged states offline")
    mode.add_argument(
        "--refly", action="store_true", help="fly the recorded mission again (lockstep)"
    )
    p.add_argument("--controller-config", help="another controller TOML to compare with")
    p.add_argument(
        "--out",
        help="folder for the replay's results (default: beside the log): replay_resolve.json, "
        "or for --refly config/ and the new run in run/ (rewritten if it is a run of ours)",
    )


def run(args) -> int:
    from edgempc.runs import ensure_dir
    from edgempc.settings_io import controller_config

    if args.refly:
        from edgempc.refly import refly

        return refly(args)
    log = edge_log(Path(args.log))
    if log.truncated:
        print(f"edgempc replay: {log.truncation_warning('replaying')}", file=sys.stderr)
    cfg = controller_config(args.controller_config) if args.controller_config else None
    out = resolve(log, cfg)
    lines = [
        f"replay --resolve of {log.path}: {out['commands']} commands "
        f"({'its own' if out['same_config'] else 'another'} controller config; "
        f"{out['logged_fallbacks']} logged fallbacks replayed as fallbacks)",
        f"{'input':<12} {'max |diff|':>12} {'rms diff':>12}",
    ]
    for k in INPUTS:
        lines.append(f"{k:<12} {out['max_abs'][k]:>12.3e} {out['rms'][k]:>12.3e}")
    print("\n".join(lines))
    target = Path(args.out) if args.out else log.path.parent
    ensure_dir(target)
    summary = {k: v for k, v in out.items() if k not in ("new_u", "logged_u")}
    (target / "replay_resolve.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"replay: {target / 'replay_resolve.json'}", file=sys.stderr)
    return 0
