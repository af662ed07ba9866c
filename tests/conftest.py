"""Fixtures shared by test modules: ``dask_cluster``, a real Dask scheduler and two workers; the
interval kernel compiled once before the workers start (pytest_configure)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent


class DaskCluster:
    """A Dask scheduler and ``workers`` single-threaded workers, each a separate process group
    on 127.0.0.1 (``dask scheduler`` / ``dask worker --nworkers 1 --nthreads 1``, a nanny each).

    ``address``: the scheduler's address. ``kill_worker(i)``: SIGKILL worker ``i`` (nanny and
    worker process), at once; ``restart_worker(i)``: start a new worker ``i`` and wait for it.
    ``worker_address(i)``: worker ``i``'s address as the scheduler knows it. ``close()``: kill
    everything. Workers find this directory's modules (``PYTHONPATH``), so test-module functions
    can be sent by reference.
    """

    def __init__(self, directory: Path, workers: int = 2, timeout: float = 60.0):
        self.directory, self.timeout = Path(directory), timeout
        self.scheduler_file = self.directory / "scheduler.json"
        self.env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), *filter(None, [os.environ.get("PYTHONPATH")])])}
        self.workers: list[subprocess.Popen | None] = [None] * workers
        self.scheduler = self._spawn("scheduler", ["scheduler", "--host", "127.0.0.1", "--port", "0", "--scheduler-file", str(self.scheduler_file),
                                                   "--no-dashboard", "--dashboard-address", "127.0.0.1:0", "--idle-timeout", "900"])
        try:
            self.address = self._wait_for_address()
            for i in range(workers):
                self._start_worker(i)
            self.wait_for_workers(workers)
        except BaseException:
            self.close()
            raise

    def _spawn(self, log: str, args: list[str]) -> subprocess.Popen:
        with open(self.directory / f"{log}.log", "ab") as out:
            return subprocess.Popen([sys.executable, "-m", "dask", *args], stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    cwd=self.directory, env=self.env, start_new_session=True)

    def _start_worker(self, i: int) -> None:
        self.workers[i] = self._spawn(f"worker{i}", ["worker", "--scheduler-file", str(self.scheduler_file), "--nworkers", "1", "--nthreads", "1",
                                                     "--no-dashboard", "--name", f"w{i}", "--local-directory", str(self.directory / f"w{i}"),
                                                     "--death-timeout", "30"])

    def _log(self, name: str) -> str:
        path = self.directory / f"{name}.log"
        return path.read_text(errors="replace")[-3000:] if path.exists() else ""

    def _wait_for_address(self) -> str:
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            if self.scheduler.poll() is not None:
                raise RuntimeError(f"dask scheduler exited with {self.scheduler.returncode}:\n{self._log('scheduler')}")
            try:
                return json.loads(self.scheduler_file.read_text())["address"]
            except (OSError, ValueError, KeyError):
                time.sleep(0.05)
        raise RuntimeError(f"dask scheduler did not start in {self.timeout} s:\n{self._log('scheduler')}")

    def _workers(self) -> dict[str, dict]:
        from dask.distributed import Client

        with Client(self.address, timeout=self.timeout) as client:
            return client.scheduler_info(n_workers=-1)["workers"]

    def wait_for_workers(self, n: int) -> None:
        """Wait until the scheduler sees exactly ``n`` workers."""
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            for i, p in enumerate(self.workers):
                if p is not None and p.poll() is not None:
                    raise RuntimeError(f"dask worker {i} exited with {p.returncode}:\n{self._log(f'worker{i}')}")
            if len(self._workers()) == n:
                return
            time.sleep(0.1)
        raise RuntimeError(f"the scheduler did not see {n} workers in {self.timeout} s:\n" + "\n".join(self._log(f"worker{i}") for i in range(len(self.workers))))

    def worker_address(self, i: int) -> str:
        for address, info in self._workers().items():
            if str(info.get("name", "")).split("-")[0] == f"w{i}":
                return address
        raise KeyError(f"worker {i} is not connected")

    def kill_worker(self, i: int) -> None:
        """SIGKILL worker ``i``'s process group (its nanny and its worker process)."""
        p = self.workers[i]
        if p is not None:
            _kill_group(p)
            self.workers[i] = None

    def restart_worker(self, i: int) -> None:
        """Start worker ``i`` again (after :meth:`kill_worker`) and wait until every worker is back."""
        if self.workers[i] is None:
            self._start_worker(i)
        self.wait_for_workers(len(self.workers))

    def close(self) -> None:
        for i in range(len(self.workers)):
            self.kill_worker(i)
        _kill_group(self.scheduler)


def _kill_group(p: subprocess.Popen) -> None:
    try:
        os.killpg(p.pid, signal.SIGKILL)  # a new session each: its group id is its pid
    except ProcessLookupError:
        pass
    try:
        p.wait(10)
    except subprocess.TimeoutExpired:  # pragma: no cover - SIGKILL is not ignored
        pass


@pytest.fixture(scope="module")
def dask_cluster(tmp_path_factory):
    """A running Dask scheduler with two single-threaded workers (see :class:`DaskCluster`), for
    the whole test module; skips the module's tests that use it where dask.distributed is missing."""
    pytest.importorskip("dask.distributed")
    cluster = DaskCluster(tmp_path_factory.mktemp("dask"))
    try:
        yield cluster
    finally:
        cluster.close()


def pytest_configure(config):
    """Compile (first run on a machine) or load gebc's interval kernel once in the controlling
    process, before any xdist worker starts: workers then only read numba's cache, never write
    it concurrently."""
    if hasattr(config, "workerinput"):
        return
    from gebc.evaluators import warm_kernel

    warm_kernel(lambda text: print(text, file=sys.stderr))
