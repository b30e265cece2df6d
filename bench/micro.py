"""The small costs the lockstep design rests on, each against its alternative in the same run.

    python -m bench.micro [--repeats 2000]

  hand-over   a UDP round trip between two processes that each work 0.5 ms between messages,
              waiting blocked (select) vs spinning (`MavEndpoint.poll(spin_s=...)`);
              overhead = round trip - the work
  crc         pymavlink's MAVLink CRC of a 60-byte frame: fastcrc vs its Python loop
  log json    encoding a plan-sized log message: orjson vs the json module (+ tolist)
  period      the truth model over a 20 Hz period (20 steps): CasADi through a FunctionBuffer
              vs a plain CasADi call vs dynamics.step in Python
  chunk       an MCAP add_message that closes a chunk (truth-log messages): 64 vs 256 kB
  chunk close the same 64 kB chunk's close: runlog.mcap_lean's (one zstd context for the file)
              vs the mcap writer's (zstandard.compress, a context per chunk); the same bytes
  log message an MCAP add_message (truth-log messages, 64 kB chunks, their closes included):
              runlog.mcap_lean's path vs the mcap writer's (the same file, byte for byte)
  propagate   the estimator's prediction over a 50 ms interval (10 RK4 steps) with its
              covariance: `Propagator.advance` through its buffers vs plain calls of the same
              compiled blocks (both compiled to C, edge_controller/compiled.py)
  ekf update  the estimator's covariance update of one measurement (prior, gain, Joseph
              posterior; 8 states): edge_controller.kalman's compiled function vs the same
              equations written out in numpy (what it replaced)
  mpc qp      the RTI's QP at N = 20 with its bounds and step (what `Mpc.step` solves once
              prepared): through FunctionBuffers bound to numpy arrays vs `Function.__call__`
              with numpy bounds (numpy -> DM -> dict -> numpy on every call)
  mpc feedback the RTI's feedback phase at N = 40, prepared, no input bound active: the Riccati
              law (edge_controller/riccati.py) evaluated at x0 vs HPIPM solving the QP
  mpc prepare what each way costs before the state comes: linearisation + law vs the
              linearisation alone (the ratio below 1: the law moves work off the path)

  step        one vehicle's whole edge step at N = 20, 50 Hz (bench/step_cost.py: fuse,
              predict, solve, records, commit, the next step's preparation), in a closed loop
              from take-off into the circle: the control path's functions compiled
              (edge_controller/compiled.py) vs CasADi's virtual machine, two loops stepped
              in turn (their numbers are the same bit for bit)

  fleet step  one physics tick of 25 vehicles (vehicle_sim.batch_step, what a process flying
              a fleet does): the compiled step mapped over the 25 vs 25 dynamics.step calls
  fleet lin   the RTI's linearisation of 25 vehicles at N = 20: 25 calls through each one's
              buffers (chosen) vs one call of the function mapped over the 25 (`Function.map`),
              both compiled
  fleet back  the same for the feedback law's backward pass (the largest compiled call)

Medians (p99 beside), microseconds, and the ratio alternative / chosen. The propagate and
mpc qp rows call the two in turn, so that the machine's changes of speed fall on both.
"""

from __future__ import annotations

import argparse
import io
import json
import multiprocessing
import os
import socket
import sys
import time
from collections.abc import Callable

import numpy as np
import orjson
import scipy.linalg
from mcap.writer import CompressionType, Writer
from pymavlink.generator import mavcrc

from bench.step_cost import StepLoop
from edge_controller.compiled import CACHE_ENV, compiled
from edge_controller.kalman import FullStateUpdate
from edge_controller.missions import Mission, load_mission
from edge_controller.model import ModelParams
from edge_controller.mpc_problem import MpcSettings
from edge_controller.propagation import BLOCKS, Propagator
from edge_controller.rti_functions import rti_functions
from edge_controller.rti_hpipm import RtiHpipm
from mavlink_bridge.endpoint import MavEndpoint
from mavlink_bridge.link import open_link
from mavlink_bridge.messages import Heartbeat
from runlog.mcap_lean import LeanWriter
from vehicle_sim import dynamics
from vehicle_sim.batch_step import BatchStep
from vehicle_sim.params import VehicleParams
from vehicle_sim.period import PeriodIntegrator

WORK_S = 0.0005


def _busy(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def _times_us(fn: Callable[[], object], n: int) -> np.ndarray:
    out = np.empty(n)
    for i in range(n):
        t = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t
    return out[n // 10 :] * 1e6


def _paired_times_us(
    fa: Callable[[], object], fb: Callable[[], object], n: int
) -> tuple[np.ndarray, np.ndarray]:
    """Times of fa and fb called in turn: a change in the machine's speed falls on both."""
    a, b = np.empty(n), np.empty(n)
    for i in range(n):
        t = time.perf_counter()
        fa()
        a[i] = time.perf_counter() - t
        t = time.perf_counter()
        fb()
        b[i] = time.perf_counter() - t
    return a[n // 10 :] * 1e6, b[n // 10 :] * 1e6


def _peer(port: int, spin_s: float, rounds: int) -> None:
    ep = MavEndpoint(open_link(f"udpout:127.0.0.1:{port}"), 1, 1)
    ep.send(Heartbeat())
    for _ in range(rounds):
        while not ep.poll(1.0, spin_s=spin_s):
            pass
        _busy(WORK_S)
        ep.send(Heartbeat())


def handover_us(spin_s: float, rounds: int) -> np.ndarray:
    """Round-trip overhead beyond the two sides' work, per hand-over pair."""
    link = open_link("udpin:127.0.0.1:0")
    ep = MavEndpoint(link, 255, 190)
    peer = multiprocessing.Process(target=_peer, args=(link.local_port, spin_s, rounds))
    peer.start()
    while not ep.poll(1.0):
        pass
    out = np.empty(rounds)
    for i in range(rounds):
        t = time.perf_counter()
        ep.send(Heartbeat())
        while not ep.poll(1.0, spin_s=spin_s):
            pass
        out[i] = time.perf_counter() - t - WORK_S
        _busy(WORK_S)
    peer.join(5.0)
    ep.close()
    return out[rounds // 10 :] * 1e6


def propagate_rows(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(buffered, plain) times of ten covariance steps from hover, as the estimator runs them."""
    model = ModelParams()
    prop = Propagator(model, 0.5, 0.05)
    # Both compiled, as the estimator's are: the row is the buffers' gain alone.
    fns = compiled(*(prop._bind_function(size, True) for size in BLOCKS))
    blocks = dict(zip(BLOCKS, fns, strict=True))
    x0, u, h = np.zeros(8), model.hover_input(), 0.005

    def buffered():
        prop.x[:], prop.u[:], prop.h[0] = x0, u, h
        prop.phi[:], prop.qd[:] = np.eye(8), 0.0
        prop.advance(10, True)
        return prop.x.copy()

    def plain():
        x, phi, qd = x0, np.eye(8), np.zeros((8, 8))
        for size in (8, 2):  # 10 = 8 + 2, as advance splits it
            x, phi, qd = blocks[size](x, u, h, phi, qd)
        return np.asarray(x).ravel()

    assert np.allclose(buffered(), plain(), rtol=0.0, atol=1e-12)
    return _paired_times_us(buffered, plain, n // 2)


def _numpy_update(p0, phi, qd, r):
    """The update as numpy calls (filterpy's equations, as the estimator had them)."""
    p = np.dot(phi, p0).dot(phi.T) + qd
    nx, nz = p.shape[0], r.shape[0]
    pht = np.ascontiguousarray(p[:, :nz])
    k = pht.dot(scipy.linalg.inv(pht[:nz] + r, check_finite=False))
    i_kh = np.eye(nx)
    i_kh[:, :nz] -= k
    return k, np.dot(i_kh, p).dot(i_kh.T) + np.dot(k, r).dot(k.T)


def ekf_update_rows(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(compiled, numpy) times of one measurement's covariance update."""
    rng = np.random.default_rng(0)
    a = rng.normal(size=(8, 8))
    p0 = a @ a.T * 1e-3 + np.eye(8) * 1e-4
    phi, qd = np.eye(8) + 0.02 * rng.normal(size=(8, 8)), np.diag(rng.uniform(1e-6, 1e-3, 8))
    r = np.diag(rng.uniform(1e-4, 1e-2, 8))
    update = FullStateUpdate(8, r)
    for ours, theirs in zip(update(p0, phi, qd), _numpy_update(p0, phi, qd, r), strict=True):
        assert np.allclose(ours, theirs, rtol=0.0, atol=1e-12)
    return _paired_times_us(lambda: update(p0, phi, qd), lambda: _numpy_update(p0, phi, qd, r), n)


def qp_rows(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(buffered, plain) times of the RTI's QP on one circle point: bounds, solve, step."""
    rti = RtiHpipm(ModelParams(), MpcSettings(horizon=20))
    circle = Mission(load_mission("circle"), np.zeros(3))
    x_ref = circle.state_reference(20.0 + 0.05 * np.arange(1, 21))
    x0, u_prev = x_ref[0], ModelParams().hover_input()
    w = rti.pack(np.tile(x0, (21, 1)), np.tile(u_prev, (20, 1)), u_prev)
    rti.prepare(u_prev, x_ref, np.tile(x0, (21, 1)), np.tile(u_prev, (20, 1)))
    bounds = (rti._data["lbx"], rti._data["ubx"])

    def buffered():
        rti.bounds(w, x0, u_prev, out=bounds)
        rti._run_qp()
        return w + rti._dw

    h, g, a, b = rti.qp_data(w, x_ref.T)

    def plain():
        lbx, ubx = rti.bounds(w, x0, u_prev)
        sol = rti.qp(h=h, g=g, a=a, lba=b, uba=b, lbx=lbx, ubx=ubx)
        rti.qp.stats()
        return w + np.asarray(sol["x"]).ravel()

    assert np.array_equal(buffered(), plain())
    return _paired_times_us(buffered, plain, n // 2)


def feedback_rows(n: int, horizon: int = 40) -> list[tuple]:
    """The RTI's feedback phase at N = 40 on a circle point 5 cm off (no bound active), once
    prepared: the Riccati law evaluated at x0 vs HPIPM solving the QP; and what each costs
    to prepare (linearisation + law vs linearisation alone)."""
    n_h = horizon
    circle = Mission(load_mission("circle"), np.zeros(3))
    x_ref = circle.state_reference(20.0 + 0.05 * np.arange(1, n_h + 1))
    u_prev = ModelParams().hover_input()
    x0 = x_ref[0] + np.r_[0.05, -0.03, 0.02, 0, 0, 0, 0, 0]
    law, qp = (RtiHpipm(ModelParams(), MpcSettings(horizon=n_h)) for _ in range(2))
    qp.riccati = False
    guess = law.solve(x0, x_ref, u_prev, np.tile(x0, (n_h + 1, 1)), np.tile(u_prev, (n_h, 1)))
    xg, ug = guess.x_plan, guess.u_plan

    def feedback(rti: RtiHpipm) -> Callable[[], float]:
        def run() -> float:
            rti.prepare(u_prev, x_ref, xg, ug)
            t = time.perf_counter()
            rti.solve(x0, x_ref, u_prev, xg, ug)
            return time.perf_counter() - t

        return run

    fa, fb = feedback(law), feedback(qp)
    a, b = np.empty(n), np.empty(n)
    for i in range(n):  # in turn: a change in the machine's speed falls on both
        a[i], b[i] = fa(), fb()
    assert law.riccati_used >= n and qp.riccati_used == 0
    prep_law, prep_qp = _paired_times_us(
        lambda: law.prepare(u_prev, x_ref, xg, ug), lambda: qp.prepare(u_prev, x_ref, xg, ug), n
    )
    return [
        ("mpc feedback", "law", a[n // 10 :] * 1e6, "hpipm", b[n // 10 :] * 1e6),
        ("mpc prepare", "lin+law", prep_law, "lin", prep_qp),
    ]


def fleet_rows(n: int, k: int = 25) -> list[tuple]:
    """A fleet's physics tick and its edge's linearisations, batched against one by one."""
    params = VehicleParams()
    batch = BatchStep([params] * k)
    state = dynamics.hover_state(params)
    state[dynamics.PZ] = -1.0
    qc, thr = dynamics.unpack_cmd(((0.99, 0.05, -0.08, 0.02), 0.6))
    batch.x[:] = state
    batch.cmds[:] = (*qc, thr)

    def python_tick():
        for _ in range(k):
            dynamics.step(state, (qc, thr), params, params.dt_s)

    step_map, step_python = _paired_times_us(batch.run, python_tick, n)
    rtis = [RtiHpipm(ModelParams(), MpcSettings(horizon=20)) for _ in range(k)]
    fns = rti_functions(ModelParams(), MpcSettings(horizon=20), False)
    rows = [("fleet step", "map", step_map, "python", step_python)]
    for what, fn, each in (
        ("fleet lin", fns.qp_data, "_lin_eval"),
        ("fleet back", fns.backward, "_back_eval"),
    ):
        (mapped,) = compiled(fn.map(k))
        buf, evaluate = mapped.buffer()
        ins = [np.random.default_rng(i).normal(size=(k, mapped.nnz_in(i)) ) * 1e-2
               for i in range(mapped.n_in())]  # fmt: skip
        outs = [np.zeros((k, mapped.nnz_out(i))) for i in range(mapped.n_out())]
        for i, arr in enumerate(ins):
            buf.set_arg(i, memoryview(arr))
        for i, arr in enumerate(outs):
            buf.set_res(i, memoryview(arr))

        def separate(each=each):
            for r in rtis:
                getattr(r, each)()

        sep, mapped_us = _paired_times_us(separate, evaluate, n)
        rows.append((what, "separate", sep, "map", mapped_us))
    return rows


def step_rows(n: int) -> list[tuple]:
    """A whole control step of one vehicle at N = 20: compiled vs the virtual machine, the
    two closed loops stepped in turn."""
    prior = os.environ.get(CACHE_ENV)
    os.environ[CACHE_ENV] = "off"
    try:
        vm = StepLoop(20, 50.0)
    finally:
        os.environ.pop(CACHE_ENV)
        if prior is not None:
            os.environ[CACHE_ENV] = prior
    fast = StepLoop(20, 50.0)
    a, b = np.empty(n), np.empty(n)
    for i in range(n):
        a[i], b[i] = fast.step()[-1], vm.step()[-1]
        assert np.array_equal(fast.x, vm.x)  # the same flight
    return [("step N=20", "compiled", a[50:] * 1e6, "vm", b[50:] * 1e6)]


def stranger_rows(n: int) -> tuple[np.ndarray, np.ndarray]:
    """A stranger's 20-byte datagram at a udpin link locked on to its peer: read and dropped
    undecoded (what the link does), against read and given to the codec (what it did before
    the lock). Each sample sends one datagram and reads it back."""
    from mavlink_bridge.codec import MavCodec
    from mavlink_bridge.link import open_link

    link = open_link("udpin:127.0.0.1:0", peer=("127.0.0.1", 9))
    codec = MavCodec(255, 191)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    to = ("127.0.0.1", link.local_port)
    junk = bytes(range(20))
    sock = link.sock

    def dropped():
        tx.sendto(junk, to)
        while link.peer_lock.foreign == dropped.count:
            link.recv(0.0)
        dropped.count += 1

    dropped.count = 0

    def decoded():
        tx.sendto(junk, to)
        while True:
            try:
                data = sock.recv(65535)
                break
            except BlockingIOError:
                continue
        codec.decode_datagram(data, 0)

    out = _paired_times_us(dropped, decoded, n)
    tx.close()
    link.close()
    return out


def codec_rows(n: int) -> list[tuple]:
    """The state's datagram (LOCAL_POSITION_NED and ATTITUDE) parsed, and the command packed,
    by struct (mavlink_bridge/codec_fast.py) against pymavlink's codec, the same bytes."""
    from mavlink_bridge.codec import MavCodec
    from mavlink_bridge.messages import Attitude, LocalPositionNed, SetAttitudeTarget

    vehicle = MavCodec(1, 1)
    state = [LocalPositionNed(1234, (1.0, 2.0, -3.0), (0.1, 0.2, 0.3)),
             Attitude(1234, 0.1, -0.2, 0.3, (0.01, 0.02, 0.03))]  # fmt: skip
    datagram = b"".join(vehicle.encode(m) for m in state)
    fast, slow = MavCodec(255, 191), MavCodec(255, 191, fast=False)
    command = SetAttitudeTarget(1234, (1.0, 0.0, 0.0, 0.0), 0.5)
    return [
        ("codec state in", "struct", _times_us(lambda: fast.decode_datagram(datagram, 0), n),
         "pymavlink", _times_us(lambda: slow.decode_datagram(datagram, 0), n)),
        ("codec command out", "struct", _times_us(lambda: fast.encode(command), n),
         "pymavlink", _times_us(lambda: slow.encode(command), n)),
    ]  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.micro", description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=2000)
    n = ap.parse_args(argv).repeats
    rows: list[tuple[str, str, np.ndarray, str, np.ndarray]] = []

    print("hand-over ...", file=sys.stderr, flush=True)
    rounds = max(200, n // 4)
    rows.append(("hand-over", "spin", handover_us(0.02, rounds), "block", handover_us(0, rounds)))

    frame = bytes(range(60))
    rows.append(
        ("crc", "fastcrc", _times_us(lambda: mavcrc.x25crc(frame), n),
         "python", _times_us(lambda: mavcrc.x25crc_slow(frame), n))
    )  # fmt: skip

    plan = {"time_boot_ms": 1234, "x_plan": np.random.rand(21, 8), "u_plan": np.random.rand(20, 3),
            "x_ref": np.random.rand(20, 8), "dt_pred_s": 0.05}  # fmt: skip

    def tolist(o):
        return o.tolist()

    rows.append(
        ("log json", "orjson",
         _times_us(lambda: orjson.dumps(plan, option=orjson.OPT_SERIALIZE_NUMPY), n),
         "json", _times_us(lambda: json.dumps(plan, default=tolist).encode(), n))
    )  # fmt: skip

    params = VehicleParams()
    ig = PeriodIntegrator(params, 20)
    ig.x0[:] = dynamics.hover_state(params)
    qc, thr = dynamics.unpack_cmd(((0.99, 0.05, -0.08, 0.02), 0.6))
    ig.cmds[:] = (*qc, thr)
    plain = ig._fn
    args = (ig.x0, ig.cmds.T, ig.winds.T, ig.consts.T)

    def python_period():
        s = ig.x0
        for _ in range(20):
            s, _ = dynamics.step(s, (qc, thr), params, params.dt_s)

    buffered = _times_us(ig.run, n)
    rows.append(("period", "buffer", buffered, "call", _times_us(lambda: plain(*args), n)))
    rows.append(("period", "buffer", buffered, "python", _times_us(python_period, n // 4)))

    truth = orjson.dumps(
        {"t_vehicle_s": 1.25, "pos_ned_m": [0.1, 0.2, -1.0], "vel_ned_mps": [0.3, 0.1, 0.0],
         "q_ned": [0.99, 0.01, 0.02, 0.1], "rpy_ned_rad": [0.1, 0.2, 0.3], "thrust_norm": 0.5,
         "omega_frd_radps": [0.0, 0.0, 0.0], "thrust_cmd_norm": 0.5, "landed": False}
    )  # fmt: skip

    def chunk_close_us(chunk: int, cls=Writer) -> np.ndarray:
        """The slowest add_message calls, one per chunk closed (truth-log-sized messages)."""
        w = cls(io.BytesIO(), chunk_size=chunk, compression=CompressionType.ZSTD)
        w.start()
        ch = w.register_channel("/t", "json", w.register_schema("s", "jsonschema", b"{}"))
        t = _times_us(lambda: w.add_message(ch, 0, truth, 0, 0), 40_000)
        closes = max(1, len(truth) * t.size // chunk)
        return np.sort(t)[-closes:]

    rows.append(("chunk", "64 kB", chunk_close_us(64 * 1024), "256 kB", chunk_close_us(256 * 1024)))
    lean_close, mcap_close = chunk_close_us(64 * 1024, LeanWriter), chunk_close_us(64 * 1024)
    rows.append(("chunk close", "lean", lean_close, "mcap", mcap_close))

    def message_us(cls) -> np.ndarray:
        """add_message of truth-log messages into 64 kB chunks (their closes included)."""
        w = cls(io.BytesIO(), chunk_size=64 * 1024, compression=CompressionType.ZSTD)
        w.start()
        ch = w.register_channel("/t", "json", w.register_schema("s", "jsonschema", b"{}"))
        return _times_us(lambda: w.add_message(ch, 0, truth, 0, 0), 20_000)

    rows.append(("log message", "lean", message_us(LeanWriter), "mcap", message_us(Writer)))
    prop_buffered, prop_plain = propagate_rows(n)
    rows.append(("propagate", "buffer", prop_buffered, "call", prop_plain))
    upd_compiled, upd_numpy = ekf_update_rows(n)
    rows.append(("ekf update", "compiled", upd_compiled, "numpy", upd_numpy))
    qp_buffered, qp_plain = qp_rows(n)
    rows.append(("mpc qp", "buffer", qp_buffered, "call", qp_plain))
    rows.extend(feedback_rows(n // 4))
    rows.extend(step_rows(max(300, n // 2)))
    rows.extend(fleet_rows(n // 4))
    rows += codec_rows(n)
    drop, decode = stranger_rows(n)
    rows.append(("stranger", "dropped", drop, "decoded", decode))

    print(f"{'what':<12} {'chosen':>8} {'p50 us':>9} {'p99 us':>9}   {'other':>8} {'p50 us':>9} "
          f"{'p99 us':>9} {'ratio':>7}")  # fmt: skip
    for what, a_name, a, b_name, b in rows:
        ratio = np.median(b) / np.median(a)
        print(
            f"{what:<12} {a_name:>8} {np.median(a):>9.1f} {np.percentile(a, 99):>9.1f}   "
            f"{b_name:>8} {np.median(b):>9.1f} {np.percentile(b, 99):>9.1f} {ratio:>6.1f}x"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
