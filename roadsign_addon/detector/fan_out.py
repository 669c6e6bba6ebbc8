"""Detection fanned out over a Ray cluster, photo by photo, with the worker protocol's events.

Each actor loads the weights once (they reach every node through the object store, so no node
needs its own copy) and detects whole photos it reads from their path: one actor per GPU where
the cluster has GPUs, else one per ``threads`` CPU cores. An actor holds one photo at a time and
the driver hands out the next as each answers, so neither side ever holds more than a photo per
actor; answers stream back as they come, tile progress included (each actor's ``detect`` is a
streaming generator).

Faults: a photo whose actor dies mid-photo (a killed process, a lost node) goes back to the
front of the queue for another actor, at most ``retries`` more times, and the dead actor is
replaced; a photo answers once, so nothing is counted twice. A photo that fails on every try is
answered with an error (code ``worker_lost``), and the run goes on. A replacement works only once
it has reported (and its node reads the photos); one that cannot start within
``START_TIMEOUT_S`` (its node gone, the cluster full) is given up on, and when no actor is left
the photos still waiting are answered ``worker_lost`` too: a run always ends. A cancel kills the
actors at once (their photos are simply not answered) and the next run starts new ones.

Before any photo is handed out every actor reports where it runs and whether its node could load
torch and the weights, and one actor on each node checks that the node can read every photo: a
problem there stops the run with the node and the photo named.
"""

from __future__ import annotations

import os
import queue
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Callable, Iterator

from ..core.detection_store import file_key
from ..core.errors import InputError
from ..ray_cluster import ACTOR_THREADS

RETRIES = 2                 # more tries of a photo whose actor died
POLL_S = 0.2                # how often the driver looks for a cancel
# Importing torch and loading the weights on a cold node; less than the add-on waits for the
# worker's hello (core.worker_client.HELLO_TIMEOUT_S), so that this message is the one it shows.
START_TIMEOUT_S = 240.0
PING_S = 10.0               # a live actor answers describe() at once
_DONE = object()


class PhotoDetector:
    """An actor's body: the detector loaded once on its node, detecting one photo per call.

    Whatever keeps the node from detecting is kept in ``problem`` rather than raised, so that the
    driver can name the node in its message (Ray's own report of a failed actor is a traceback).
    """

    def __init__(self, weights: bytes, device: str, threads: int | None):
        import socket
        import tempfile

        self.where = {"node": socket.gethostname(), "ip": _node_ip(), "pid": os.getpid(), "device": device}
        self.problem = None
        self.detector = None
        try:
            import torch
        except ImportError as e:
            self.problem = f"torch cannot be imported there ({e})"
            return
        if threads:
            torch.set_num_threads(int(threads))
        from .checkpoint import load_detector
        from .inference import resolve_device

        try:
            device = self.where["device"] = resolve_device(device)
            with tempfile.TemporaryDirectory(prefix="roadsign-weights-") as folder:
                path = Path(folder) / "weights.pt"
                path.write_bytes(weights)
                self.detector = load_detector(path, device)
        except Exception as e:   # an InputError, or a builder that fails on this node's libraries
            self.problem = f"the weights cannot be loaded there ({type(e).__name__}: {e})"

    def describe(self) -> dict:
        return {**self.where, "problem": self.problem}

    def unreadable(self, paths: list[str]) -> list[tuple[str, str]]:
        """``(path, why)`` of the photos this node cannot read."""
        bad = []
        for p in paths:
            if not os.path.isfile(p):
                bad.append((p, "no such file"))
            elif not os.access(p, os.R_OK):
                bad.append((p, "not readable"))
        return bad

    def detect(self, path: str, settings):
        """Stream ``progress`` events, then the photo's ``result`` or ``error`` (worker protocol,
        without ids; the result with ``seconds``, this actor's time on it, ``peak_rss_mb``, its
        process's peak memory so far, and ``photo_key``, the photo's key in the detection store)."""
        from .worker import detect_outcome

        if self.detector is None:
            yield {"type": "error", "code": "internal", "message": f"{self.where['ip']}: {self.problem}"}
            return
        events: queue.Queue = queue.Queue()

        def progress(done, total, _photo):
            events.put({"type": "progress", "done": done, "total": total, "actor": self.where})

        def work():
            started = time.perf_counter()
            try:
                outcome = detect_outcome(self.detector, path, settings, progress)
                seconds = round(time.perf_counter() - started, 4)
                if outcome["type"] == "result":
                    # The detection store's key, hashed here where the photo was just read, so
                    # that the driver never reads the photos itself.
                    try:
                        outcome["photo_key"] = file_key(path)
                    except InputError:
                        pass
                events.put({**outcome, "seconds": seconds, "actor": self.where, "peak_rss_mb": peak_rss_mb()})
            finally:
                events.put(_DONE)

        threading.Thread(target=work, daemon=True, name="roadsign-actor-photo").start()
        while (event := events.get()) is not _DONE:
            yield event


def peak_rss_mb() -> float:
    """This process's peak resident memory so far (MB)."""
    import resource

    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss   # kilobytes on Linux, bytes on macOS
    return round(kb / (1 << 20) if sys.platform == "darwin" else kb / 1024, 1)


def _node_ip() -> str:
    try:
        import ray

        return ray.util.get_node_ip_address()
    except Exception:
        return "?"


class ClusterDetector:
    """The driver's side: actors on ``cluster`` (a ``ray_cluster.Cluster``), photos handed out,
    answers streamed back. ``detect()`` may be called again (the actors are kept, dead ones
    replaced); ``close()`` frees them."""

    def __init__(self, cluster, checkpoint, device: str = "auto", threads: int | None = None,
                 actors: int | None = None, retries: int = RETRIES):
        self.cluster, self.checkpoint, self.device = cluster, os.fspath(checkpoint), device
        self.threads, self.wanted, self.retries = threads, actors, int(retries)
        self._weights = None
        self._actors: dict = {}         # actor handle -> its describe(), for every ready actor
        self.lost = 0                   # actors that died during runs
        self.problem = ""               # why the last actor given up on could not detect

    @property
    def where(self) -> list[dict]:
        """Each ready actor's ``describe()``."""
        return list(self._actors.values())

    # --- actors ---

    def plan(self) -> tuple[int, dict, str, int | None]:
        """``(actors, Ray resources per actor, device, threads per actor)``."""
        if self.device != "cpu" and self.cluster.gpus >= 1:
            return self.wanted or self.cluster.gpus, {"num_gpus": 1, "num_cpus": 1}, "cuda", self.threads
        if self.device not in ("cpu", "auto"):
            raise InputError(None, "--device", f"{self.device}: the Ray cluster at {self.cluster.address} "
                                               "has no GPU")
        biggest = max([int(n["cpus"]) for n in self.cluster.nodes] or [1])
        threads = max(1, min(self.threads or ACTOR_THREADS, biggest))
        count = self.wanted or max(1, sum(int(n["cpus"]) // threads for n in self.cluster.nodes))
        return count, {"num_cpus": threads}, "cpu", threads

    def _spawn(self):
        """A new actor, starting (not waited for)."""
        import ray

        _, resources, device, threads = self.plan()
        if self._weights is None:
            try:
                self._weights = ray.put(Path(self.checkpoint).read_bytes())
            except OSError as e:
                raise InputError(self.checkpoint, None, f"cannot be read ({e.strerror or e})") from None
        return ray.remote(**resources)(PhotoDetector).remote(self._weights, device, threads)

    def _drop(self, actor) -> None:
        """Forget ``actor`` and make sure it is gone (an actor Ray calls unavailable may still
        hold its GPU)."""
        import ray

        self._actors.pop(actor, None)
        try:
            ray.kill(actor)
        except Exception:   # already gone
            pass

    def _ready(self, actors: list, timeout: float) -> int:
        """Wait up to ``timeout`` for ``actors`` to report; the ready ones join, the rest are
        dropped. How many did not report in time."""
        import ray

        if not actors:
            return 0
        refs = {a.describe.remote(): a for a in actors}
        ready, late = ray.wait(list(refs), num_returns=len(refs), timeout=timeout)
        for ref in ready:
            try:
                self._actors[refs[ref]] = ray.get(ref)
            except ray.exceptions.RayActorError:
                self._drop(refs[ref])
        for ref in late:
            self._drop(refs[ref])
        return len(late)

    def start(self) -> list[dict]:
        """Top the actors up to the plan (live ones kept, dead ones dropped) and wait until each
        has loaded the weights; an InputError naming the node where one cannot, or where none
        starts in time."""
        count, resources = self.plan()[:2]
        kept = list(self._actors)
        self._actors = {}
        self._ready(kept, PING_S)
        new = [self._spawn() for _ in range(max(0, count - len(self._actors)))]
        late = self._ready(new, START_TIMEOUT_S) if new else 0
        for w in self.where:
            if w["problem"]:
                self.close()
                raise InputError(None, f"node {w['ip']} ({w['node']})", w["problem"])
        if late and not self._actors:
            raise InputError(None, "--ray", f"no detector actor started within {START_TIMEOUT_S:.0f} s on the "
                             f"cluster at {self.cluster.address} ({self.cluster.cpus} CPUs, {self.cluster.gpus} "
                             f"GPUs; each actor asks {resources})")
        return self.where

    def _unreadable(self, actor, paths) -> list[tuple[str, str]]:
        import ray

        return ray.get(actor.unreadable.remote(list(paths)))

    def check_photos(self, paths: list[str]) -> None:
        """An InputError naming the node and the photo, where a node that detects cannot read one."""
        import ray

        one_per_node = {}
        for actor, w in self._actors.items():
            one_per_node.setdefault(w["ip"], (actor, w))
        for ip, (actor, w) in one_per_node.items():
            try:
                bad = self._unreadable(actor, paths)
            except ray.exceptions.RayActorError:   # died since: the run goes on without it
                self._drop(actor)
                continue
            if bad:
                path, why = bad[0]
                more = f" (and {len(bad) - 1} more photos)" if len(bad) > 1 else ""
                raise InputError(path, f"node {ip} ({w['node']})",
                                 f"{why} there{more}: the photos must be at the same path on every node")

    def close(self) -> None:
        """Kill the actors (any photo they hold is dropped unanswered)."""
        for actor in list(self._actors):
            self._drop(actor)

    # --- photos ---

    def detect(self, paths, settings, cancelled: Callable[[], bool] = lambda: False) -> Iterator[dict]:
        """The worker protocol's events for ``paths`` (progress, then one result or error per photo,
        each with ``photo`` and ``path``), in the order they come. A cancel raises InterruptedError
        within ``POLL_S`` and kills the actors."""
        import ray

        paths = [os.fspath(p) for p in paths]
        self.start()
        self.check_photos(paths)
        nodes_checked = {w["ip"] for w in self.where}
        waiting = deque((p, 0) for p in paths)
        running: dict = {}                  # streaming generator -> (actor, path, tries)
        starting: dict = {}                 # describe() of a replacement -> (actor, when asked)
        idle = list(self._actors)
        budget = len(self._actors) * (self.retries + 1)   # replacements before the run gives up
        try:
            while waiting or running:
                if cancelled():
                    raise InterruptedError("detection cancelled")
                while idle and waiting:
                    actor, (path, tries) = idle.pop(), waiting.popleft()
                    running[actor.detect.options(num_returns="streaming").remote(path, settings)] = (actor, path, tries)
                if not running and not starting:
                    # Every actor is gone and none is coming: the rest cannot be detected.
                    why = f"no detector actor is left on the cluster at {self.cluster.address}" + \
                          (f" ({self.problem})" if self.problem else "")
                    while waiting:
                        path, tries = waiting.popleft()
                        yield {"type": "error", "code": "worker_lost", "tries": tries, "photo": Path(path).name,
                               "path": path, "message": f"{Path(path).name}: {why}"}
                    break
                ready, _ = ray.wait([*running, *starting], num_returns=1, timeout=POLL_S)
                for ref in ready:
                    if ref in starting:
                        actor = starting.pop(ref)[0]
                        if self._joined(actor, ref, paths, nodes_checked):
                            idle.append(actor)
                        continue
                    actor, path, tries = running[ref]
                    name = Path(path).name
                    try:
                        event = ray.get(next(ref))
                    except StopIteration:
                        event = {"type": "error", "code": "internal", "message": f"{name}: the actor gave no answer"}
                    except ray.exceptions.RayActorError as e:
                        del running[ref]
                        self.lost += 1
                        self._drop(actor)
                        self.problem = f"the last died: {_first_line(e)}"
                        if budget > 0:
                            budget -= 1
                            fresh = self._spawn()
                            starting[fresh.describe.remote()] = (fresh, time.monotonic())
                        if tries < self.retries:
                            waiting.appendleft((path, tries + 1))
                        else:
                            yield {"type": "error", "code": "worker_lost", "tries": tries + 1, "photo": name,
                                   "path": path, "message": f"{name}: its detector actor died on each of "
                                                            f"{tries + 1} tries ({_first_line(e)})"}
                        continue
                    if event["type"] != "progress":
                        del running[ref]
                        idle.append(actor)
                        event["tries"] = tries + 1
                    yield {**event, "photo": name, "path": path}
                # A replacement that cannot start (its node gone for good, the cluster full) is
                # given up on, so that a run never waits for it forever.
                for ref, (actor, asked) in list(starting.items()):
                    if time.monotonic() - asked > START_TIMEOUT_S:
                        del starting[ref]
                        self._drop(actor)
                        self.problem = f"a replacement did not start within {START_TIMEOUT_S:.0f} s"
        except BaseException:
            # A cancel, an error, or a caller that stopped reading: what the actors hold is dropped.
            self.close()
            raise
        finally:
            for actor, _ in starting.values():
                self._drop(actor)

    def _joined(self, actor, describe_ref, paths, nodes_checked: set) -> bool:
        """Whether a replacement that reported can detect: loaded, and on a node that reads the
        photos (checked once per node). One that cannot is dropped and its reason kept."""
        import ray

        try:
            where = ray.get(describe_ref)
            if where["problem"]:
                self.problem = f"node {where['ip']}: {where['problem']}"
            elif where["ip"] not in nodes_checked and (bad := self._unreadable(actor, paths)):
                self.problem = f"node {where['ip']} cannot read {bad[0][0]} ({bad[0][1]})"
            else:
                nodes_checked.add(where["ip"])
                self._actors[actor] = where
                return True
        except ray.exceptions.RayActorError as e:
            self.problem = f"a replacement died as it started: {_first_line(e)}"
        self._drop(actor)
        return False


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__
