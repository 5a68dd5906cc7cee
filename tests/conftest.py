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
