"""Reaching a Ray cluster for a city-scale run (``--ray auto|local|ADDRESS``).

``ADDRESS`` is a running cluster's ``host:port`` (what ``ray start --head`` prints; port 6379 by
default) or a Ray Client ``ray://host:port``; ``auto`` is the cluster ``RAY_ADDRESS`` names, else
the one last started on this machine; ``local`` starts a cluster of this machine alone (every
GPU and core of one big machine). Ray is imported only here and only when asked for: a run
without ``--ray`` never loads it.

The cluster's nodes run this package's code as shipped by the driver (the package folder is
sent with the job, without its weights, which go through the object store), so the nodes need
only a Python with the detector's libraries (torch, torchvision, numpy, OpenCV, SciPy, pyproj)
and the photos at the same path. Ray itself hangs for minutes on an address where nobody
answers, so the address is tried first with a plain connection that gives up in seconds.
"""

from __future__ import annotations

import os
import socket
from dataclasses import dataclass, field
from pathlib import Path

from .core.detector_env import RAY_REQUIREMENT
from .core.errors import InputError

CONNECT_TIMEOUT_S = 5.0
DEFAULT_PORT = 6379              # a head node's own port
CLIENT_PORT = 10001              # Ray Client's (ray://)
ACTOR_THREADS = 4                 # CPU threads per detector actor on nodes without a GPU
RAY_HELP = ("run on a Ray cluster: auto (RAY_ADDRESS, else the cluster last started here), local "
            "(a cluster of this machine alone) or the head node's HOST:PORT / ray://HOST:PORT")
PACKAGE_DIR = Path(__file__).resolve().parent
# Left out of the code sent to the nodes: weights travel through the object store, and
# caches are of no use there.
NOT_SHIPPED = ["detector/weights", "__pycache__", "*.pyc"]


@dataclass
class Cluster:
    """The cluster a run reached: its address and what its live nodes offer."""

    address: str
    nodes: list[dict] = field(default_factory=list)   # {"ip", "cpus", "gpus"}

    @property
    def cpus(self) -> int:
        return int(sum(n["cpus"] for n in self.nodes))

    @property
    def gpus(self) -> int:
        return int(sum(n["gpus"] for n in self.nodes))

    def describe(self) -> dict:
        return {"address": self.address, "nodes": len(self.nodes), "cpus": self.cpus, "gpus": self.gpus}


def import_ray():
    """The ``ray`` module, or an InputError saying how to get it."""
    try:
        import ray
    except ImportError as e:
        raise InputError(None, "--ray", f"Ray is not installed in this Python ({e}): install {RAY_REQUIREMENT} "
                                        "beside torch (the add-on's Set Up Detector does, once a Ray Cluster "
                                        "is set in its preferences)") from None
    return ray


def head_address(address: str) -> str:
    """``host:port`` (or ``ray://host:port``) of the cluster to join, or ``local`` to start one
    (``ray.init``'s own word for it: None would join a running cluster)."""
    address = (address or "").strip()
    if not address:
        raise InputError(None, "--ray", "no cluster address given (auto, local or HOST:PORT)")
    if address == "local":
        return "local"
    if address == "auto":
        found = os.environ.get("RAY_ADDRESS", "").strip()
        if not found:
            from ray._private.services import find_bootstrap_address

            found = find_bootstrap_address(None) or ""
        if not found:
            raise InputError(None, "--ray", "auto: no running Ray cluster found (RAY_ADDRESS is not set and "
                                            "no cluster was started here with `ray start --head`)")
        address = found
    return address


def check_reachable(address: str) -> None:
    """An InputError naming ``address`` unless something answers there within seconds."""
    scheme, _, rest = address.rpartition("://")
    host, _, port = rest.rpartition(":")
    if not host:
        host, port = rest, str(CLIENT_PORT if scheme == "ray" else DEFAULT_PORT)
    try:
        port_number = int(port)
    except ValueError:
        raise InputError(None, "--ray", f"{address!r}: expected HOST:PORT (port a number)") from None
    try:
        with socket.create_connection((host.strip("[]"), port_number), timeout=CONNECT_TIMEOUT_S):
            pass
    except OSError as e:
        why = "timed out" if isinstance(e, socket.timeout) else (e.strerror or str(e))
        raise InputError(None, "--ray", f"cannot reach the Ray cluster at {address} ({why}); is its head "
                                        "node started (`ray start --head`) and the port open?") from None


def worker_address(address: str, cluster: Cluster) -> str:
    """The address another process of this machine joins ``cluster`` by, which this one reached as
    ``address``: the one given, but for ``local``, which would start a cluster of its own."""
    return cluster.address if address.strip() == "local" else address


def connect(address: str, ship_code: bool = True) -> Cluster:
    """Join (or start, for ``local``) the cluster and describe it.

    A process already attached to a cluster (a test's or a benchmark's own ``ray.init``) keeps
    it. ``ship_code``: send this package's folder with the job, so that nodes without roadsign
    installed run the same code as the driver.
    """
    ray = import_ray()
    if not ray.is_initialized():
        head = head_address(address)
        if head != "local":
            check_reachable(head)
        runtime_env = ({"py_modules": [str(PACKAGE_DIR)], "excludes": NOT_SHIPPED} if ship_code else None)
        try:
            ray.init(address=head, include_dashboard=False, log_to_driver=False, runtime_env=runtime_env,
                     configure_logging=False)
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise InputError(None, "--ray", f"cannot join the Ray cluster at {head}: "
                                            f"{str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
    nodes = [{"ip": n["NodeManagerAddress"], "cpus": n["Resources"].get("CPU", 0.0),
              "gpus": n["Resources"].get("GPU", 0.0)} for n in ray.nodes() if n.get("Alive")]
    return Cluster(ray.get_runtime_context().gcs_address, nodes)


def add_arguments(parser, what: str, detects: bool = False) -> None:
    """``--ray`` for a subcommand fanning ``what`` out; with ``--ray-threads`` where it ``detects``."""
    parser.add_argument("--ray", metavar="auto|local|ADDRESS", help=f"{what} {RAY_HELP}")
    if detects:
        parser.add_argument("--ray-threads", type=_threads, metavar="N",
                            help=f"CPU threads of each detector actor on nodes without a GPU (default "
                                 f"{ACTOR_THREADS}, at most a node's cores)")


def _threads(text: str) -> int:
    import argparse

    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number of threads, at least 1, got {text!r}")
    return value
