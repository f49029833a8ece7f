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
* ``RayExecutor`` — persistent Ray actors (one CPU each) on a cluster, with the same per-task
  timeout (clock started when the shape starts on a worker, not when it is queued), memory cap
  and dead-worker handling; workers return rows as Arrow IPC bytes (:mod:`.ray_backend`).
"""
from __future__ import annotations

import collections
import dataclasses
import multiprocessing as mp
import os
import signal
import time
from abc import ABC, abstractmethod
from multiprocessing.connection import wait as mp_wait
from typing import Callable, Iterable, Iterator

from .failures import describe_os_error

THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "NUMBA_NUM_THREADS": "1", "VECLIB_MAXIMUM_THREADS": "1", "NUMEXPR_NUM_THREADS": "1"}

LostFn = Callable[[dict, str, str, float], dict]


class Executor(ABC):
    @abstractmethod
    def run(self, tasks: Iterable[dict]) -> Iterator[dict]:
        """Yield one result per task (completion order)."""

    def close(self) -> None:
        pass

    def abort(self) -> None:
        """Stop now (Ctrl-C, a machine error): kill the workers without waiting for their tasks."""
        self.close()


def available_executors() -> list[str]:
    """Executor names usable in this environment (``ray`` only where the package is installed)."""
    import importlib.util

    out = ["local", "inline"]
    if importlib.util.find_spec("ray") is not None:  # find_spec: no slow import of ray just to check
        out.append("ray")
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
                res = self.task_fn(self.state, t)
            except OSError as e:  # the machine's, as in a worker process
                res = {"key": t["key"], "machine_error": describe_os_error(e, "processing a shape"),
                       "errno": e.errno}
            except Exception as e:  # the task function records its own failures; this is a last resort
                res = self.on_lost(t, "worker", f"{type(e).__name__}: {e}", time.perf_counter() - t0)
            yield res


def _worker_main(conn, init_fn, init_arg, task_fn):
    # Ctrl-C reaches the whole process group: the parent alone decides (it kills the workers and leaves a
    # resumable state); a worker that died of it would look like a crashed shape
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # blocked by the parent while spawning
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
        except OSError as e:  # an I/O error of the worker is the machine's, never the shape's
            res = {"key": task["key"], "machine_error": describe_os_error(e, "in a worker"), "errno": e.errno}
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
        # SIGINT blocked while the child starts (it inherits the mask, then ignores the signal): a Ctrl-C
        # during its imports must not kill it; the parent gets the pending signal when unblocked below
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            self.proc = ctx.Process(target=_worker_main, args=(child, init_fn, init_arg, task_fn), daemon=True)
            self.proc.start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)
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

    def abort(self):
        for w in self.workers:
            w.kill()
        self.workers = []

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


@dataclasses.dataclass
class _Slot:
    """One Ray actor as the driver sees it."""

    actor: object
    ready_ref: object
    ready: bool = False
    node: str = ""
    task: dict | None = None
    ref: object = None
    started: float = 0.0
    rss_ref: object = None
    rss_asked: float = 0.0


def _ray_death_reason(e: BaseException) -> str:
    """A short reason from a Ray actor-death error (its text is many lines)."""
    text = str(e)
    for marker in ("Worker exit detail:", "The actor died because", "The actor is dead because"):
        if marker in text:
            text = text[text.index(marker) + len(marker):]
            break
    text = " ".join(text.split())
    return (text[:200] + "...") if len(text) > 200 else text


class RayExecutor(Executor):
    """Persistent Ray actors, one shape at a time each, with timeout, memory cap and death handling.

    workers : actors to start (0 = the cluster's CPUs); each reserves one CPU, so the cluster spreads them
    timeout : seconds a shape may run once it started on a worker (queued shapes do not count)
    max_memory_mb : cap on a worker's resident memory, polled through the actor (0 = none)
    address : Ray cluster address (None: RAY_ADDRESS, else a local cluster started for this run)
    ship_inputs : send each source file's bytes with its task (workers need not see the input folder)
    on_result : ``(task, result) -> result`` called on the driver for each result (writes the IPC bytes)
    """

    def __init__(self, init_fn, init_arg, task_fn, on_lost: LostFn, *, timeout: float, max_memory_mb: float = 0,
                 workers: int = 0, address: str | None = None, ship_inputs: bool = False, on_result=None,
                 poll_seconds: float = 0.25):
        from . import ray_backend

        self.rb = ray_backend
        self.started_ray = ray_backend.connect(address)
        self.ray = ray_backend.ray_module()
        self.actor_cls = ray_backend.worker_actor_class(THREAD_ENV)
        self.init = (init_fn, self.ray.put(init_arg), task_fn)
        self.on_lost = on_lost
        self.on_result = on_result or (lambda task, res: res)
        self.timeout = timeout
        self.max_memory_mb = max_memory_mb
        self.n = workers or ray_backend.cluster_cpus()
        self.ship_inputs = ship_inputs
        self.poll = poll_seconds
        self.slots: list[_Slot] = []
        self.nodes: collections.Counter = collections.Counter()  # node id -> shapes finished there

    def _spawn(self) -> _Slot:
        actor = self.actor_cls.remote(*self.init)
        return _Slot(actor, actor.ready.remote())

    def _kill(self, slot: _Slot) -> None:
        try:
            self.ray.kill(slot.actor, no_restart=True)
        except Exception:  # already dead
            pass

    def run(self, tasks):
        ray = self.ray
        pending = collections.deque(tasks)
        if not pending:
            return
        self.slots = [self._spawn() for _ in range(min(self.n, len(pending)))]
        init_failures = 0
        while pending or any(s.task is not None for s in self.slots):
            for s in self.slots:
                if s.ready and s.task is None and pending:
                    s.task = pending.popleft()
                    payload = self.rb.read_source(s.task) if self.ship_inputs else s.task
                    s.ref = s.actor.process.remote(payload)
                    s.started = time.monotonic()  # the actor is idle: the shape starts now
                    s.rss_ref, s.rss_asked = None, s.started
            waitables = [r for s in self.slots for r in (s.ref, s.rss_ref, None if s.ready else s.ready_ref)
                         if r is not None]
            done, _ = ray.wait(waitables, num_returns=1, timeout=self.poll)
            done = set(done)
            for i, s in enumerate(list(self.slots)):
                lost = None
                if not s.ready:
                    if s.ready_ref in done:
                        try:
                            s.node = ray.get(s.ready_ref)["node_id"]
                            s.ready = True
                        except Exception as e:  # the state could not be built on the worker
                            init_failures += 1
                            if init_failures >= 3:
                                self.close()
                                raise RuntimeError(f"worker failed to start: {_ray_death_reason(e)}") from None
                            self._kill(s)
                            self.slots[i] = self._spawn()
                    continue
                if s.task is None:
                    continue
                now = time.monotonic()
                if s.ref in done:
                    task, ref = s.task, s.ref
                    s.task, s.ref, s.rss_ref = None, None, None
                    try:
                        res = ray.get(ref)
                    except (ray.exceptions.RayActorError, ray.exceptions.WorkerCrashedError) as e:
                        s.task = task  # killed and replaced below, like a dead local worker
                        lost = ("worker", f"worker process died ({_ray_death_reason(e)})")
                    except ray.exceptions.RayTaskError as e:  # a BaseException (SystemExit) in the task
                        res = {"key": task["key"], "lost": _ray_death_reason(e)}
                    if lost is None:
                        if "lost" in res:
                            yield self.on_lost(task, "worker", res["lost"], now - s.started)
                        else:
                            self.nodes[s.node] += 1
                            res["node_id"] = s.node
                            yield self.on_result(task, res)
                        continue
                elif now - s.started > self.timeout:
                    lost = ("timeout", f"exceeded the per-shape timeout of {self.timeout:g} s (worker killed)")
                elif self.max_memory_mb:
                    if s.rss_ref is not None and s.rss_ref in done:
                        try:
                            rss = ray.get(s.rss_ref)
                        except Exception:  # the actor died meanwhile: its process ref reports it
                            rss = 0.0
                        s.rss_ref = None
                        if rss > self.max_memory_mb:
                            lost = ("memory", f"worker memory over {self.max_memory_mb:g} MB (worker killed)")
                    if lost is None and s.rss_ref is None and now - s.rss_asked >= 2 * self.poll:
                        s.rss_ref, s.rss_asked = s.actor.rss_mb.remote(), now
                if lost is not None:
                    task = s.task
                    self._kill(s)
                    self.slots[i] = self._spawn()
                    yield self.on_lost(task, lost[0], lost[1], now - s.started)
        self.close()

    def close(self):
        for s in self.slots:
            self._kill(s)
        self.slots = []
        if self.started_ray:
            self.ray.shutdown()
            self.started_ray = False
