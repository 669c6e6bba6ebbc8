"""The detector worker: a process of its own that runs the detector for the Blender add-on.

Blender's Python cannot host torch, so the add-on starts ``python -m roadsign_addon.detector.worker
--checkpoint CKPT [--device cpu|cuda|auto]`` with the project's interpreter and talks to it in
line-delimited JSON: one object per line, UTF-8, on stdin (requests) and stdout (events).
Logs go to stderr only; anything a library prints is sent to stderr too, so stdout carries
nothing but the protocol.

Protocol 1
----------
On start the worker loads the checkpoint and writes, as its first line, either::

    {"type": "hello", "protocol": 1, "device": "cpu",
     "model": {"builder": ..., "kwargs": {...}, "classes": [...], "checkpoint": "<path>"}}

(``"model": null`` when started without ``--checkpoint``: it then answers every detect with a
``bad_request`` error; useful to check the interpreter and the device), or::

    {"type": "error", "code": "bad_checkpoint" | "bad_device", "message": "..."}

and exits with status 2.

Requests (stdin)::

    {"type": "detect", "id": "<request id>", "photos": ["<path>", ...],
     "options": {"tile": 1024, "overlap": 128, "score_threshold": 0.5, "batch_size": 4}}
    {"type": "cancel", "id": "<request id>"}
    {"type": "shutdown"}

``options`` and each of its entries are optional. Requests run one at a time, in order; a
detect sent while another runs waits its turn (and can be cancelled while it waits).

Events (stdout) for a detect, in order::

    {"type": "progress", "id": ..., "photo": "<file name>", "path": "<path>", "done": k, "total": n}
    {"type": "result", "id": ..., "photo": "<file name>", "path": "<path>", "detections": [...]}
    ... (progress events, then one result or one error per photo, photo by photo) ...
    {"type": "done", "id": ...}

``done``/``total`` count the photo's tiles. ``detections`` are DET.json entries
``{"box": [x1, y1, x2, y2], "class": "...", "score": s}`` in photo pixels (pixel (0, 0) is the
centre of the top-left pixel). Errors::

    {"type": "error", "id": ..., "code": "...", "message": "...", "photo": ..., "path": ...}

with ``code``:

- ``unreadable_photo``: that photo is missing or cannot be decoded; the request goes on.
- ``out_of_memory``: the device (GPU or CPU) ran out of memory on that photo (try a smaller
  batch_size or tile); the request goes on.
- ``internal``: anything else that failed on that photo (the traceback is on stderr); the
  request goes on.
- ``bad_request``: a line that is not JSON (or nested too deeply), not an object, of an
  unknown type, or a detect with bad fields or options, or an id already in use. ``id`` is
  there when the request had one, ``photo``/``path`` are absent. A bad detect gets no
  ``done``. The worker stays up.

On a Ray cluster (``--ray auto|local|ADDRESS [--ray-threads N]``) the worker is the cluster's
driver (``detector/fan_out.py``): its hello says ``"device": "ray"`` and adds ``"cluster":
{"address", "nodes", "cpus", "gpus", "actors", "devices"}``; a cluster it cannot use is a
first-line ``{"type": "error", "code": "bad_cluster", ...}`` (exit status 2). Photos are
detected several at once, so their events interleave (each names its photo); progress events
add ``"actor": {"node", "ip", "pid", "device"}``, results add ``"actor"``, ``"seconds"`` (the
actor's time), ``"peak_rss_mb"`` (its process's peak memory), ``"photo_key"`` (the photo's key in
``core.detection_store``, hashed on the node) and ``"tries"``. Two more codes:
``worker_lost``, a photo whose actor died on every try, or left when no actor is (the request
goes on), and ``bad_cluster``, a request the cluster cannot take or failed (a node that cannot
read a photo, found before any is detected; the cluster's own failure); its ``done`` follows.

A cancel stops its request at the next tile boundary, or before it starts when it waits; the
answer is ``{"type": "cancelled", "id": ...}`` instead of ``done``. A cancel for a request that
has already finished (its ``done`` is out) or was never sent is ignored. ``shutdown`` or the end
of stdin (or a failure to read it, logged) cancels the running and waiting requests (each
answered ``cancelled``) and the worker exits with status 0.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import sys
import threading
import traceback
from pathlib import Path

from ..core.errors import InputError

from ..ray_cluster import add_arguments as add_ray_arguments, connect
from .fan_out import ClusterDetector
from .inference import TileSettings, detect_photo, resolve_device

PROTOCOL = 1
OPTIONS = ("tile", "overlap", "score_threshold", "batch_size")
_STOP = object()


def log(message: str) -> None:
    print(f"roadsign worker: {message}", file=sys.stderr, flush=True)


class Channel:
    """Writes protocol events, one JSON object a line, from any thread."""

    def __init__(self, stream):
        self._stream = stream
        self._lock = threading.Lock()
        self._closed = False

    def send(self, event: dict) -> None:
        line = json.dumps(event, separators=(",", ":"), allow_nan=False) + "\n"
        with self._lock:
            if self._closed:
                return
            try:
                self._stream.write(line)
                self._stream.flush()
            except (BrokenPipeError, OSError, ValueError):   # the add-on has gone: nobody to tell
                self._closed = True

    def error(self, code: str, message: str, request_id=None, path: str | None = None) -> None:
        event = {"type": "error", "code": code, "message": message}
        if request_id is not None:
            event["id"] = request_id
        if path is not None:
            event["photo"] = Path(path).name
            event["path"] = path
        self.send(event)


class Requests:
    """What the stdin reader and the detecting thread share: the queue, the ids in use, the
    cancelled ids and whether the worker is stopping."""

    def __init__(self):
        self.queue: queue.Queue = queue.Queue()
        self.stopping = threading.Event()
        self._lock = threading.Lock()
        self._pending: set[str] = set()     # queued or running
        self._cancelled: set[str] = set()

    def add(self, request: dict) -> bool:
        with self._lock:
            if request["id"] in self._pending:
                return False
            self._pending.add(request["id"])
        self.queue.put(request)
        return True

    def cancel(self, request_id) -> bool:
        with self._lock:
            if request_id not in self._pending:
                return False
            self._cancelled.add(request_id)
            return True

    def is_cancelled(self, request_id) -> bool:
        with self._lock:
            return self.stopping.is_set() or request_id in self._cancelled

    def finish(self, request_id) -> None:
        with self._lock:
            self._pending.discard(request_id)
            self._cancelled.discard(request_id)

    def stop(self) -> None:
        self.stopping.set()
        self.queue.put(_STOP)


def parse_detect(message: dict) -> tuple[dict | None, str | None]:
    """A checked detect request ``{"id", "photos", "settings"}``, or None and what is wrong."""
    photos = message.get("photos")
    if not (isinstance(photos, list) and all(isinstance(p, str) and p for p in photos)):
        return None, "photos: expected a list of photo paths"
    options = message.get("options", {})
    if not isinstance(options, dict):
        return None, "options: expected an object"
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        return None, f"options: unknown {', '.join(unknown)} (known: {', '.join(OPTIONS)})"
    try:
        settings = TileSettings(**options).checked()
    except InputError as e:
        return None, f"options.{e}"
    return {"id": message["id"], "photos": photos, "settings": settings}, None


def read_requests(stdin, requests: Requests, channel: Channel) -> None:
    """Read request lines until shutdown or end of input (runs on its own thread); however the
    reading ends, the requests stop, so :func:`serve` returns."""
    try:
        _read_until_shutdown(stdin, requests, channel)
    except Exception:
        log(f"reading requests failed; stopping:\n{traceback.format_exc()}")
    finally:
        requests.stop()


def _read_until_shutdown(stdin, requests: Requests, channel: Channel) -> None:
    for raw in iter(stdin.readline, b""):
        try:
            line = raw.decode("utf-8").strip()
            if not line:
                continue
            message = json.loads(line)
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            channel.error("bad_request", f"not a JSON line ({e})")
            continue
        except RecursionError:
            channel.error("bad_request", "not a JSON line this worker reads: nested too deeply")
            continue
        if not isinstance(message, dict):
            channel.error("bad_request", "expected a JSON object")
            continue
        kind, request_id = message.get("type"), message.get("id")
        if kind == "shutdown":
            log("shutdown requested")
            break
        if kind not in ("detect", "cancel"):
            channel.error("bad_request", f"unknown request type {kind!r} (detect, cancel, shutdown)",
                          request_id if isinstance(request_id, (str, int)) else None)
            continue
        if not (isinstance(request_id, str) and request_id):
            channel.error("bad_request", f"{kind}: id must be a non-empty string")
            continue
        if kind == "cancel":
            if not requests.cancel(request_id):
                log(f"cancel of {request_id!r} ignored: no such request waiting or running")
            continue
        request, problem = parse_detect(message)
        if request is None:
            channel.error("bad_request", problem, request_id)
        elif not requests.add(request):
            channel.error("bad_request", f"request id {request_id!r} is already in use", request_id)


# How torch words an allocation that failed, where it raises a plain RuntimeError: the CPU
# allocator on Linux and on Windows, and older CUDA or MPS builds.
_OUT_OF_MEMORY = ("can't allocate memory", "not enough memory", "out of memory")


def out_of_memory(error: BaseException) -> bool:
    """Whether ``error`` says a device (CPU or GPU) ran out of memory."""
    import torch

    if isinstance(error, (torch.cuda.OutOfMemoryError, MemoryError)):
        return True
    return isinstance(error, RuntimeError) and any(s in str(error) for s in _OUT_OF_MEMORY)


def detect_outcome(detector, path: str, settings: TileSettings, progress) -> dict:
    """One photo's answer: ``{"type": "result", "detections": [...]}`` or ``{"type": "error",
    "code", "message"}`` (the codes above); a photo's failure is its own, never raised. A cancel
    from ``progress`` raises InterruptedError."""
    name = Path(path).name
    try:
        found = detect_photo(detector.model, path, detector.classes, settings, progress=progress)
    except InterruptedError:
        raise
    except InputError as e:
        return {"type": "error", "code": "unreadable_photo", "message": str(e)}
    except Exception as e:
        if not out_of_memory(e):
            log(f"photo {path}:\n{traceback.format_exc()}")
            return {"type": "error", "code": "internal", "message": f"{name}: {type(e).__name__}: {e}"}
        import torch

        if torch.cuda.is_available():
            torch.cuda.empty_cache()
        return {"type": "error", "code": "out_of_memory",
                "message": f"{name}: {str(e).splitlines()[0] if str(e) else 'out of memory'}"}
    return {"type": "result", "detections": found}


def run_detect(request: dict, detector, channel: Channel, requests: Requests) -> None:
    """Detect in each photo of ``request``, sending its events; one photo's failure is its own."""
    rid = request["id"]
    try:
        if detector is None:
            channel.error("bad_request", "the worker was started without --checkpoint", rid)
            return

        def send(event):
            channel.send({**event, "id": rid})

        def cancelled():
            return requests.is_cancelled(rid)

        try:
            if isinstance(detector, ClusterDetector):
                for event in detector.detect(request["photos"], request["settings"], cancelled):
                    send(event)
            else:
                detect_here(request["photos"], request["settings"], detector, send, cancelled)
        except InterruptedError:
            channel.send({"type": "cancelled", "id": rid})
            return
        except InputError as e:   # the cluster cannot take the request (a node that cannot read a photo)
            channel.error("bad_cluster", str(e), rid)
        except Exception as e:    # the cluster failed in a way of its own: this request ends, the worker stays
            if not isinstance(detector, ClusterDetector):
                raise
            log(f"request {rid!r}:\n{traceback.format_exc()}")
            detector.close()
            channel.error("bad_cluster", f"the Ray cluster failed: {type(e).__name__}: {e}", rid)
        channel.send({"type": "done", "id": rid})
    finally:
        requests.finish(rid)


def detect_here(photos: list[str], settings: TileSettings, detector, send, cancelled) -> None:
    """Detect in ``photos`` in this process, one after another, ``send``-ing their events."""
    for path in photos:
        if cancelled():
            raise InterruptedError(path)
        name = Path(path).name

        def progress(done, total, _photo, path=path, name=name):
            send({"type": "progress", "photo": name, "path": path, "done": done, "total": total})
            return not cancelled()

        send({**detect_outcome(detector, path, settings, progress), "photo": name, "path": path})


def serve(detector, stdin, channel: Channel) -> None:
    """Answer requests from ``stdin`` (a binary stream) until shutdown or its end."""
    requests = Requests()
    reader = threading.Thread(target=read_requests, args=(stdin, requests, channel), daemon=True,
                              name="roadsign-worker-stdin")
    reader.start()
    while True:
        request = requests.queue.get()
        if request is _STOP:
            break
        run_detect(request, detector, channel, requests)
    while not requests.queue.empty():   # waiting requests still deserve an answer
        request = requests.queue.get()
        if request is not _STOP:
            channel.send({"type": "cancelled", "id": request["id"]})
            requests.finish(request["id"])


def _protocol_stream():
    """Stdout for the protocol only: keep a private copy of it, and point fd 1 (C libraries,
    stray prints) at stderr."""
    sys.stdout.flush()
    stream = os.fdopen(os.dup(1), "w", encoding="utf-8", newline="\n")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    return stream


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m roadsign_addon.detector.worker",
                                     description="roadsign detector worker (line-delimited JSON on stdin/stdout)")
    parser.add_argument("--checkpoint", metavar="CKPT", help="detector checkpoint to load")
    parser.add_argument("--device", default="auto", help="cpu, cuda or auto (default: cuda where available)")
    add_ray_arguments(parser, "detect (this worker is the cluster's driver);", detects=True)
    args = parser.parse_args(argv)
    channel = Channel(_protocol_stream())
    try:
        # On a cluster the weights are loaded here only to check them: the nodes' devices detect.
        device = resolve_device("cpu" if args.ray else args.device)
    except InputError as e:
        channel.error("bad_device", str(e))
        return 2
    detector = None
    if args.checkpoint:
        from .checkpoint import load_detector

        try:
            detector = load_detector(args.checkpoint, device)
        except InputError as e:
            channel.error("bad_checkpoint", str(e))
            return 2
        except Exception as e:   # a builder that crashes on its own kwargs
            log(traceback.format_exc())
            channel.error("bad_checkpoint", f"{args.checkpoint}: the model could not be built "
                                            f"({type(e).__name__}: {e})")
            return 2
        log(f"loaded {args.checkpoint} ({detector.builder}) on {device}")
    hello = {"type": "hello", "protocol": PROTOCOL, "device": device,
             "model": detector.describe() if detector is not None else None}
    if args.ray and detector is not None:
        try:
            cluster = connect(args.ray)
            fanned = ClusterDetector(cluster, args.checkpoint, args.device, threads=args.ray_threads)
            actors = fanned.start()
        except InputError as e:
            channel.error("bad_cluster", str(e))
            return 2
        hello["device"] = "ray"
        hello["cluster"] = {**cluster.describe(), "actors": len(actors),
                            "devices": sorted({a["device"] for a in actors})}
        log(f"detecting on the Ray cluster at {cluster.address}: {len(actors)} actors")
        detector = fanned
    channel.send(hello)
    try:
        serve(detector, sys.stdin.buffer, channel)
    finally:
        if isinstance(detector, ClusterDetector):
            detector.close()
    log("exiting")
    return 0


if __name__ == "__main__":
    sys.exit(main())
