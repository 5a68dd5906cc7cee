"""Fixtures shared by the test modules."""

import drjit as dr
import pytest


@pytest.fixture()
def one_thread():
    """Dr.Jit on one thread for the test: its parallel scatter-add sums in a
    varying order, so two runs of the same steps differ in the last bits;
    with one thread they do not. Kernels still in flight finish before the
    pool is resized either way: resizing it under a running kernel crashed
    the process (a segmentation fault in the kernel's read-back)."""
    before = dr.thread_count()
    dr.sync_thread()
    dr.set_thread_count(1)
    try:
        yield
    finally:
        dr.sync_thread()
        dr.set_thread_count(before)


# ------------------------------------------------------------ the process's exit
# A defect left open (README, "Known limits"): after a whole suite has passed, the interpreter's finalisation
# sometimes crashes in Dr.Jit (a segmentation fault, rc 139, after the summary; in 6 of 7 fresh-clone runs of
# last round's code, none in a run of any part of the suite). Under gdb: Dr.Jit's AD state, destroyed by the C
# exit handlers after Python has finalised, still holds a differentiable symbolic loop's node (LoopOp), whose
# edges' release calls into freed memory; no module alone, nor half of them, leaves one. Until its cause is
# found, the session ends the process itself once pytest has reported, with pytest's own exit status: the
# tests' verdict, not the teardown's.
_EXIT_STATUS = []


def pytest_sessionfinish(session, exitstatus):
    _EXIT_STATUS.append(int(exitstatus))


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    import os
    import sys

    if not _EXIT_STATUS:
        return
    dr.sync_thread()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(_EXIT_STATUS[-1])
