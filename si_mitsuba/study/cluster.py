"""A study's pieces as tasks of a Dask cluster.

The pieces of :func:`si_mitsuba.study.runner.run_pieces` are independent
and resumable, so a task scheduler can run them anywhere; this module hands
them to Dask's ``distributed`` scheduler and writes nothing itself.

The model:

* :func:`open_client` makes the client: an embedded ``LocalCluster`` of
  ``workers`` single-threaded worker processes on this machine, or a
  connection to an existing scheduler (an address or a scheduler file),
  refused within ``timeout`` seconds with a :class:`ClusterError` that
  names the address when nothing answers there.
* :func:`worker_setup` (registered by :func:`open_client` with
  ``register_worker_callbacks``, so run on every worker, also on one that
  joins or restarts later) gives each worker what the client's process has: the
  Mitsuba variant, a libLLVM (``DRJIT_LIBLLVM_PATH``, the client's where
  that file exists on the worker), the generators' disk cache (the powers of
  pi, shipped by value into the worker's own cache folder) and Dr.Jit's
  thread count (:func:`drjit_threads`).
* :func:`using_cluster` makes a client the *active* one; ``run_pieces``
  asks :func:`active_client` and, when there is one, computes the missing
  pieces with :func:`compute_pieces` (one task each, yielded as they finish)
  and writes each result itself, atomically, as it does in-process. A
  worker never writes a piece's result, so a worker killed mid-piece leaves
  no file that counts as done: the scheduler runs the piece again on another
  worker (from the piece's own checkpoint, when it had written one).
* :class:`SceneRef` ships a Mitsuba scene by its file and parameters (a
  scene cannot be pickled): each process loads it once and keeps it; the
  process that made the reference from a loaded scene uses that one.

A piece's function is pickled with cloudpickle, so it must close only over
values (settings, numpy arrays, paths, :class:`SceneRef`), never over a
scene or a Dr.Jit array; the modules it names must be importable on the
workers (the checkout on a shared file system). A piece's ``checkpoint``
path and the files it writes itself (images) are written by the worker:
on a cluster the output folder must be on a file system every worker sees.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from ..checks import _size, check_float, check_int, memory_limit
from ..errors import StudyError

CONNECT_TIMEOUT = 5.0  # seconds: the default wait for a scheduler to answer
WORKER_BYTES = 195 << 20  # a LocalCluster worker's memory with si_mitsuba imported (measured: about 195 MB)


class ClusterError(StudyError):
    """A Dask cluster that cannot be made, reached or used."""


# ------------------------------------------------------------ Dr.Jit's threads
def usable_cpus() -> int:
    """The cores this process may run on (its affinity, e.g. a SLURM job's
    cgroup), else ``os.cpu_count()``."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def drjit_threads(workers: int, cpus: int | None = None) -> int:
    """Dr.Jit's thread count for each of ``workers`` worker processes that
    share ``cpus`` cores: ``cpus // workers``, at least 1. With one worker
    per core that is 1, which also makes Dr.Jit's parallel scatter
    deterministic, so a piece's numbers do not depend on where it ran."""
    workers = check_int(workers, "drjit_threads: workers", 1, error=ClusterError)
    cpus = usable_cpus() if cpus is None else check_int(cpus, "drjit_threads: cpus", 1, error=ClusterError)
    return max(1, cpus // workers)


def check_local_workers(workers: int, cpus: int | None = None, memory: int | None = None) -> int:
    """``workers`` for a LocalCluster here, or a :class:`ClusterError` when
    it exceeds the bound: one single-threaded worker per usable core
    (:func:`usable_cpus`), each about :data:`WORKER_BYTES` of memory within
    :func:`~si_mitsuba.checks.memory_limit`. The message names both."""
    workers = check_int(workers, "--workers", 1, error=ClusterError)
    cpus = usable_cpus() if cpus is None else cpus
    memory = memory_limit() if memory is None else memory
    bound = min(cpus, memory // WORKER_BYTES)
    if workers > bound:
        raise ClusterError(
            f"--workers {workers}: at most {bound} on this machine: one single-threaded worker per "
            f"core ({cpus} usable cores), each about {_size(WORKER_BYTES)} of memory within the limit of "
            f"{_size(memory)} (half the available memory, or $SI_MITSUBA_MEMORY_LIMIT), which allows "
            f"{memory // WORKER_BYTES}"
        )
    return workers


# ------------------------------------------------------------ worker set-up
def _cache_files(limit_bytes: int = 64 << 20) -> dict[str, tuple[int, bytes]]:
    """The longest powers-of-pi file of this process's cache, by value:
    ``{stem: (length, bytes)}`` (empty if none, or larger than ``limit_bytes``)."""
    from ..files import longest_cached
    from ..generators.powers_of_pi import CACHE_STEM

    found = longest_cached(CACHE_STEM, limit_bytes)
    return {} if found is None else {CACHE_STEM: found}


def worker_setup(threads: int, variant: str, llvm_path: str | None, cache: dict[str, tuple[int, bytes]]) -> Callable:
    """The set-up of one worker process, as a function for
    ``client.register_worker_callbacks``: the environment (variant, libLLVM),
    then ``import si_mitsuba``, the powers-of-pi cache written into the
    worker's own cache folder where it has a shorter one, and
    ``dr.set_thread_count(threads)``. Safe to run more than once.

    It is a closure over values and imports only inside, so cloudpickle ships
    it by value: unpickling it on a worker imports nothing of si_mitsuba,
    whose import (which picks the variant and the libLLVM) comes after the
    environment is set."""
    threads = check_int(threads, "worker_setup: threads", 1, error=ClusterError)
    cache = dict(cache)

    def setup(dask_worker=None):
        import os

        env = os.environ
        env["SI_MITSUBA_VARIANT"] = variant  # the same variant, so the same numbers
        mine = env.get("DRJIT_LIBLLVM_PATH")
        if not (mine and os.path.exists(mine)):
            if llvm_path and os.path.exists(llvm_path):
                env["DRJIT_LIBLLVM_PATH"] = llvm_path
            else:
                env.pop("DRJIT_LIBLLVM_PATH", None)  # si_mitsuba finds this machine's own
        import drjit as dr

        import si_mitsuba
        from si_mitsuba.errors import StudyError
        from si_mitsuba.files import atomic_write, cache_file, cached_lengths

        if si_mitsuba.variant != variant:
            raise StudyError(
                f"worker {os.getpid()}: si_mitsuba was imported before the set-up, with variant "
                f"{si_mitsuba.variant}, not the client's {variant}"
            )
        for stem, (length, data) in cache.items():
            if length > max(cached_lengths(stem), default=0):
                try:
                    atomic_write(cache_file(stem, length), lambda tmp, data=data: tmp.write_bytes(data))
                except OSError:
                    pass  # a read-only home: the worker computes them
        dr.sync_thread()  # the pool is not resized under a running kernel
        dr.set_thread_count(threads)
        return {"pid": os.getpid(), "variant": si_mitsuba.variant, "threads": dr.thread_count()}

    return setup


def client_setup(threads: int) -> Callable:
    """:func:`worker_setup` with this (the client's) process's variant,
    libLLVM and powers-of-pi cache."""
    import si_mitsuba

    return worker_setup(threads, si_mitsuba.variant, os.environ.get("DRJIT_LIBLLVM_PATH"), _cache_files())


# ------------------------------------------------------------ the scheduler's address
def read_scheduler_file(path: Path | str) -> str:
    """The scheduler address in a Dask scheduler file (JSON with an
    ``address``), or a :class:`ClusterError` naming the file when it is
    empty, truncated or holds no address."""
    import json

    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise ClusterError(f"--scheduler {path}: the scheduler file cannot be read ({e})") from e
    try:
        info = json.loads(text)
    except ValueError as e:
        what = "empty" if not text.strip() else f"not JSON ({e}); truncated?"
        raise ClusterError(
            f"--scheduler {path}: the scheduler file is {what} (a Dask scheduler writes it with "
            "`dask scheduler --scheduler-file FILE`)"
        ) from None
    address = info.get("address") if isinstance(info, dict) else None
    if not isinstance(address, str) or "://" not in address:
        raise ClusterError(
            f"--scheduler {path}: the scheduler file has no scheduler address (an 'address' such as "
            f"tcp://host:8786), got {address!r}"
        )
    return address


def probe_scheduler(address: str, timeout: float = CONNECT_TIMEOUT) -> None:
    """Refuse, within about ``timeout`` seconds, a ``tcp://`` address where
    no Dask scheduler answers: nothing listening, a listener that says
    nothing (an HTTP server waits for a request, where a Dask scheduler
    greets first), or one whose greeting is not Dask's handshake (which
    ``distributed`` would read as a frame length: it once tried to allocate
    3 EiB). Other schemes are left to ``distributed``."""
    import socket
    import struct

    from distributed.comm.addressing import parse_address, parse_host_port

    try:
        scheme, location = parse_address(address)
        if scheme != "tcp":
            return
        host, port = parse_host_port(location, default_port=8786)
    except (ValueError, TypeError) as e:
        raise ClusterError(f"--scheduler {address!r} is not a scheduler address ({e})") from e
    deadline = time.monotonic() + timeout

    def receive(sock, n: int) -> bytes:
        data = b""
        while len(data) < n:
            sock.settimeout(max(deadline - time.monotonic(), 1e-3))
            chunk = sock.recv(n - len(data))
            if not chunk:
                break
            data += chunk
        return data

    try:
        sock = socket.create_connection((host, port), timeout=timeout)
    except OSError as e:
        raise ClusterError(
            f"no Dask scheduler answered at {address} within {timeout:g} s ({type(e).__name__}: {e})"
        ) from e
    with sock:
        try:
            head = receive(sock, 8)
            size = struct.unpack("<Q", head)[0] if len(head) == 8 else 0
            body = receive(sock, size) if 0 < size <= 1 << 16 else b""
        except TimeoutError:
            raise ClusterError(
                f"no Dask scheduler answered at {address} within {timeout:g} s: something listens there but "
                "sent no Dask greeting (a Dask scheduler greets first; an HTTP server or other service waits)"
            ) from None
        except OSError as e:
            raise ClusterError(f"the service at {address} is not a Dask scheduler ({type(e).__name__}: {e})") from e
    greeting = None
    if len(body) == size > 0:
        from distributed.protocol.core import loads
        from distributed.protocol.utils import unpack_frames

        try:
            greeting = loads(unpack_frames(body))
        except Exception:
            greeting = None
    if not (isinstance(greeting, dict) and {"python", "pickle-protocol"} <= set(greeting)):
        raise ClusterError(
            f"the service at {address} is not a Dask scheduler: its first bytes {(head + body)[:24]!r} are "
            "not Dask's handshake"
        )


# ------------------------------------------------------------ the client
def open_client(
    workers: int | None = None,
    scheduler: str | None = None,
    *,
    timeout: float = CONNECT_TIMEOUT,
    threads: int | None = None,
    local_directory: Path | str | None = None,
):
    """A ``distributed.Client`` with :func:`worker_setup` registered:
    ``workers`` = N starts a ``LocalCluster`` of N single-threaded worker
    processes here (Dr.Jit: :func:`drjit_threads`\\ (N) threads each; N
    bounded by the cores and memory, :func:`check_local_workers`);
    ``scheduler`` (an address such as ``tcp://host:8786``, or the path of a
    scheduler file) connects to a running cluster (Dr.Jit: ``threads``
    threads per worker, default 1: run one worker process per core). A
    LocalCluster's workers keep their scratch space in ``local_directory``
    (the main job: inside ``--out``; default: Dask's, in the temporary
    folder). The caller closes it (:func:`client_context` does)."""
    if (workers is None) == (scheduler is None):
        raise ClusterError(
            "open_client: give either workers (a local cluster) or scheduler (an address or a "
            "scheduler file), not both or neither"
        )
    timeout = check_float(timeout, "open_client: timeout", 0.0, lo_open=True, error=ClusterError)
    import dask
    from distributed import Client, LocalCluster

    if workers is not None:
        workers = check_local_workers(workers)
        threads = drjit_threads(workers) if threads is None else threads
        # one task at a time per process; the scheduler's and workers' INFO lines silenced, warnings kept
        cluster = LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=logging.WARNING,
            **({} if local_directory is None else {"local_directory": str(local_directory)}),
        )
        try:
            client = Client(cluster, timeout=timeout)
        except BaseException:
            cluster.close()
            raise
    else:
        threads = 1 if threads is None else threads
        path = Path(scheduler)
        if path.is_file():
            address = read_scheduler_file(path)
            try:
                probe_scheduler(address, timeout)
            except ClusterError as e:
                raise ClusterError(f"--scheduler {path} (a scheduler file): {e}") from e
        elif "://" not in scheduler and ":" not in scheduler:
            raise ClusterError(
                f"--scheduler {scheduler!r} is neither a scheduler file nor an address such as tcp://host:8786"
            )
        else:
            address = scheduler
            probe_scheduler(address, timeout)
        try:
            with dask.config.set({"distributed.comm.timeouts.connect": f"{timeout}s"}):
                client = Client(address=address, timeout=timeout)
        except (OSError, TimeoutError, ValueError) as e:
            raise ClusterError(
                f"no Dask scheduler answered at {address} within {timeout:g} s ({type(e).__name__}: {e})"
            ) from e
    try:
        client.register_worker_callbacks(setup=client_setup(threads))
    except BaseException:
        close_client(client)
        raise
    return client


def close_client(client) -> None:
    """Close ``client`` and the ``LocalCluster`` :func:`open_client` made for it."""
    cluster = getattr(client, "cluster", None)  # the LocalCluster open_client made, else None
    client.close()
    if cluster is not None:
        cluster.close()


@contextlib.contextmanager
def client_context(workers: int | None = None, scheduler: str | None = None, **kw):
    """:func:`open_client`, active (:func:`using_cluster`) and closed on exit;
    ``None`` for both: nothing, the pieces run in-process."""
    if workers is None and scheduler is None:
        yield None
        return
    client = open_client(workers, scheduler, **kw)
    try:
        with using_cluster(client):
            yield client
    finally:
        close_client(client)


# ------------------------------------------------------------ the active client
_ACTIVE: list = []


@contextlib.contextmanager
def using_cluster(client):
    """Make ``client`` the one ``run_pieces`` submits to, inside the block."""
    _ACTIVE.append(client)
    try:
        yield client
    finally:
        _ACTIVE.remove(client)


def active_client():
    """The client of the innermost :func:`using_cluster`, or ``None``."""
    return _ACTIVE[-1] if _ACTIVE else None


# ------------------------------------------------------------ pieces as tasks
def piece_task() -> Callable[[bytes], dict]:
    """The task that runs one piece on a worker: ``task(blob)`` unpickles
    ``(compute, key, checkpoint)`` from ``blob`` (cloudpickle), runs
    ``compute(key, checkpoint)`` and returns its dict with ``piece_seconds``
    (its wall time there) and ``piece_worker`` (``host:pid``) added.

    A closure that imports only inside, so it travels by value and the piece
    by bytes: the scheduler, which unpickles a task graph, needs neither
    si_mitsuba nor the studies' modules; the workers do."""

    def task(blob: bytes) -> dict:
        import os
        import socket
        import time

        import cloudpickle

        compute, key, checkpoint = cloudpickle.loads(blob)
        t0 = time.perf_counter()
        result = compute(key, checkpoint)
        if not isinstance(result, dict):
            raise TypeError(f"piece {key!r} returned {type(result).__name__}, not a dict")
        result["piece_seconds"] = time.perf_counter() - t0
        result["piece_worker"] = f"{socket.gethostname()}:{os.getpid()}"
        return result

    return task


def compute_pieces(
    client, pieces: dict[str, Callable[[str, Path], dict]], checkpoints: dict[str, Path]
) -> Iterator[tuple[str, dict]]:
    """Submit ``pieces[key](key, checkpoints[key])`` as one task each and
    yield ``(key, result)`` as each finishes, in the order they finish. A
    piece whose worker dies is rerun by the scheduler; a piece that raises
    raises here, and the tasks not yet finished are cancelled (also when the
    caller stops early)."""
    import cloudpickle
    from distributed import as_completed

    token = f"{os.getpid()}-{time.time_ns()}"
    task = piece_task()
    futures = {}
    try:
        for key, compute in pieces.items():
            try:
                blob = cloudpickle.dumps((compute, key, Path(checkpoints[key])))
            except Exception as e:
                raise ClusterError(
                    f"piece {key!r} cannot be sent to a worker: {type(e).__name__}: {e} (a piece "
                    "must close over values, paths and SceneRef, not a scene or a Dr.Jit array)"
                ) from e
            futures[client.submit(task, blob, key=f"si-piece-{key}-{token}", pure=False)] = key
        for fut in as_completed(futures):
            yield futures[fut], fut.result()
            fut.release()
    finally:
        pending = [f for f in futures if not f.done()]
        if pending:
            client.cancel(pending)


# ------------------------------------------------------------ scenes by reference
_SCENES: dict = {}


class SceneRef:
    """A Mitsuba scene named by its file and XML parameters, so a piece can
    carry it to a worker: :meth:`get` loads it once per process (with
    :func:`si_mitsuba.study.references.load_scene`) and keeps it; made with
    ``scene=`` (the one already loaded), this process uses that one."""

    def __init__(self, file: Path | str, params: dict | None = None, scene=None):
        self.file = str(Path(file).resolve())
        self.params = dict(params or {})
        if scene is not None:
            _SCENES[self._key()] = scene

    def _key(self):
        return (self.file, tuple(sorted((str(k), repr(v)) for k, v in self.params.items())))

    def get(self):
        key = self._key()
        if key not in _SCENES:
            from .references import load_scene

            _SCENES[key] = load_scene(self.file, self.params)
        return _SCENES[key]

    def __repr__(self):
        return f"SceneRef({self.file!r}, {self.params!r})"
