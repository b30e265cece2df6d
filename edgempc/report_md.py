"""report.md of a run: its summary (edgempc/report.py) as tables and text, and its figures."""

from __future__ import annotations

from typing import Any

from edgempc import latency, report_parts
from edgempc.hover_report import hover_thrust_lines


def lines(
    run_name: str, summary: dict[str, Any], figures: list[str], failed: dict[str, str]
) -> list[str]:
    """The lines of report.md (an edge-only summary says what needs the vehicle's log)."""
    t, s = summary["tracking"], summary["solve_ms"]
    lines = [
        f"# Run {run_name}",
        "",
        f"Mission **{summary['mission']}**, N = {summary['horizon']} "
        f"(looks {summary['horizon_time_s']:.2f} s ahead), {summary['rate_hz']:g} Hz, "
        f"{summary['schedule']} schedule ({summary['fallback_steps']} fallback steps), "
        f"solver {summary['solver']}; completed: **{summary['completed']}** ({summary['reason']}).",
        "",
        "| tracking (trajectory phase) | value |",
        "|---|---|",
        f"| flown | {summary['duration_s']:.1f} s |",
        f"| RMS error | {t['rms_m']:.3f} m |",
        f"| max error | {t['max_m']:.3f} m |",
        f"| RMS x / y / z | {' / '.join(f'{v:.3f}' for v in t['rms_xyz_m'])} m |"
        if isinstance(t["rms_xyz_m"], list)
        else "| RMS x / y / z | n/a |",
        "",
        "| solve time | ms |",
        "|---|---|",
        f"| median | {s['p50']:.2f} |",
        f"| p99 | {s['p99']:.2f} |",
        f"| max | {s['max']:.2f} |",
        f"| deadline misses / failures | {s['misses']} / {s['failures']} |",
        "",
    ]
    if "latency_ms" in summary:
        c = summary["clock"]
        ident = summary.get("latency_identity_max_error_ms")
        within = "" if ident is None else f"; L_total = d1 + d2 + d_down within {ident:.3f} ms"
        lines += [
            f"Latency (ms; clock offset from {c['source']}, TIMESYNC RTT median "
            f"{c['rtt_ms_median']:.3f} ms{within}):",
            "",
        ]
        if c.get("timesync_offset_ms") is not None and c.get("timesync_error_ms") is not None:
            lines += [
                f"Clock offset (vehicle - edge): {c['offset_ms']:.3f} ms from {c['source']}; "
                f"TIMESYNC's estimate {c['timesync_offset_ms']:.3f} ms "
                f"(off by {c['timesync_error_ms']:+.3f} ms).",
                "",
            ]
        if c.get("disciplined_offset_ms") is not None:
            err = c.get("disciplined_error_ms")
            lines += [
                f"One-way estimate (SYSTEM_TIME through the wall clocks): "
                f"{c['disciplined_offset_ms']:.3f} ms"
                + ("" if err is None else f" (off by {err:+.3f} ms)")
                + f"; the edge flew with {c.get('estimate_source', 'timesync')}.",
                "",
            ]
        lines += latency.markdown_table(summary["latency_ms"]) + [""]
        parts = summary.get("d1_parts_ms")
        if parts and parts["vehicle"]["n"]:
            lines += [
                f"d1 = the vehicle's lateness in sending (median {parts['vehicle']['median']:.3f},"
                f" max {parts['vehicle']['max']:.3f} ms) + the trip (median "
                f"{parts['transit']['median']:.3f}, max {parts['transit']['max']:.3f} ms).",
                "",
            ]
    lines += report_parts.markdown(summary)
    lines += hover_thrust_lines(summary.get("hover_thrust"))
    lines += report_parts.markdown(summary)
    fs = summary.get("failsafe", {"transitions": []})
    if fs["transitions"]:
        rode = fs.get("ride_through_s", 0.0)
        lines += [
            f"Failsafe transitions (RIDE_THROUGH for {rode:.2f} s, HOLD for "
            f"{fs['hold_s']:.2f} s in all):",
            "",
        ]
        lines += [
            f"- {t['t_s']:.3f} s {t['from']} -> {t['to']}: {t['cause']}" for t in fs["transitions"]
        ]
        lines += [""]
    if summary.get("refused"):
        refused = ", ".join(f"{k} {v}" for k, v in sorted(summary["refused"].items()))
        lines += [f"Refused by the vehicle: {refused}", ""]
    lines += [f"![{f}]({f})" for f in figures]
    if failed:
        lines += [
            "",
            f"Not written: {', '.join(failed)} ({'; '.join(sorted(set(failed.values())))}).",
        ]
    if "needs_vehicle_log" in summary:
        e = summary["tracking_estimated"]
        lines[7:7] = [  # after "flown": what the estimate says, the truth being unknown
            f"| RMS error of the edge's estimate | {e['rms_m']:.3f} m |",
            f"| max error of the edge's estimate | {e['max_m']:.3f} m |",
        ]
        lines += ["", "Without the vehicle's log (vehicle.mcap) this report cannot show:", ""]
        lines += [f"- {what}" for what in summary["needs_vehicle_log"]]
    return lines
