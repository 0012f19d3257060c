"""numpy / scipy / OpenCV BLAS single-threaded while refinements run.

The engine's own numpy work is small matrices (plane fits, contour statistics), which gain
nothing from BLAS threads; but OpenBLAS's threads busy-wait after each call and take the cores
from the torch call that follows. Measured on the 2-core CPU: the backbone right after the
table-plane fit took 0.112 s with 2 BLAS threads and 0.068 s with 1, the fit itself unchanged.

The BLAS thread count is process-wide, so concurrent refinements share one limit: the first
to enter sets it, the last to leave restores what was there before (a plain nested limit per
call would restore in the wrong order when calls overlap). Libraries inside torch's own
package directory are left alone (a torch build that links its BLAS dynamically keeps its
threads for the networks). Other threads of the process see the limit while a refinement runs.
"""

from __future__ import annotations

import contextlib
import threading
from pathlib import Path
from typing import Iterator, Optional

from threadpoolctl import ThreadpoolController

_lock = threading.Lock()
_active = 0
_limiter = None  # the limit the outermost refinement set (restored by the last to leave)
_controller: Optional[ThreadpoolController] = None


def _blas_controller() -> ThreadpoolController:
    global _controller
    if _controller is None:
        import torch

        torch_dir = str(Path(torch.__file__).resolve().parent)
        ctl = ThreadpoolController()
        paths = [lc.filepath for lc in ctl.lib_controllers
                 if lc.user_api == "blas" and not str(Path(lc.filepath).resolve()).startswith(torch_dir)]
        _controller = ctl.select(filepath=paths)
    return _controller


@contextlib.contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Within this context (re-entrant, thread-safe) the BLAS libraries run single-threaded."""
    global _active, _limiter
    with _lock:
        if _active == 0:
            _limiter = _blas_controller().limit(limits=1)
        _active += 1
    try:
        yield
    finally:
        with _lock:
            _active -= 1
            if _active == 0 and _limiter is not None:
                _limiter.restore_original_limits()
                _limiter = None
