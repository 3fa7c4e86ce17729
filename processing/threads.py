"""How many threads the numeric libraries may use while a stage runs.

OpenBLAS starts one thread per core for any large enough product; under the stages' own thread pools (and on
a 2-core machine shared with the capture daemon) that oversubscribes the cores: one 640x480 warp took 1.3 s
instead of 0.09 s, one descriptor match 0.35 s instead of 0.04 s. :func:`limit_blas` sets the OpenBLAS
thread count at run time through its C API (the library numpy and scipy load), the way threadpoolctl does,
and restores it on exit; it is a no-op where no OpenBLAS is loaded.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
from collections.abc import Iterator

logger = logging.getLogger(__name__)

_SETTERS = ("scipy_openblas_set_num_threads64_", "openblas_set_num_threads64_", "openblas_set_num_threads",
            "scipy_openblas_set_num_threads")
_GETTERS = ("scipy_openblas_get_num_threads64_", "openblas_get_num_threads64_", "openblas_get_num_threads",
            "scipy_openblas_get_num_threads")


def _openblas_libs() -> list[ctypes.CDLL]:
    import numpy  # noqa: F401 - loads its BLAS
    import scipy.linalg  # noqa: F401 - and scipy its own: a library loaded after the limit is set has all its threads

    paths: list[str] = []
    try:
        with open("/proc/self/maps") as fh:
            for line in fh:
                p = line.split()[-1] if line.strip() else ""
                name = p.rsplit("/", 1)[-1].lower()
                if "openblas" in name and (name.endswith(".so") or ".so." in name) and p not in paths:
                    paths.append(p)
    except OSError:
        return []
    libs = []
    for p in paths:
        try:
            libs.append(ctypes.CDLL(p))
        except OSError:
            continue
    return libs


def _call(lib: ctypes.CDLL, names: tuple[str, ...], *args: int) -> int | None:
    for n in names:
        fn = getattr(lib, n, None)
        if fn is not None:
            return int(fn(*args) or 0)
    return None


@contextlib.contextmanager
def limit_blas(threads: int = 1) -> Iterator[None]:
    """Run the block with OpenBLAS limited to ``threads`` threads."""
    libs = _openblas_libs()
    before = [_call(lib, _GETTERS) for lib in libs]
    for lib in libs:
        _call(lib, _SETTERS, int(threads))
    try:
        yield
    finally:
        for lib, n in zip(libs, before, strict=True):
            if n:
                _call(lib, _SETTERS, n)
