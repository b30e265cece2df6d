"""Hosts as network namespaces for the closed-loop tests (deploy/netns.py): a fixture that
makes them under a name unique to the test run (parallel workers never collide) and always
deletes them, with every process started in them, also when the test fails; where namespaces
cannot be made it skips, saying exactly why."""

from __future__ import annotations

import os
import signal
import subprocess
import uuid
from pathlib import Path

import pytest

from deploy.netns import NetnsError, Topology, unavailable
from tests.closed_loop_util import PY


class Hosts:
    def __init__(self, topo: Topology, out: Path) -> None:
        self.topo, self.out = topo, out
        self.procs: list[subprocess.Popen] = []

    def addr(self, host: str) -> str:
        return self.topo.addr(host)

    def start(self, host: str, args: list[str], log: str) -> subprocess.Popen:
        """`edgempc ARGS` in `host`, its stderr into out/<log> (stdout too, for tools)."""
        env = os.environ | {"PYTHONPATH": str(Path(__file__).resolve().parents[1])}
        with (self.out / log).open("w") as fh:
            proc = subprocess.Popen(
                self.topo.exec_argv(host, [*PY, *args]), stdout=fh, stderr=subprocess.STDOUT,
                env=env, cwd=self.out, start_new_session=True,
            )  # fmt: skip
        self.procs.append(proc)
        return proc

    def run(
        self, host: str, args: list[str], timeout_s: float = 30.0
    ) -> subprocess.CompletedProcess:
        env = os.environ | {"PYTHONPATH": str(Path(__file__).resolve().parents[1])}
        argv = self.topo.exec_argv(host, [*PY, *args])
        return subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s, env=env)

    def stop(
        self, proc: subprocess.Popen, sig: int = signal.SIGINT, timeout_s: float = 15.0
    ) -> int:
        if proc.poll() is None:
            proc.send_signal(sig)
        try:
            return proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.wait(5)

    def close(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)
        self.topo.down()


@pytest.fixture
def netns_hosts(tmp_path):
    """hosts(*names) -> Hosts: the first name holds the LAN's bridge (the router's host)."""
    why = unavailable()
    if why:
        pytest.skip(f"hosts as network namespaces: {why}")
    made: list[Hosts] = []

    def make(*names: str) -> Hosts:
        prefix = f"em{uuid.uuid4().hex[:6]}"
        try:
            topo = Topology(prefix, names).up()
        except NetnsError as exc:
            pytest.skip(f"hosts as network namespaces: {exc}")
        hosts = Hosts(topo, tmp_path)
        made.append(hosts)
        return hosts

    yield make
    for hosts in made:
        hosts.close()
