"""Worker processes for CPU work that holds the GIL (pycolmap's SIFT): a function and its arguments in,
its result out, through a :class:`concurrent.futures.Future` per call.

The children are plain ``python -c`` processes fed pickles over their pipes, not ``multiprocessing``,
whose spawn re-imports the caller's main script: any caller (a CLI, a test, a bench) can use them. The
function travels by reference (pickle names its module), so it must be a module-level function; the
children run with one BLAS thread each.
"""

from __future__ import annotations

import collections
import os
import pickle
import subprocess
import sys
import threading
from collections.abc import Callable
from concurrent.futures import Future
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


class ProcessPool:
    """``workers`` child processes, fed in turn (0: each call runs here, at once). A child's exception
    comes back as ``error(message)``; a child that dies fails what it still owed the same way."""

    def __init__(self, workers: int, *, error: type[Exception] = RuntimeError) -> None:
        self.error = error
        self._workers = [_Worker(error) for _ in range(max(0, workers))]
        self._next = 0

    def submit(self, fn: Callable[..., T], *args: Any) -> Future[T]:
        if self._workers:
            w = self._workers[self._next % len(self._workers)]
            self._next += 1
            return w.submit(fn, args)
        fut: Future[T] = Future()
        try:
            fut.set_result(fn(*args))
        except Exception as err:  # noqa: BLE001 - delivered through the future
            fut.set_exception(err)
        return fut

    def close(self) -> None:
        for w in self._workers:
            w.close()
        self._workers = []


class _Worker:
    """One child process: pickled (function, arguments) in, pickled (ok, result or message) out."""

    def __init__(self, error: type[Exception]) -> None:
        self.error = error
        root = str(Path(__file__).resolve().parents[1])
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep),
                   OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
        self._proc = subprocess.Popen([sys.executable, "-c", "from processing.procpool import serve; serve()"],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
        self._pending: collections.deque[Future[Any]] = collections.deque()
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, name="procpool-reader", daemon=True)
        self._reader.start()

    def submit(self, fn: Callable[..., Any], args: tuple[Any, ...]) -> Future[Any]:
        fut: Future[Any] = Future()
        data = pickle.dumps((fn, args))
        with self._lock:
            self._pending.append(fut)
            assert self._proc.stdin is not None
            self._proc.stdin.write(len(data).to_bytes(8, "little") + data)
            self._proc.stdin.flush()
        return fut

    def _read(self) -> None:
        out = self._proc.stdout
        assert out is not None
        while True:
            head = out.read(8)
            if len(head) < 8:
                break
            ok, value = pickle.loads(out.read(int.from_bytes(head, "little")))
            with self._lock:
                fut = self._pending.popleft()
            if ok:
                fut.set_result(value)
            else:
                fut.set_exception(self.error(value))
        with self._lock:  # the child died: fail what it still owed
            while self._pending:
                self._pending.popleft().set_exception(self.error("worker process exited"))

    def close(self) -> None:
        if self._proc.poll() is None and self._proc.stdin is not None:
            self._proc.stdin.close()
        self._proc.wait(timeout=30)
        self._reader.join(timeout=5)


def serve() -> None:
    """Body of a child process (see :class:`_Worker`)."""
    inp, out = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # nothing else may write into the reply pipe
    while True:
        head = inp.read(8)
        if len(head) < 8:
            return
        fn, args = pickle.loads(inp.read(int.from_bytes(head, "little")))
        reply: tuple[bool, Any]
        try:
            reply = (True, fn(*args))
        except Exception as err:  # noqa: BLE001 - reported to the parent
            name = Path(args[0]).name if args and isinstance(args[0], str | Path) else fn.__name__
            reply = (False, f"{name}: {err}")
        data = pickle.dumps(reply)
        out.write(len(data).to_bytes(8, "little") + data)
        out.flush()
