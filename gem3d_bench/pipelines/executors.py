"""Executors: run per-shape tasks somewhere and yield their results, in completion order.

The interface is deliberately small so that a cluster backend plugs in beside the
local pool: ``Executor.run(tasks)`` yields one result dict per task, whatever
happened to it. A task whose worker hangs past the timeout, grows past the
memory cap or dies (segfault in a native library) is reported through
``on_lost(task, stage, message, seconds)`` — which records a failure row — and
the worker is replaced; the batch goes on.

* ``LocalProcessExecutor`` — persistent spawned worker processes, one task at a time
  each, with per-task timeout and resident-memory cap (Linux /proc). Workers are
  single-threaded (BLAS/OpenMP/numba = 1 thread): the pool is the parallelism, and
  results do not depend on the number of workers.
* ``InlineExecutor`` — in this process, no timeout (debugging, tiny runs).
* ``RayExecutor`` — one Ray task per shape on an existing cluster (``ray`` optional).
"""
from __future__ import annotations

import collections
import multiprocessing as mp
import os
import time
from abc import ABC, abstractmethod
from multiprocessing.connection import wait as mp_wait
from typing import Callable, Iterable, Iterator

THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "NUMBA_NUM_THREADS": "1", "VECLIB_MAXIMUM_THREADS": "1", "NUMEXPR_NUM_THREADS": "1"}

LostFn = Callable[[dict, str, str, float], dict]


class Executor(ABC):
    @abstractmethod
    def run(self, tasks: Iterable[dict]) -> Iterator[dict]:
        """Yield one result per task (completion order)."""

    def close(self) -> None:
        pass


def available_executors() -> list[str]:
    out = ["local", "inline"]
    try:
        import ray  # noqa: F401

        out.append("ray")
    except ImportError:
        pass
    return out


class InlineExecutor(Executor):
    def __init__(self, init_fn, init_arg, task_fn, on_lost: LostFn):
        self.state = init_fn(init_arg)
        self.task_fn = task_fn
        self.on_lost = on_lost

    def run(self, tasks):
        for t in tasks:
            t0 = time.perf_counter()
            try:
                yield self.task_fn(self.state, t)
            except Exception as e:  # the task function records its own failures; this is a last resort
                yield self.on_lost(t, "worker", f"{type(e).__name__}: {e}", time.perf_counter() - t0)


def _worker_main(conn, init_fn, init_arg, task_fn):
    try:
        state = init_fn(init_arg)
    except BaseException as e:  # noqa: BLE001 - report start-up failures to the parent
        conn.send(("init_error", f"{type(e).__name__}: {e}"))
        return
    conn.send(("ready", None))
    while True:
        try:
            task = conn.recv()
        except EOFError:
            return
        if task is None:
            return
        try:
            res = task_fn(state, task)
        except BaseException as e:  # noqa: BLE001
            res = {"key": task["key"], "lost": f"{type(e).__name__}: {e}"}
        conn.send(("result", res))


def _rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


class _Worker:
    def __init__(self, ctx, init_fn, init_arg, task_fn):
        self.conn, child = ctx.Pipe()
        old = {k: os.environ.get(k) for k in THREAD_ENV}
        os.environ.update(THREAD_ENV)
        try:
            self.proc = ctx.Process(target=_worker_main, args=(child, init_fn, init_arg, task_fn), daemon=True)
            self.proc.start()
        finally:
            for k, v in old.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        child.close()
        self.ready = False
        self.task: dict | None = None
        self.started = 0.0

    def kill(self):
        try:
            self.proc.kill()
        except Exception:
            pass
        self.proc.join(timeout=5)
        self.conn.close()


class LocalProcessExecutor(Executor):
    def __init__(self, init_fn, init_arg, task_fn, on_lost: LostFn, *, workers: int,
                 timeout: float, max_memory_mb: float):
        self.init = (init_fn, init_arg, task_fn)
        self.on_lost = on_lost
        self.n = max(1, workers)
        self.timeout = timeout
        self.max_memory_mb = max_memory_mb
        self.ctx = mp.get_context("spawn")  # fork is unsafe with threaded native libraries
        self.workers: list[_Worker] = []

    def _spawn(self) -> _Worker:
        return _Worker(self.ctx, *self.init)

    def run(self, tasks):
        pending = collections.deque(tasks)
        if not pending:
            return
        self.workers = [self._spawn() for _ in range(min(self.n, len(pending)))]
        init_failures = 0
        while pending or any(w.task is not None for w in self.workers):
            now = time.monotonic()
            for w in self.workers:
                if w.ready and w.task is None and pending:
                    w.task = pending.popleft()
                    w.started = now
                    w.conn.send(w.task)
            waitables = [w.conn for w in self.workers] + [w.proc.sentinel for w in self.workers]
            ready = mp_wait(waitables, timeout=0.5)
            for i, w in enumerate(list(self.workers)):
                lost = None
                if w.conn in ready:
                    try:
                        kind, payload = w.conn.recv()
                    except (EOFError, OSError):
                        kind, payload = "dead", None
                    if kind == "ready":
                        w.ready = True
                        continue
                    if kind == "init_error":
                        init_failures += 1
                        if init_failures >= 3:
                            self.close()
                            raise RuntimeError(f"worker failed to start: {payload}")
                        self.workers[i] = self._spawn()
                        w.kill()
                        continue
                    if kind == "result":
                        task, w.task = w.task, None
                        if "lost" in payload:
                            yield self.on_lost(task, "worker", payload["lost"], time.monotonic() - w.started)
                        else:
                            yield payload
                        continue
                    lost = ("worker", f"worker process died (exit code {w.proc.exitcode})")
                elif w.proc.sentinel in ready or not w.proc.is_alive():
                    w.proc.join(timeout=1)
                    lost = ("worker", f"worker process died (exit code {w.proc.exitcode})")
                elif w.task is not None:
                    elapsed = time.monotonic() - w.started
                    if elapsed > self.timeout:
                        lost = ("timeout", f"exceeded the per-shape timeout of {self.timeout:g} s (worker killed)")
                    elif self.max_memory_mb and _rss_mb(w.proc.pid) > self.max_memory_mb:
                        lost = ("memory", f"worker memory over {self.max_memory_mb:g} MB (worker killed)")
                if lost is not None:
                    task = w.task
                    elapsed = time.monotonic() - w.started
                    w.kill()
                    self.workers[i] = self._spawn()
                    if task is not None:
                        yield self.on_lost(task, lost[0], lost[1], elapsed)
                    elif not w.ready:
                        init_failures += 1
                        if init_failures >= 3:
                            self.close()
                            raise RuntimeError(f"worker failed to start: {lost[1]}")
        self.close()

    def close(self):
        for w in self.workers:
            try:
                if w.proc.is_alive():
                    w.conn.send(None)
            except Exception:
                pass
        for w in self.workers:
            w.proc.join(timeout=2)
            if w.proc.is_alive():
                w.kill()
        self.workers = []


class RayExecutor(Executor):
    """One Ray task per shape; the cluster's own scheduling, ``timeout`` enforced by cancelling."""

    def __init__(self, init_fn, init_arg, task_fn, on_lost: LostFn, *, timeout: float, address: str | None = None):
        import ray

        if not ray.is_initialized():
            ray.init(address=address or os.environ.get("RAY_ADDRESS"), ignore_reinit_error=True)
        self.ray = ray

        @ray.remote(num_cpus=1, max_retries=0)
        def _run(init_arg, task):
            return task_fn(init_fn(init_arg), task)

        self._remote = _run
        self.init_ref = ray.put(init_arg)
        self.timeout = timeout
        self.on_lost = on_lost

    def run(self, tasks):
        ray = self.ray
        refs = {}
        for t in tasks:
            refs[self._remote.remote(self.init_ref, t)] = (t, time.monotonic())
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1, timeout=1.0)
            for ref in done:
                t, t0 = refs.pop(ref)
                try:
                    yield ray.get(ref)
                except Exception as e:  # task crashed on the cluster
                    yield self.on_lost(t, "worker", f"{type(e).__name__}: {e}", time.monotonic() - t0)
            now = time.monotonic()
            for ref, (t, t0) in list(refs.items()):
                if now - t0 > self.timeout:
                    ray.cancel(ref, force=True)
                    refs.pop(ref)
                    yield self.on_lost(t, "timeout", f"exceeded the per-shape timeout of {self.timeout:g} s",
                                       now - t0)
