"""Ray-side code of the preprocessing runner: connecting, the worker actor, rows as Arrow IPC bytes.

No shared filesystem is assumed between the driver and the workers for the *output*:
a worker processes one shape and returns its one-row table as Arrow IPC bytes; the
driver writes them as the same per-shape work file the local executor's workers write
(``OUT/.work/part-SSSSS/IIIIII.{ok,fail}.arrow``), so shard assembly, resume after a
kill and the bytes of the final Parquet files are the local executor's.

For the *inputs*, ``ship_inputs=True`` sends each source file's bytes with its task;
the worker writes them to a private temporary folder under the file's own name and
processes that copy. Paths in the row (``source_path``) and in failure messages are
put back to the original path, so the output does not depend on where the copy was.

Ray is imported lazily: this module imports without it.
"""
from __future__ import annotations

import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.ipc as ipc

from ..common.atomic import write_bytes_atomic
from ..errors import UserError
from .failures import describe_os_error
from .process import work_file
from .stage import ShapeSource


def ray_module():
    """The ``ray`` package, or UserError naming the install command when it is missing."""
    try:
        import ray
    except ImportError:
        raise UserError("executor 'ray' needs the ray package, which is not installed here; "
                        "install it with: pip install 'gem3d-bench[ray]'") from None
    return ray


def connect(address: str | None) -> bool:
    """Connect this process to a Ray cluster (``address``: "host:port", "auto", or None).

    None uses ``RAY_ADDRESS`` when set, else starts a local single-node cluster.
    Returns True when this call started the connection (the caller shuts it down).
    Raises UserError naming the address when no cluster answers there.
    """
    ray = ray_module()
    if ray.is_initialized():
        return False
    addr = address or os.environ.get("RAY_ADDRESS") or None
    if addr is not None:
        _probe(addr)
    try:
        ray.init(address=addr, log_to_driver=False, include_dashboard=False if addr is None else None,
                 configure_logging=False)
    except ConnectionError as e:
        raise UserError(f"cannot connect to a Ray cluster at {addr!r}: {e}") from None
    except Exception as e:  # ray raises RuntimeError/ValueError for bad or unreachable addresses
        if addr is None:
            raise
        raise UserError(f"cannot connect to a Ray cluster at {addr!r}: {type(e).__name__}: {e}") from None
    return True


def _probe(addr: str, seconds: float = 5.0) -> None:
    """Fail fast on an address nothing listens at (ray.init would retry for minutes)."""
    import socket

    hostport = addr.split("://", 1)[-1]
    if hostport == "auto" or ":" not in hostport:
        return  # "auto" and bare names are resolved by ray itself
    host, _, port = hostport.rpartition(":")
    try:
        with socket.create_connection((host, int(port)), timeout=seconds):
            pass
    except (OSError, ValueError) as e:
        raise UserError(f"cannot connect to a Ray cluster at {addr!r}: nothing answers there "
                        f"({type(e).__name__}: {e})") from None


def ipc_bytes(table: pa.Table) -> bytes:
    """One table → Arrow IPC file bytes (the format of the local executor's work files)."""
    sink = pa.BufferOutputStream()
    with ipc.new_file(sink, table.schema) as w:
        w.write_table(table)
    return sink.getvalue().to_pybytes()


def store_result(out: Path, task: dict, res: dict) -> dict:
    """Driver side: write a worker's IPC bytes as the shape's work file; returns ``res`` without them."""
    data = res.pop("ipc", None)
    if data is not None:
        write_bytes_atomic(work_file(out, task["shard"], task["index"], res["ok"]), data, fsync=False)
    return res


def read_source(task: dict) -> dict:
    """Driver side, ``ship_inputs``: the task plus its source file's bytes (read when submitted)."""
    path = Path(task["source"]["source_path"])
    try:
        data = path.read_bytes()
    except OSError:
        data = None  # the worker reports the missing/unreadable file exactly as locally
    return {**task, "source_bytes": data}


class _LocalCopy:
    """Worker side: the shipped bytes of a source as a file under its own name, in a private folder."""

    def __init__(self, task: dict):
        self.original = task["source"]["source_path"]
        self.data = task.get("source_bytes")
        self.dir = None

    def __enter__(self) -> str:
        if self.data is None:
            return self.original
        self.dir = tempfile.mkdtemp(prefix="gem3d-src-")
        path = os.path.join(self.dir, os.path.basename(self.original))
        with open(path, "wb") as f:
            f.write(self.data)
        return path

    def __exit__(self, *exc):
        if self.dir is not None:
            shutil.rmtree(self.dir, ignore_errors=True)


def process_task(state: dict, task: dict) -> dict:
    """Worker side: one shape through the pipeline → result dict with the row table as ``ipc`` bytes.

    state : from :func:`gem3d_bench.pipelines.process.worker_init` (the pipeline; ``out`` is unused here)
    task : the runner's task dict, optionally with ``source_bytes`` (ship_inputs)
    """
    pipe = state["pipeline"]
    with _LocalCopy(task) as local_path:
        src = ShapeSource(**{**task["source"], "source_path": local_path})
        row, failure, seconds = pipe.process(src)
    original = task["source"]["source_path"]
    ok = row is not None
    if ok:
        row["source_path"] = original
        table = pipe.table([row])
    else:
        failure["source_path"] = original
        if local_path != original:  # messages name the file the user knows
            failure["message"] = failure["message"].replace(local_path, original)
        table = pipe.failure_table([failure])
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
    return {"key": task["key"], "ok": ok, "seconds": seconds, "peak_rss_mb": peak,
            "stage": None if ok else failure["stage"], "message": None if ok else failure["message"],
            "ipc": ipc_bytes(table)}


def rss_mb(pid: int | None = None) -> float:
    """Resident memory of a process (default: this one) in MiB, from /proc (0 where unavailable)."""
    try:
        with open(f"/proc/{pid or os.getpid()}/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError):
        return 0.0


class ShapeWorker:
    """Body of the Ray actor: the worker state is built once, then shapes are processed one at a time.

    Made a Ray actor by :func:`worker_actor_class` with ``max_concurrency=2``: one thread runs
    ``process`` while the driver's ``rss_mb`` polls are answered on the other (the memory cap).
    """

    def __init__(self, init_fn, init_arg, task_fn):
        self.state = init_fn(init_arg)
        self.task_fn = task_fn

    def ready(self) -> dict:
        import ray

        ctx = ray.get_runtime_context()
        return {"node_id": ctx.get_node_id(), "pid": os.getpid(), "host": os.uname().nodename}

    def process(self, task: dict) -> dict:
        t0 = time.perf_counter()
        try:
            return self.task_fn(self.state, task)
        except OSError as e:  # disk full / EIO on the worker (e.g. the shipped input's copy): the machine's
            return {"key": task["key"], "errno": e.errno,
                    "machine_error": describe_os_error(e, f"on Ray worker {os.uname().nodename}")}
        except Exception as e:  # the task function records its own failures; a raise here is a last resort
            return {"key": task["key"], "lost": f"{type(e).__name__}: {e}", "seconds_lost": time.perf_counter() - t0}

    def rss_mb(self) -> float:
        return rss_mb()


_ACTOR_CLASSES: dict = {}


def worker_actor_class(env: dict[str, str]):
    """The Ray actor class of :class:`ShapeWorker` (1 CPU, no restarts, 2 threads), made once per process."""
    ray = ray_module()
    key = tuple(sorted(env.items()))
    if key not in _ACTOR_CLASSES:
        _ACTOR_CLASSES[key] = ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0, max_concurrency=2,
                                         runtime_env={"env_vars": dict(env)})(ShapeWorker)
    return _ACTOR_CLASSES[key]


def cluster_cpus() -> int:
    """CPUs of the connected cluster (at least 1)."""
    ray = ray_module()
    return max(1, int(ray.cluster_resources().get("CPU", 1)))
