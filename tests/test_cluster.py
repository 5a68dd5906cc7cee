"""A study's pieces on Dask (si_mitsuba/study/cluster.py), with a
LocalCluster of 2 single-threaded workers on this machine: the same results
as in-process (the same settings and seeds, and the same curves), a worker killed by its
process id in the middle of a piece and the study still complete and
correct, and a clear error for a scheduler address that does not answer."""

import json
import math
import os
import shutil
import signal
import threading
import time

import pytest

import si_mitsuba
from experiments import strategies
from experiments.run_all import main as run_all
from si_mitsuba.errors import StudyError
from si_mitsuba.study import cluster
from si_mitsuba.study.runner import run_pieces

# the strategies study, smaller still than its own test's scale: 6 pieces of well under a second
TINY = dict(
    lines=16, patches=256, steps=100, seeds=1, res=16, display_spp=2, solve_rays=1024, generators=("pcg32", "rand")
)
# what a piece records of where and how fast it ran: not part of its numbers
SETTINGS = ("at", "strategy", "generator", "seed", "patches", "integrator")
TIMING = {"seconds", "first_step_seconds", "step_seconds", "piece_seconds", "piece_worker", "reused"}


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    return tmp_path_factory.mktemp("scratch")


@pytest.fixture(scope="module")
def client(scratch):
    c = cluster.open_client(workers=2, threads=1, local_directory=scratch)
    yield c
    cluster.close_client(c)


def _worker_pids(client) -> set:
    """The process ids of the workers the scheduler lists now."""
    workers = list(client.scheduler_info()["workers"])
    return set(client.run(os.getpid, workers=workers).values())


# ------------------------------------------------------------ the same numbers
def test_workers_set_up_like_the_client(client):
    got = client.run(
        lambda: (
            __import__("si_mitsuba").variant,
            __import__("drjit").thread_count(),
            os.environ.get("DRJIT_LIBLLVM_PATH"),
        )
    )
    assert len(got) == 2
    assert set(got.values()) == {(si_mitsuba.variant, 1, os.environ.get("DRJIT_LIBLLVM_PATH"))}


def test_local_workers_keep_their_scratch_space_where_told(client, scratch):
    where = client.run(lambda dask_worker: dask_worker.local_directory)
    assert len(where) == 2 and all(os.path.commonpath([d, scratch]) == str(scratch) for d in where.values()), where


def test_same_results_as_in_process(client, one_thread, tmp_path):
    # one thread, the workers' count: Dr.Jit's parallel scatter is then deterministic
    here = tmp_path / "here"
    strategies.study(here, TINY, progress=False)
    # the reference patch solve (client side, not a piece) is not bit-stable between scene loads:
    # the cluster run judges its pieces against the same one
    (tmp_path / "dask").mkdir()
    for name in ("reference.npz", "reference.json"):
        shutil.copy(here / name, tmp_path / "dask" / name)
    with cluster.using_cluster(client):
        strategies.study(tmp_path / "dask", TINY, progress=False)
    files = sorted(p.name for p in (here / "curves").glob("*.json"))
    assert len(files) == 3 * len(TINY["generators"])
    assert sorted(p.name for p in (tmp_path / "dask" / "curves").glob("*.json")) == files
    assert not list((tmp_path / "dask" / "curves").glob("*.state.npz"))
    pids = _worker_pids(client)
    for name in files:
        a = json.loads((here / "curves" / name).read_text())
        b = json.loads((tmp_path / "dask" / "curves" / name).read_text())
        assert int(b["piece_worker"].rsplit(":", 1)[1]) in pids, name  # computed by a worker
        assert b["piece_seconds"] > 0
        assert set(a) - TIMING == set(b) - TIMING, name
        assert {k: a[k] for k in SETTINGS} == {k: b[k] for k in SETTINGS}, name
        ea = [r["patch_error"] for r in a["records"]]
        eb = [r["patch_error"] for r in b["records"]]
        assert len(ea) == len(eb) and all(math.isfinite(e) and e > 0 for e in ea + eb), name
        assert ea == eb, name  # bit for bit: one Dr.Jit thread, the same atlas in every process
        assert a["records"] == b["records"], name
    # the figures the pieces write themselves (Fig. 8), written by the workers into the shared folder
    for name in ("fig8_shooting_pcg32_100.png", "strategies_error.png"):
        assert (tmp_path / "dask" / name).stat().st_size > 0


# ------------------------------------------------------------ faults
def _piece(i: int, marks: str):
    """A piece worth ``i * i``; piece 0, on its first try, marks its process
    id and waits (up to two minutes) to be killed."""

    def compute(key, checkpoint):
        import os
        import time
        from pathlib import Path

        started = Path(marks) / f"{key}.started"
        if i == 0 and not started.exists():
            tmp = started.with_suffix(".tmp")
            tmp.write_text(str(os.getpid()))
            os.replace(tmp, started)
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and not (Path(marks) / "released").exists():
                time.sleep(0.05)
        else:
            time.sleep(0.2)
        return {"value": i * i, "pid": os.getpid()}

    return compute


def test_worker_killed_mid_piece_reruns_elsewhere(client, tmp_path):
    marks = tmp_path / "marks"
    marks.mkdir()
    pieces = {f"p{i}": _piece(i, str(marks)) for i in range(6)}
    killed, seen, done = [], [], threading.Event()

    def killer():
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not done.is_set() and not (marks / "p0.started").exists():
            time.sleep(0.05)
        if (marks / "p0.started").exists():
            pid = int((marks / "p0.started").read_text())
            seen.append(_worker_pids(client))
            if pid in seen[0]:
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
        (marks / "released").touch()  # never leave the piece waiting

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    try:
        with cluster.using_cluster(client):
            results = run_pieces(tmp_path / "curves", pieces, progress=False)
    finally:
        done.set()
        (marks / "released").touch()
        thread.join(timeout=130)
    assert killed, f"the piece's process was not one of the workers {seen}"
    assert list(results) == list(pieces)
    assert {k: r["value"] for k, r in results.items()} == {f"p{i}": i * i for i in range(6)}
    assert results["p0"]["pid"] != killed[0]  # rerun by another process
    for key in pieces:  # and every piece written, by the client
        assert json.loads((tmp_path / "curves" / f"{key}.json").read_text())["value"] == results[key]["value"]
    # a second run reuses every piece and computes none
    again = run_pieces(tmp_path / "curves", pieces, progress=False)
    assert all(r["reused"] for r in again.values())


def test_unreachable_scheduler_is_named(tmp_path, capsys):
    with pytest.raises(cluster.ClusterError, match="tcp://127.0.0.1:1") as info:
        cluster.open_client(scheduler="tcp://127.0.0.1:1", timeout=2)
    assert isinstance(info.value, StudyError)
    assert run_all(["--scheduler", "tcp://127.0.0.1:1", "--out", str(tmp_path), "--only", "scalar_model"]) == 2
    assert "tcp://127.0.0.1:1" in capsys.readouterr().err


def test_thread_count_shares_the_cores():
    assert cluster.drjit_threads(2, cpus=2) == 1
    assert cluster.drjit_threads(1, cpus=2) == 2
    assert cluster.drjit_threads(4, cpus=2) == 1
    assert cluster.drjit_threads(4, cpus=16) == 4
    with pytest.raises(cluster.ClusterError, match="workers"):
        cluster.drjit_threads(0)


def test_too_many_local_workers_are_refused_naming_cores_and_memory(tmp_path, capsys, monkeypatch):
    # the bound's arithmetic first: without a bound, open_client(workers=1000) below would start them
    assert cluster.check_local_workers(3, cpus=4, memory=1 << 30) == 3
    with pytest.raises(cluster.ClusterError, match="at most 5 on this machine"):
        cluster.check_local_workers(6, cpus=16, memory=5 * cluster.WORKER_BYTES)
    cpus = cluster.usable_cpus()
    with pytest.raises(cluster.ClusterError) as info:
        cluster.open_client(workers=1000)
    message = str(info.value)
    assert "--workers 1000: at most" in message and f"({cpus} usable cores)" in message and "195.0 MiB" in message
    assert run_all(["--workers", "1000", "--out", str(tmp_path), "--only", "scalar_model"]) == 2
    assert "--workers 1000: at most" in capsys.readouterr().err
    monkeypatch.setenv("SI_MITSUBA_MEMORY_LIMIT", "100M")  # not one worker's memory
    with pytest.raises(cluster.ClusterError, match=r"--workers 1: at most 0 .* limit of 100.0 MiB .* allows 0"):
        cluster.open_client(workers=1)


class _Listener:
    """A listener on 127.0.0.1 that is not a Dask scheduler: an HTTP server
    (waits for a request) or a service that greets with ``greeting`` bytes."""

    def __init__(self, greeting=None):
        import http.server
        import socketserver

        if greeting is None:
            self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), http.server.BaseHTTPRequestHandler)
        else:

            class Greet(socketserver.BaseRequestHandler):
                def handle(self):
                    self.request.sendall(greeting)
                    self.request.recv(1024)

            self.server = socketserver.ThreadingTCPServer(("127.0.0.1", 0), Greet)
        self.server.daemon_threads = True
        self.address = f"tcp://127.0.0.1:{self.server.server_address[1]}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.server.shutdown()
        self.server.server_close()


@pytest.mark.parametrize(
    "greeting,words",
    [
        (None, "something listens there but sent no Dask greeting"),
        (b"\xff" * 64, "is not a Dask scheduler: its first bytes"),  # read as a frame length of 2^64 - 1
        (b"SSH-2.0-OpenSSH_9.2\r\n", "is not a Dask scheduler"),
    ],
)
def test_a_listener_that_is_not_a_dask_scheduler_is_named_within_the_timeout(tmp_path, greeting, words):
    import subprocess
    import sys

    with _Listener(greeting) as listener:
        # a child process, bounded well above the 5 s it must answer in: a hang fails here, never blocks
        proc = subprocess.run(
            [sys.executable, "-m", "experiments.run_all", "--scheduler", listener.address, "--out", str(tmp_path)]
            + ["--only", "scalar_model"],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
        )
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert listener.address in proc.stderr and words in proc.stderr, proc.stderr[-2000:]


@pytest.mark.parametrize(
    "text,words",
    [
        ("", "the scheduler file is empty"),
        ('{"type": "Scheduler", "address": "tcp://10.0.0', "is not JSON"),
        ('{"type": "Scheduler"}', "has no scheduler address"),
        ("[1, 2]", "has no scheduler address"),
    ],
)
def test_an_empty_truncated_or_addressless_scheduler_file_is_named(tmp_path, capsys, text, words):
    f = tmp_path / "sched.json"
    f.write_text(text)
    with pytest.raises(cluster.ClusterError) as info:
        cluster.open_client(scheduler=str(f), timeout=2)
    assert f"--scheduler {f}" in str(info.value) and words in str(info.value)
    assert run_all(["--scheduler", str(f), "--out", str(tmp_path / "out"), "--only", "scalar_model"]) == 2
    assert str(f) in capsys.readouterr().err


def test_a_scheduler_file_whose_scheduler_is_gone_names_file_and_address(tmp_path):
    f = tmp_path / "sched.json"
    f.write_text(json.dumps({"type": "Scheduler", "address": "tcp://127.0.0.1:1"}))
    with pytest.raises(cluster.ClusterError, match=rf"--scheduler {f} \(a scheduler file\): .*tcp://127.0.0.1:1"):
        cluster.open_client(scheduler=str(f), timeout=2)
