"""The worker tidies its heap after each request (issue 26 item 4: a worker that does not grow)."""

from __future__ import annotations

import gc
import weakref

from service.runtime import worker


class _Node:
    pass


def test_tidy_heap_collects_the_cycles_a_request_leaves():
    gc.collect()
    try:
        gc.freeze()  # as the worker does before ready: only what requests make is scanned
        gc.disable()  # no automatic collection may do the work for tidy_heap
        a, b = _Node(), _Node()
        a.other, b.other = b, a  # a reference cycle, like an encoder and the closures it stores
        alive = weakref.ref(a)
        del a, b
        assert alive() is not None  # reference counting alone cannot free a cycle
        worker.tidy_heap()
        assert alive() is None
    finally:
        gc.enable()
        gc.unfreeze()


def test_malloc_trim_is_found_on_glibc():
    import platform

    if platform.libc_ver()[0] == "glibc":
        assert worker._LIBC is not None and worker._LIBC.malloc_trim(0) in (0, 1)
