"""The detector's own Python environment: what Set Up Detector builds and every run checks.

Blender's Python cannot host torch, so the detector worker runs in an environment of its own, a
venv under the extension's user folder (``home``)::

    home/
      current.json        {"env": "env-3"}: the environment in use, switched only once a new one works
      env-3/              a venv: torch, torchvision, numpy and OpenCV at this release's versions
        roadsign-env.json what it holds (see :func:`read_stamp`), written last
      setup.log           the last setup's full output

A new setup builds the next ``env-N`` beside the one in use and switches ``current.json`` to it
only when every step worked and the detector's imports load, so a failed, cancelled or
interrupted setup leaves the previous working environment in use. Each step is one process
(``python -m venv``, ``python -m pip install``, an import check), run by :class:`EnvSetup`
without blocking its caller: ``poll()`` returns what happened since, ``cancel()`` stops it.

An environment made for another set of requirements (an older release of the extension) is
``outdated``: it is not used until it is set up again, so an old torch never meets a newer
detector. Nothing here imports bpy or torch.
"""

from __future__ import annotations

import collections
import json
import os
import queue
import re
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from . import default_weights
from .errors import InputError
from .files import write_text_atomic

# What the detector's environment holds, at the versions this release is tested with. numpy is
# the one Blender ships (and OpenCV's wheels are built for); OpenCV decodes the photos exactly as
# the add-on does.
TORCH_REQUIREMENTS = ("torch==2.14.1", "torchvision==0.29.1")
NUMPY_REQUIREMENT = "numpy==1.26.4"
OPENCV_REQUIREMENT = "opencv-contrib-python-headless==4.11.0.86"
REQUIREMENTS = (*TORCH_REQUIREMENTS, NUMPY_REQUIREMENT, OPENCV_REQUIREMENT)
# For a detector that drives a Ray cluster (the cluster's nodes want the same release).
RAY_REQUIREMENT = "ray==2.61.0"
MIN_PYTHON = (3, 11)
DEVICES = ("cpu", "cuda")
# PyTorch's own index of CPU-only builds: on Linux and Windows a tenth of the CUDA build's size.
# pip takes it beside the configured indexes and falls back to those where it cannot reach it.
CPU_INDEX = "https://download.pytorch.org/whl/cpu"
# Free space a setup needs before it starts (a CPU build unpacks to about 1.5 GB; PyPI's Linux
# build, which brings CUDA's libraries, to 6.7 GB), with pip's temporary copies.
NEEDED_BYTES = {"cpu": 3_000_000_000, "cuda": 9_000_000_000}
STAMP_NAME = "roadsign-env.json"
CURRENT_NAME = "current.json"
LOG_NAME = "setup.log"
STAMP_FORMAT = "roadsign-detector-env"
STAMP_VERSION = 1
SETUP_HINT = "press Set Up Detector in the add-on preferences"

# The import check's program: the versions of what the worker imports, as one JSON line.
_IMPORT_CHECK = ("import json, sys, numpy, cv2, torch, torchvision; "
                 "print(json.dumps({'python': list(sys.version_info[:3]), 'torch': torch.__version__, "
                 "'torchvision': torchvision.__version__, 'numpy': numpy.__version__, "
                 "'opencv': cv2.__version__, 'cuda': torch.cuda.is_available()}))")


class SetupError(InputError):
    """The detector environment cannot be set up as chosen; the message says why and what to do."""

    def __reduce__(self):
        return (SetupError, (self.path, self.element, self.message))


def venv_python(env_dir: str | os.PathLike) -> Path:
    """The interpreter of the venv at ``env_dir``."""
    env_dir = Path(env_dir)
    return env_dir / "Scripts" / "python.exe" if sys.platform == "win32" else env_dir / "bin" / "python"


def current_env(home: str | os.PathLike) -> Path | None:
    """The environment ``current.json`` names, or None where there is none (never set up)."""
    try:
        name = json.loads((Path(home) / CURRENT_NAME).read_text(encoding="utf-8")).get("env")
    except (OSError, ValueError, AttributeError):
        return None
    if not isinstance(name, str) or not re.fullmatch(r"env-\d+", name):
        return None
    return Path(home) / name


def read_stamp(env_dir: str | os.PathLike) -> dict | None:
    """What a finished setup wrote into ``env_dir``: ``{"format", "version", "requirements",
    "device", "extension_version", "versions": {"python", "torch", ...}, "created"}``; None
    when absent or unreadable."""
    try:
        stamp = json.loads((Path(env_dir) / STAMP_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(stamp, dict) or stamp.get("format") != STAMP_FORMAT:
        return None
    return stamp


@dataclass(frozen=True)
class EnvStatus:
    """Where the detector environment under a home folder stands."""

    state: str                   # "missing" | "broken" | "outdated" | "ready"
    message: str                 # one line for the preferences and error messages
    python: str = ""             # the environment's interpreter when ready
    stamp: dict | None = None

    @property
    def ready(self) -> bool:
        return self.state == "ready"


def env_status(home: str | os.PathLike) -> EnvStatus:
    """The state of the environment in use under ``home``, from its files (nothing is started:
    Check Detector does that)."""
    env = current_env(home)
    if env is None:
        return EnvStatus("missing", f"no detector environment is set up; {SETUP_HINT}")
    python = venv_python(env)
    stamp = read_stamp(env)
    if stamp is None or not python.is_file():
        return EnvStatus("broken", f"the detector environment {env} is incomplete or damaged; {SETUP_HINT} again")
    if [r for r in stamp.get("requirements", []) if r != RAY_REQUIREMENT] != list(REQUIREMENTS):
        made_by = stamp.get("extension_version", "an older version")
        return EnvStatus("outdated", f"the detector environment was set up by Road Signs {made_by} for "
                                     f"{', '.join(stamp.get('requirements', [])) or 'other packages'}; this "
                                     f"version needs {', '.join(TORCH_REQUIREMENTS)}: {SETUP_HINT} again",
                         stamp=stamp)
    versions = stamp.get("versions", {})
    return EnvStatus("ready", f"torch {versions.get('torch', '?')} on {stamp.get('device', '?')} in {env}",
                     str(python), stamp)


# --- checks made before anything is written ---

def python_version(python: str | os.PathLike, timeout: float = 60.0) -> tuple[int, int, int]:
    """The version of the interpreter at ``python``; a SetupError when it is not one."""
    path = Path(python)
    if not path.is_file():
        raise SetupError(path, None, "no such Python interpreter")
    try:
        completed = subprocess.run([str(path), "-c", "import sys; print(*sys.version_info[:3])"],
                                   capture_output=True, text=True, timeout=timeout, env=_clean_env())
    except (OSError, subprocess.TimeoutExpired) as e:
        raise SetupError(path, None, f"cannot run it as Python ({e})") from None
    words = completed.stdout.split()
    if completed.returncode != 0 or len(words) != 3 or not all(w.isdigit() for w in words):
        raise SetupError(path, None, "not a Python interpreter (it did not report a version)")
    return tuple(int(w) for w in words)


def nvidia_driver() -> str | None:
    """The NVIDIA driver's version where one is installed, else None."""
    try:
        text = Path("/proc/driver/nvidia/version").read_text()
        found = re.search(r"Kernel Module\s+(\S+)", text)
        return found.group(1) if found else "installed"
    except OSError:
        pass
    smi = shutil.which("nvidia-smi")
    if smi is None:
        return None
    try:
        completed = subprocess.run([smi, "--query-gpu=driver_version", "--format=csv,noheader"],
                                   capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return None
    version = completed.stdout.strip().splitlines()
    return version[0] if completed.returncode == 0 and version else None


def _wheel_names(folder: Path) -> list[str]:
    return sorted(p.name.lower() for p in folder.glob("*.whl"))


@dataclass(frozen=True)
class SetupChoice:
    """What Set Up Detector was asked for."""

    home: Path                       # the extension's user folder for the detector
    base_python: str                 # the interpreter the venv is made from
    device: str = "cpu"              # "cpu" | "cuda"
    wheel_folder: str | None = None  # offline: install from this folder only
    extra_wheels: str | None = None  # more wheels to find (the extension's bundled OpenCV)
    online: bool = True              # whether the network may be used (Blender's Allow Online Access)
    extension_version: str = ""
    # Where the default weights come from when the extension was built without them
    # (``core.default_weights.weights_source``); None when they ride inside.
    weights: dict | None = None
    cluster: bool = False            # also Ray, for a detector that drives a cluster

    @property
    def requirements(self) -> tuple[str, ...]:
        return (*REQUIREMENTS, RAY_REQUIREMENT) if self.cluster else REQUIREMENTS


def check_choice(choice: SetupChoice) -> None:
    """Refuse, before anything is written, a setup that cannot work: one SetupError each."""
    if choice.device not in DEVICES:
        raise SetupError(None, "Device", f"{choice.device!r} is not one of {', '.join(DEVICES)}")
    version = python_version(choice.base_python)
    if version[:2] < MIN_PYTHON:
        raise SetupError(choice.base_python, None, f"Python {'.'.join(map(str, version))}: the detector needs "
                                                   f"Python {'.'.join(map(str, MIN_PYTHON))} or newer")
    if choice.device == "cuda" and nvidia_driver() is None:
        raise SetupError(None, "Device", "CUDA was chosen but no NVIDIA driver is installed on this machine "
                                         "(no /proc/driver/nvidia/version, no nvidia-smi); choose CPU")
    if choice.wheel_folder:
        folder = Path(choice.wheel_folder)
        if not folder.is_dir():
            raise SetupError(folder, None, "the wheel folder does not exist")
        names = _wheel_names(folder) + (_wheel_names(Path(choice.extra_wheels)) if choice.extra_wheels else [])
        for requirement in choice.requirements:
            name, _, pinned = requirement.partition("==")
            prefix = f"{re.sub(r'[-_.]+', '_', name)}-{pinned}".lower()
            if not any(n.startswith(prefix) for n in names):
                raise SetupError(folder, None, f"holds no wheel of {requirement} (expected a file "
                                               f"{prefix}*.whl for Python {version[0]}.{version[1]}); "
                                               "download it there with pip download")
        if choice.weights is not None and default_weights.local_copy(folder, choice.weights) is None:
            raise SetupError(folder, None, f"holds no copy of the default weights (a file of {choice.weights['bytes']} "
                                           f"bytes with SHA-256 {choice.weights['sha256']}): put default.pt there, "
                                           f"from {choice.weights['url']}")
    elif not choice.online:
        raise SetupError(None, "Wheel Folder", "Blender's Allow Online Access is off and no wheel folder is "
                                               "chosen: turn it on (Preferences > System > Network) or choose "
                                               "a folder holding the torch and torchvision wheels")
    existing = next(p for p in (choice.home, *choice.home.parents) if p.exists())
    free = shutil.disk_usage(existing).free
    needed = NEEDED_BYTES[choice.device]
    if free < needed:
        raise SetupError(choice.home, None, f"{free / 1e9:.1f} GB free, the detector's environment needs about "
                                            f"{needed / 1e9:.0f} GB: free some space first")


def next_env_dir(home: Path) -> Path:
    """A fresh ``env-N`` under ``home``, numbered after every one there."""
    numbers = [int(m.group(1)) for p in home.glob("env-*") if (m := re.fullmatch(r"env-(\d+)", p.name))]
    return home / f"env-{max(numbers, default=0) + 1}"


@dataclass(frozen=True)
class Step:
    label: str                       # what the user reads in the status bar
    argv: tuple[str, ...]
    pip: bool = False                # its failures are pip's, explained by explain_pip_failure
    weights: bool = False            # it fetches the default weights (checked when it ends)


def setup_steps(choice: SetupChoice, env_dir: Path) -> list[Step]:
    """The processes that build the environment at ``env_dir``, in order."""
    python = str(venv_python(env_dir))
    pip = [python, "-m", "pip", "--disable-pip-version-check", "install", "--progress-bar", "off"]
    sources: list[str] = []
    if choice.wheel_folder:
        sources += ["--no-index", "--find-links", str(choice.wheel_folder)]
    elif choice.device == "cpu" and sys.platform != "darwin":
        sources += ["--extra-index-url", CPU_INDEX]
    if choice.extra_wheels:
        sources += ["--find-links", str(choice.extra_wheels)]
    steps = [Step("creating the Python environment", (choice.base_python, "-m", "venv", str(env_dir)))]
    if choice.weights is not None and not default_weights.default_weights_fetched(choice.home, choice.weights):
        origin = (str(default_weights.local_copy(choice.wheel_folder, choice.weights)) if choice.wheel_folder
                  else choice.weights["url"])
        part = default_weights.fetched_path(choice.home, choice.weights).with_suffix(".part")
        steps.append(Step("fetching the default weights", (choice.base_python, "-c", default_weights.FETCH_PROGRAM,
                                                           origin, str(part)), weights=True))
    check = ("import ray; " if choice.cluster else "") + _IMPORT_CHECK
    return [*steps, Step("installing PyTorch (this takes minutes)", (*pip, *sources, *choice.requirements), pip=True),
            Step("checking the detector's imports", (python, "-c", check))]


def _clean_env() -> dict:
    # Blender's own PYTHONPATH / PYTHONHOME would point another interpreter at Blender's modules.
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONHOME", "PYTHONPATH", "PIP_REQUIRE_VIRTUALENV")}


def explain_pip_failure(log: str, choice: SetupChoice) -> str:
    """What a failed pip run's output means for the user, in one line."""
    # pip says "no matching distribution", or, where a constraint is in force too, that the
    # requirement and the constraint cannot both be met by what it found.
    missing = [a or b for a, b in re.findall(r"No matching distribution found for (\S+)|Cannot install (\S+) because", log)]
    if missing and choice.wheel_folder:
        return f"the wheel folder {choice.wheel_folder} has no usable wheel of {missing[-1]} for this Python"
    if re.search(r"NewConnectionError|Name or service not known|Network is unreachable|"
                 r"Temporary failure in name resolution|ConnectTimeout|ReadTimeout", log) and missing:
        return (f"cannot reach the package index for {missing[-1]} (no network?): connect, or choose a wheel "
                "folder holding the torch and torchvision wheels")
    if missing:
        return f"no wheel of {missing[-1]} for this Python and platform on the package index"
    if re.search(r"No space left on device|\[Errno 28\]", log):
        return "the disk filled up while installing: free some space and set up again"
    last = [line for line in log.splitlines() if line.strip()][-1:] or ["(no output)"]
    return f"pip failed: {last[0].strip()}"


@dataclass
class SetupEvent:
    kind: str                        # "step" | "line" | "done" | "failed" | "cancelled"
    text: str
    step: int = 0                    # 1-based step index
    steps: int = 0


@dataclass
class _Running:
    step: int
    proc: subprocess.Popen
    lines: collections.deque = field(default_factory=lambda: collections.deque(maxlen=400))


class EnvSetup:
    """One setup run: the steps of :func:`setup_steps` as subprocesses, one after the other.

    ``start()`` checks the choice (a SetupError before anything is written) and starts the
    first step; ``poll()`` returns the events since the last call and starts the next step when
    one ends; ``cancel()`` stops the running step. When every step worked the stamp is written
    and ``current.json`` switched to the new environment; otherwise the new folder is removed
    and the environment in use stays.
    """

    def __init__(self, choice: SetupChoice):
        self.choice = choice
        self.env_dir: Path | None = None
        self.steps: list[Step] = []
        self.state = "new"               # new | running | done | failed | cancelled
        self.message = ""
        self.versions: dict = {}
        self._running: _Running | None = None
        self._events: queue.Queue = queue.Queue()
        self._log = None
        self._cancel = False

    @property
    def log_path(self) -> Path:
        return self.choice.home / LOG_NAME

    def start(self) -> None:
        check_choice(self.choice)
        self.choice.home.mkdir(parents=True, exist_ok=True)
        (self.choice.home / "weights").mkdir(exist_ok=True)
        self.env_dir = next_env_dir(self.choice.home)
        self.steps = setup_steps(self.choice, self.env_dir)
        self._log = open(self.log_path, "w", encoding="utf-8")
        self._log.write(f"roadsign detector setup {time.strftime('%Y-%m-%d %H:%M:%S')}: {self.env_dir}\n")
        self.state = "running"
        self._start_step(0)

    def _start_step(self, k: int) -> None:
        step = self.steps[k]
        self._log.write(f"\n$ {' '.join(step.argv)}\n")
        self._log.flush()
        self._events.put(SetupEvent("step", step.label, k + 1, len(self.steps)))
        try:
            # A process group of its own, so that cancel stops what the step started too (venv
            # runs ensurepip in a child process).
            group = ({"creationflags": subprocess.CREATE_NEW_PROCESS_GROUP} if sys.platform == "win32"
                     else {"start_new_session": True})
            proc = subprocess.Popen(step.argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    env=_clean_env(), text=True, errors="replace", bufsize=1, **group)
        except OSError as e:
            self._finish("failed", f"{step.label}: cannot start {step.argv[0]} ({e.strerror})")
            return
        running = _Running(k, proc)
        self._running = running
        threading.Thread(target=self._read, args=(running,), daemon=True, name="roadsign-setup-out").start()

    def _read(self, running: _Running) -> None:
        for line in running.proc.stdout:
            line = line.rstrip("\n")
            running.lines.append(line)
            self._events.put(SetupEvent("line", line, running.step + 1, len(self.steps)))
        running.proc.stdout.close()

    def poll(self) -> list[SetupEvent]:
        """The events since the last call; advances to the next step when the running one ended."""
        events = []
        running = self._running
        if running is not None and running.proc.poll() is not None:
            # Let the reader drain what the process wrote before it ended.
            for _ in range(50):
                if running.proc.stdout.closed:
                    break
                time.sleep(0.01)
        while True:
            try:
                event = self._events.get_nowait()
            except queue.Empty:
                break
            if event.kind == "line" and self._log is not None:
                self._log.write(event.text + "\n")
            events.append(event)
        if running is not None and running.proc.poll() is not None and self.state == "running":
            self._step_ended(running)
            events.extend(self.poll())
        return events

    def _step_ended(self, running: _Running) -> None:
        self._running = None
        step = self.steps[running.step]
        output = "\n".join(running.lines)
        if self._cancel:
            self._finish("cancelled", "setup cancelled; the environment in use is unchanged")
            return
        if running.proc.returncode != 0:
            last = (output.strip().splitlines() or ["(no output)"])[-1]
            if step.weights:
                why = f"cannot fetch them from {step.argv[-2]} ({last})"
            else:
                why = explain_pip_failure(output, self.choice) if step.pip else last
            self._finish("failed", f"{step.label} failed: {why} (the full log: {self.log_path})")
            return
        if step.weights and not self._keep_weights(step):
            return
        if running.step + 1 < len(self.steps):
            self._start_step(running.step + 1)
            return
        try:
            self.versions = json.loads(output.strip().splitlines()[-1])
        except (ValueError, IndexError):
            self._finish("failed", f"the import check printed no versions (the full log: {self.log_path})")
            return
        self._commit()

    def _keep_weights(self, step: Step) -> bool:
        """Keep the fetched weights where they match what the extension expects; else fail."""
        origin, part = step.argv[-2], Path(step.argv[-1])
        wrong = default_weights.mismatch(part, self.choice.weights)
        if wrong is not None:
            part.unlink(missing_ok=True)
            self._finish("failed", f"the default weights fetched from {origin} are not the extension's ({wrong}); "
                                   "nothing was kept")
            return False
        os.replace(part, default_weights.fetched_path(self.choice.home, self.choice.weights))
        return True

    def _commit(self) -> None:
        stamp = {"format": STAMP_FORMAT, "version": STAMP_VERSION, "requirements": list(self.choice.requirements),
                 "device": self.choice.device, "extension_version": self.choice.extension_version,
                 "base_python": self.choice.base_python, "versions": self.versions,
                 "created": time.strftime("%Y-%m-%dT%H:%M:%S")}
        previous = current_env(self.choice.home)
        try:
            write_text_atomic(self.env_dir / STAMP_NAME, json.dumps(stamp, indent=1))
            write_text_atomic(self.choice.home / CURRENT_NAME, json.dumps({"env": self.env_dir.name}))
        except OSError as e:   # a full disk at the very end: the environment in use stays
            self._finish("failed", f"cannot write {e.filename} ({e.strerror}); the environment in use is unchanged")
            return
        if previous is not None and previous != self.env_dir:
            shutil.rmtree(previous, ignore_errors=True)
        self._finish("done", f"detector environment ready: torch {self.versions.get('torch')} "
                             f"({'CUDA available' if self.versions.get('cuda') else 'CPU'}) in {self.env_dir}")

    def _finish(self, state: str, message: str) -> None:
        self.state, self.message = state, message
        if state != "done" and self.env_dir is not None:
            shutil.rmtree(self.env_dir, ignore_errors=True)
            for part in (self.choice.home / "weights").glob("*.part"):
                part.unlink(missing_ok=True)
        if self._log is not None:
            self._log.write(f"\n{state}: {message}\n")
            self._log.close()
            self._log = None
        self._events.put(SetupEvent(state, message, len(self.steps), len(self.steps)))

    def cancel(self) -> None:
        """Stop the running step; the next ``poll()`` reports ``cancelled``."""
        self._cancel = True
        running = self._running
        if running is not None and running.proc.poll() is None:
            if sys.platform == "win32":
                running.proc.terminate()
            else:
                import signal

                try:
                    os.killpg(running.proc.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
            try:
                running.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                running.proc.kill()
                running.proc.wait()

    def wait(self, timeout: float | None = None, on_event=None) -> str:
        """Poll until the setup ends (headless use and tests); its final state."""
        end = None if timeout is None else time.monotonic() + timeout
        while self.state == "running":
            for event in self.poll():
                if on_event is not None and on_event(event) is False:
                    self.cancel()
            if end is not None and time.monotonic() > end:
                self.cancel()
            time.sleep(0.05)
        for event in self.poll():
            if on_event is not None:
                on_event(event)
        return self.state
