"""The add-on's side of the detector worker: start ``python -m <package>.detector.worker``, talk protocol 1.

The worker (``detector/worker.py`` of this package, its docstring is the protocol) runs in another interpreter,
the one with torch. Its stdout is read on a thread into a queue so that nothing here blocks
Blender: ``DetectRequest.poll()`` returns the events that have arrived, ``poll(timeout)`` waits
for some (background mode). Every way the worker can fail reaches the caller as one
``WorkerError`` (an ``InputError``: it names the interpreter or the weights the user set) with
what to change, never a traceback.
"""

from __future__ import annotations

import collections
import itertools
import json
import os
import queue
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

from .errors import InputError

PROTOCOL = 1
HELLO_TIMEOUT_S = 300.0     # importing torch and loading weights from a cold disk is slow
SHUTDOWN_GRACE_S = 3.0
STDERR_LINES = 40           # the tail of the worker's log kept for error messages
PREFERENCES_HINT = "press Set Up Detector (or set Detector Python) in the add-on preferences"
_EOF = object()


class WorkerError(InputError):
    """The detector worker could not be started, refused its input, or stopped."""

    def __reduce__(self):
        return (WorkerError, (self.path, self.element, self.message))


# This package's folder (the checkout's ``roadsign_addon`` or an installed extension's folder,
# symlinks followed): the worker imports the detector runtime from it under its folder's name.
PACKAGE_DIR = Path(__file__).resolve().parents[1]
WORKER_MODULE = f"{PACKAGE_DIR.name}.detector.worker"


def worker_command(python: str, checkpoint: str | None, device: str = "auto", ray: str | None = None,
                   ray_threads: int | None = None):
    """``(argv, cwd, env)`` that start the worker: this package's folder is importable by its
    name (its parent on ``PYTHONPATH``, in place of Blender's own, which would confuse another
    interpreter); cwd is the checkout where the add-on runs from one. ``ray``: the cluster
    address the worker drives (``auto``, ``local`` or ``HOST:PORT``), ``ray_threads`` its actors'
    CPU threads."""
    from .files import checkout_root

    argv = [python, "-m", WORKER_MODULE, "--device", device]
    if checkpoint:
        argv += ["--checkpoint", checkpoint]
    if ray:
        argv += ["--ray", ray]
        if ray_threads:
            argv += ["--ray-threads", str(int(ray_threads))]
    root = checkout_root()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONHOME", "PYTHONPATH")}
    env["PYTHONPATH"] = str(PACKAGE_DIR.parent)
    return argv, (str(root) if root is not None else None), env


# The default weights, shipped inside this package (and so inside the extension's zip).
DEFAULT_CHECKPOINT = "detector/weights/default.pt"


def _in_checkout(relative: str) -> str:
    """``relative`` inside the checkout the add-on runs from, where it is there, else ""."""
    from .files import checkout_root

    root = checkout_root()
    return str(root / relative) if root is not None and (root / relative).is_file() else ""


def default_detector_python() -> str:
    """The project's ``.venv`` interpreter when the add-on runs from a checkout that has one, else ""."""
    return _in_checkout(".venv/Scripts/python.exe" if sys.platform == "win32" else ".venv/bin/python")


def default_checkpoint() -> str:
    """The default detector weights shipped with this package, where they are there, else ""."""
    path = PACKAGE_DIR / DEFAULT_CHECKPOINT
    return str(path) if path.is_file() else ""


class DetectorWorker:
    """One worker process. Use as a context manager, or call ``close()``."""

    def __init__(self, python: str, checkpoint: str | None, device: str = "auto", ray: str | None = None,
                 ray_threads: int | None = None):
        self.python = os.fspath(python) if python else ""
        self.checkpoint = os.fspath(checkpoint) if checkpoint else None
        self._check_paths()
        argv, cwd, env = worker_command(self.python, self.checkpoint, device, ray, ray_threads)
        try:
            self._proc = subprocess.Popen(argv, cwd=cwd, env=env, stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        except OSError as e:
            raise WorkerError(self.python, None, f"cannot start the detector Python ({e.strerror}); "
                              f"{PREFERENCES_HINT}") from None
        self._lines: queue.Queue = queue.Queue()
        self._stderr: collections.deque = collections.deque(maxlen=STDERR_LINES)
        self._requests: dict[str, DetectRequest] = {}
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self.info: dict | None = None    # the hello message, once it came
        self._ended = False
        self._threads = [threading.Thread(target=self._read_stdout, daemon=True, name="roadsign-worker-out"),
                         threading.Thread(target=self._read_stderr, daemon=True, name="roadsign-worker-err")]
        for t in self._threads:
            t.start()

    @property
    def pid(self) -> int:
        return self._proc.pid

    def _check_paths(self) -> None:
        if not self.python:
            raise WorkerError(None, "Detector Python", f"no interpreter is set; {PREFERENCES_HINT}")
        path = Path(self.python)
        if not path.is_file():
            raise WorkerError(path, None, f"the detector Python does not exist; {PREFERENCES_HINT}")
        if not os.access(path, os.X_OK):
            raise WorkerError(path, None, f"the detector Python is not executable; {PREFERENCES_HINT}")
        if not self.checkpoint:
            raise WorkerError(None, "Detector Weights", "no detector checkpoint is set; set Detector "
                              "Weights in the add-on preferences")
        if not Path(self.checkpoint).is_file():
            raise WorkerError(self.checkpoint, None, "the detector checkpoint does not exist; set "
                              "Detector Weights in the add-on preferences")

    # --- reading ---

    def _read_stdout(self) -> None:
        for raw in self._proc.stdout:
            self._lines.put(raw)
        self._lines.put(_EOF)

    def _read_stderr(self) -> None:
        for raw in self._proc.stderr:
            self._stderr.append(raw.decode("utf-8", "replace").rstrip())

    def stderr_tail(self, n: int = 8) -> str:
        return "\n".join(list(self._stderr)[-n:])

    def _pump(self, timeout: float) -> None:
        """Move what the worker wrote to where it belongs, waiting up to ``timeout`` s for a line."""
        with self._lock:
            first = True
            while not self._ended:
                try:
                    raw = self._lines.get(timeout=timeout) if first and timeout > 0 else self._lines.get_nowait()
                except queue.Empty:
                    return
                first = False
                if raw is _EOF:
                    self._ended = True
                    return
                self._dispatch(raw)

    def _dispatch(self, raw: bytes) -> None:
        try:
            event = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise self._fail(f"the detector worker wrote a line that is not protocol JSON: {raw[:80]!r}") from None
        if not isinstance(event, dict):
            raise self._fail(f"the detector worker wrote {event!r}, not a protocol message")
        kind = event.get("type")
        if self.info is None:
            if kind == "hello":
                if event.get("protocol") != PROTOCOL:
                    raise self._fail(f"the detector worker speaks protocol {event.get('protocol')!r}, this "
                                     f"add-on protocol {PROTOCOL}: the add-on and the detector come from "
                                     "different versions of roadsign")
                self.info = event
                return
            if kind == "error" and event.get("code") == "bad_checkpoint":
                self.close()
                # Building the model imports torch: a worker without it reports that here.
                raise self._missing_module(event.get("message", "")) or \
                    WorkerError(None, "Detector Weights", f"cannot be loaded: {event.get('message')}")
            if kind == "error" and event.get("code") == "bad_cluster":
                self.close()
                raise WorkerError(None, "Ray Cluster", event.get("message", ""))
            if kind == "error":
                raise self._fail(f"the detector worker refused to start: {event.get('message')}")
            raise self._fail(f"the detector worker began with {kind!r} instead of hello")
        request = self._requests.get(event.get("id"))
        if request is None:
            # Only a line we sent badly gets an error without an id: a bug here, not the user's.
            raise self._fail(f"the detector worker answered {event!r} to no request of ours")
        request._events.append(event)
        if kind in ("done", "cancelled") or (kind == "error" and event.get("code") == "bad_request"):
            request.finished = True

    def _fail(self, message: str) -> WorkerError:
        self.close(grace=0.5)   # a worker that broke the protocol gets no patience
        return WorkerError(self.python, None, message)

    def _died(self, doing: str) -> WorkerError:
        """The error for a worker that ended; says why where its stderr shows it."""
        try:
            status = self._proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            status = None
        for t in self._threads:
            t.join(timeout=2.0)
        missing = self._missing_module("\n".join(self._stderr))
        if missing is not None:
            return missing
        how = f"exit status {status}" if status is not None else "its output closed"
        tail = self.stderr_tail()
        return WorkerError(self.python, None, f"the detector worker stopped {doing} ({how})"
                           + (f"; its last words:\n{tail}" if tail else ""))

    def _missing_module(self, log: str) -> WorkerError | None:
        """The error for an interpreter lacking a package the worker imports, if ``log`` says so."""
        missing = re.findall(r"ModuleNotFoundError: No module named '([^']+)'", log)
        if not missing:
            return None
        module = missing[-1].split(".")[0]
        if module == PACKAGE_DIR.name:
            return WorkerError(self.python, None, "the detector Python cannot find the roadsign detector "
                               f"(no module {module!r}); {PREFERENCES_HINT}")
        return WorkerError(None, None, f"the detector Python {self.python} has no {module}; "
                           f"{PREFERENCES_HINT}")

    # --- talking ---

    def hello(self, timeout: float = HELLO_TIMEOUT_S) -> dict:
        """Wait for the handshake; the hello message (device, model)."""
        end = time.monotonic() + timeout
        while not self.ready():
            left = end - time.monotonic()
            if left <= 0:
                self.close()
                raise WorkerError(self.python, None, f"the detector worker did not answer within {timeout:.0f} s")
            self._pump(min(left, 0.5))
        return self.info

    def ready(self, timeout: float = 0.0) -> bool:
        """True once the worker said hello (waits up to ``timeout`` s for it); a WorkerError
        when it cannot start."""
        if self.info is None:
            self._pump(timeout)
            if self.info is None and self._ended:
                raise self._died("while starting")
        return self.info is not None

    def detect(self, photos: list, options: dict | None = None) -> "DetectRequest":
        """Send a detect request for ``photos`` (paths); its events arrive on the request."""
        self.hello()
        request = DetectRequest(self, f"detect-{next(self._ids)}")
        self._requests[request.id] = request
        self._send({"type": "detect", "id": request.id, "photos": [os.fspath(p) for p in photos],
                    "options": dict(options or {})})
        return request

    def _send(self, message: dict) -> None:
        try:
            self._proc.stdin.write((json.dumps(message) + "\n").encode("utf-8"))
            self._proc.stdin.flush()
        except (BrokenPipeError, OSError, ValueError):
            raise self._died("before it took the request") from None

    def alive(self) -> bool:
        return self._proc.poll() is None

    def close(self, grace: float = SHUTDOWN_GRACE_S) -> None:
        """Ask the worker to stop; terminate, then kill it where it does not within ``grace`` s."""
        proc = self._proc
        if proc.poll() is None:
            try:
                proc.stdin.write(b'{"type": "shutdown"}\n')
                proc.stdin.flush()
            except (BrokenPipeError, OSError, ValueError):
                pass
        try:
            proc.stdin.close()
        except (BrokenPipeError, OSError, ValueError):
            pass
        for stop in (None, proc.terminate, proc.kill):
            if stop is not None and proc.poll() is None:
                stop()
            try:
                proc.wait(timeout=grace)
                break
            except subprocess.TimeoutExpired:
                continue

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class DetectRequest:
    """One detect request: its events in order, as they arrive."""

    def __init__(self, worker: DetectorWorker, request_id: str):
        self.worker = worker
        self.id = request_id
        self.finished = False
        self._events: list[dict] = []

    def poll(self, timeout: float = 0.0) -> list[dict]:
        """The events since the last poll (waits up to ``timeout`` s for one); a WorkerError
        when the worker stopped before this request finished."""
        if not self._events and not self.finished:
            self.worker._pump(timeout)
        else:
            self.worker._pump(0.0)
        events, self._events = self._events, []
        if not self.finished and self.worker._ended and not events:
            raise self.worker._died("in the middle of detecting")
        for e in events:
            if e["type"] == "error" and e.get("code") == "bad_request":
                self.worker.close()
                raise WorkerError(self.worker.python, None, f"the detector refused the request: {e.get('message')}")
        return events

    def cancel(self) -> None:
        """Ask the worker to stop this request at its next tile (answered ``cancelled``)."""
        if not self.finished and self.worker.alive():
            try:
                self.worker._send({"type": "cancel", "id": self.id})
            except WorkerError:
                pass
