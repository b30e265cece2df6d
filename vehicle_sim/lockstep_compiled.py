"""The lockstep vehicle's period in one compiled call (vehicle_sim/period.py), the onboard
decisions still taken step by step by the same code as always: the part of
`vehicle_sim.lockstep.LockstepVehicle` that plans a period ahead and takes it as planned.
"""

from __future__ import annotations

import numpy as np

from failsafe.commands import unit_quaternion
from failsafe.hold_controller import HOVER_EST_EVERY
from failsafe.monitor import Mode, edge_steady
from mavlink_bridge.messages import SetAttitudeTarget
from vehicle_sim import dynamics


class CompiledPeriods:
    """Mixed into LockstepVehicle: uses its core, integrator, pending commands, history and
    winds drawn ahead."""

    def _advance_compiled(self) -> int:
        """The period's physics in one compiled call (vehicle_sim/period.py), the onboard
        decisions still taken step by step by the same code as always.

        The period is integrated ahead with the commands the edge is expected to fly: the one
        in force and those in flight, each from the step it arrives on if the vehicle will
        accept it. Then each step decides as the core's `step` does, on the precomputed state;
        while the command it decides equals the planned one the precomputed step stands. At
        the first step where it does not (a failsafe switch, a refused command, a ground
        station) that step and the rest of the period go through `dynamics.step` instead. Also
        when a step would touch the ground: the compiled model has no contact rules.

        A step on which nothing can change its mind is not decided at all: no command arrives,
        the failsafe stays as it is (`failsafe.monitor.edge_steady`), the vehicle is inside the
        fence, no hand-back blend or onboard mode runs. Returns the steps done.
        """
        core = self.core
        if not core.armed or core.landed or core.fs.mode is not Mode.EDGE:
            return 0  # onboard control depends on the state: the plan would not hold
        ig = self.integrator
        plan = self._planned_commands()
        k0 = core.step_index
        n = self.steps_per_period
        dt = core.dt_s
        j0 = 0
        p = core.p
        for j in range(1, n + 1):  # one row per run of steps flying the same command
            if j == n or plan[j] is not plan[j0]:
                qc, thrust = dynamics.unpack_cmd(plan[j0], p.attitude_gain)
                ig.cmds[j0:j] = (*qc, thrust)
                j0 = j
        wind_model = core.wind
        if wind_model.calm:  # nothing drawn: the mean for every step
            self._winds_ahead.extend([wind_model.wind_ned] * n)
            ig.winds[:] = wind_model.wind_ned
        else:
            for j in range(n):
                wind = wind_model.step(dt)
                self._winds_ahead.append(wind)
                ig.winds[j] = wind
        if p.hover_thrust_drift_per_s != 0.0:  # battery sag: each step's own thrust per command
            ig.consts[:] = [dynamics.consts(p, (k0 + j) * dt) for j in range(n)]
        ig.x0[:] = core.state
        states = ig.run().copy()
        if not np.isfinite(states).all() or (states[:, dynamics.PZ] >= 0.0).any():
            return 0
        # Well inside the fence before each step (the state it starts from); on its edge
        # (within 1 um, where numpy's and math's hypot may round apart) the step is decided.
        before = np.vstack([core.state[None, :], states[:-1]])
        inside = core.fs_cfg.geofence.well_inside(before[:, dynamics.POS] - core.home_ned).tolist()
        # Only a decided step can change these (what arrives is handled in _apply_due).
        quiet = core.quiet()
        emits = core.emits_due(k0 + 1, n)
        j = 0
        while j < n:
            t = (k0 + j) * dt
            skip = (
                quiet
                and inside[j]
                and not arrives_by(self._pending, t)
                and edge_steady(core.fs, t, core.invalid_streak, core.fs_cfg)
            )
            if skip:
                # Nothing changes on a skipped step, so neither do the tests above: the run of
                # skipped steps ends where one of them first fails (edge_steady only ever
                # turns False as t grows), and is taken in one go.
                end = j + 1
                while end < n and inside[end]:
                    t = (k0 + end) * dt
                    if arrives_by(self._pending, t) or not edge_steady(
                        core.fs, t, core.invalid_streak, core.fs_cfg
                    ):
                        break
                    end += 1
                self._take_precomputed(states, emits, j, end)
                j = end
                continue
            self._apply_due(t)
            applied = core.decide()
            self._send(core.take_output())
            if applied != plan[j]:
                core.integrate(self._next_wind())
                core.end_step()
                self._send(core.emit(core.step_index))
                self._history.append((core.t_sim_s, core.state.copy()))
                return j + 1
            quiet = core.quiet()
            self._take_precomputed(states, emits, j, j + 1)
            j += 1
        return n

    def _take_precomputed(self, states: np.ndarray, emits: list[bool], a: int, b: int) -> None:
        """Steps a .. b - 1 of the period stand as the compiled call integrated them: the
        state, the clock and the counters move on, and the core emits on the steps it is due."""
        core = self.core
        k0 = core.step_index - a
        winds, history, dt = self._winds_ahead, self._history, core.dt_s
        for j in range(a, b):
            winds.popleft()
            k = k0 + j + 1
            if k % HOVER_EST_EVERY == 0:  # as end_step samples it (in the air: not landed)
                core.sample_hover(k, states[j], False)
            if emits[j]:  # what emit reads, as it was after this step
                core.stand(states[j], k)
                self._send(core.emit(k))
            history.append((k * dt, states[j]))
        core.stand(states[b - 1], k0 + b)

    def _planned_commands(self) -> list[tuple[tuple[float, ...], float]]:
        """The command the edge is expected to fly on each step of the coming period."""
        core = self.core
        cmd = (core.cmd_q, core.cmd_thrust)
        due = sorted(self._pending)
        plan = []
        for j in range(self.steps_per_period):
            t = (core.step_index + j) * core.dt_s
            while arrives_by(due, t):
                t_effect, _, inbound = due.pop(0)
                msg = inbound.msg
                if not isinstance(msg, SetAttitudeTarget):
                    continue  # a plan rides with its command: nothing to fly in EDGE
                reason, _, vehicle_clock = core.judge_attitude_target(msg, inbound, t_effect)
                if reason is None and core.flies_setpoints(vehicle_clock):
                    cmd = (unit_quaternion(msg.q_ned), float(msg.thrust_norm))
            plan.append(cmd)
        return plan


def arrives_by(pending: list, t: float) -> bool:
    """Whether the first of the (t_effect, ...) entries, sorted or a heap, takes effect at or
    before step time t (1e-9 s absorbs the rounding of sums of periods and delays)."""
    return bool(pending) and pending[0][0] <= t + 1e-9
