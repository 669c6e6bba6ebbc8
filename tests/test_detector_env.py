"""The detector's environment (``core.detector_env``): its states, the checks made before a setup
writes anything, and the setup's steps run as processes: failures, cancel and the switch to a new
environment that leaves the previous one usable until then. The real install of PyTorch is
``test_detector_setup.py``'s."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from roadsign_addon.core import detector_env
from roadsign_addon.core.detector_env import (REQUIREMENTS, EnvSetup, SetupChoice, SetupError, Step, check_choice,
                                              current_env, env_status, explain_pip_failure, venv_python)


def fake_env(home: Path, name: str = "env-1", requirements=REQUIREMENTS, python=True, stamp=True) -> Path:
    """An environment as a finished setup leaves it (an empty file for its interpreter)."""
    env = home / name
    if python:
        venv_python(env).parent.mkdir(parents=True)
        venv_python(env).write_text("")
    if stamp:
        env.mkdir(parents=True, exist_ok=True)
        (env / detector_env.STAMP_NAME).write_text(json.dumps(
            {"format": detector_env.STAMP_FORMAT, "version": 1, "requirements": list(requirements),
             "device": "cpu", "extension_version": "0.0.9", "versions": {"torch": "2.14.1"}}))
    (home / detector_env.CURRENT_NAME).write_text(json.dumps({"env": name}))
    return env


def test_the_states_of_an_environment(tmp_path):
    assert env_status(tmp_path).state == "missing"
    assert env_status(tmp_path).message == ("no detector environment is set up; press Set Up Detector in the "
                                           "add-on preferences")
    env = fake_env(tmp_path, stamp=False)
    assert env_status(tmp_path).state == "broken" and str(env) in env_status(tmp_path).message
    fake_env(tmp_path, "env-2", requirements=("torch==2.1.0", "torchvision==0.16.0"))
    outdated = env_status(tmp_path)
    assert outdated.state == "outdated" and not outdated.ready and outdated.python == ""
    assert "set up by Road Signs 0.0.9 for torch==2.1.0, torchvision==0.16.0" in outdated.message
    assert "this version needs torch==2.14.1, torchvision==0.29.1" in outdated.message
    env = fake_env(tmp_path, "env-3")
    ready = env_status(tmp_path)
    assert ready.ready and ready.python == str(venv_python(env))
    assert ready.message == f"torch 2.14.1 on cpu in {env}"
    (tmp_path / detector_env.CURRENT_NAME).write_text('{"env": "../elsewhere"}')
    assert env_status(tmp_path).state == "missing"


def fake_python(tmp_path: Path, version: str) -> str:
    script = tmp_path / f"python{version}"
    script.write_text(f"#!/bin/sh\necho {version.replace('.', ' ')}\n")
    script.chmod(0o755)
    return str(script)


def choice(tmp_path: Path, **kw) -> SetupChoice:
    return SetupChoice(**{"home": tmp_path / "home", "base_python": sys.executable, **kw})


def test_bad_choices_are_refused_before_anything_is_written(tmp_path, monkeypatch):
    def refused(c: SetupChoice) -> str:
        with pytest.raises(SetupError) as caught:
            check_choice(c)
        assert not (tmp_path / "home").exists()
        return str(caught.value)

    assert refused(choice(tmp_path, base_python=str(tmp_path / "nope"))) == f"{tmp_path / 'nope'}: no such Python interpreter"
    old = fake_python(tmp_path, "3.10.12")
    assert refused(choice(tmp_path, base_python=old)) == f"{old}: Python 3.10.12: the detector needs Python 3.11 or newer"
    not_python = tmp_path / "tool"
    not_python.write_text("#!/bin/sh\necho hello\n")
    not_python.chmod(0o755)
    assert "not a Python interpreter" in refused(choice(tmp_path, base_python=str(not_python)))
    monkeypatch.setattr(detector_env, "nvidia_driver", lambda: None)
    assert refused(choice(tmp_path, device="cuda")).startswith("Device: CUDA was chosen but no NVIDIA driver")
    assert refused(choice(tmp_path, wheel_folder=str(tmp_path / "wheels"))).endswith("the wheel folder does not exist")
    (tmp_path / "wheels").mkdir()
    (tmp_path / "wheels" / "numpy-1.26.4-cp311-cp311-manylinux_2_17_x86_64.whl").write_bytes(b"")
    assert refused(choice(tmp_path, wheel_folder=str(tmp_path / "wheels"))) == (
        f"{tmp_path / 'wheels'}: holds no wheel of torch==2.14.1 (expected a file torch-2.14.1*.whl for Python "
        "3.11); download it there with pip download")
    assert refused(choice(tmp_path, online=False)).startswith("Wheel Folder: Blender's Allow Online Access is off")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10**12, 10**12 - 10**9, 10**9))
    assert refused(choice(tmp_path)).endswith("1.0 GB free, the detector's environment needs about 3 GB: free "
                                              "some space first")


def test_a_wheel_folder_with_every_requirement_passes(tmp_path):
    wheels = tmp_path / "wheels"
    wheels.mkdir()
    for name in ("torch-2.14.1-cp311-cp311-manylinux_2_28_x86_64.whl", "torchvision-0.29.1-cp311-cp311-x.whl",
                 "numpy-1.26.4-cp311-cp311-x.whl"):
        (wheels / name).write_bytes(b"")
    opencv = tmp_path / "bundled"   # the extension's own wheels supply OpenCV
    opencv.mkdir()
    (opencv / "opencv_contrib_python_headless-4.11.0.86-cp37-abi3-x.whl").write_bytes(b"")
    check_choice(choice(tmp_path, wheel_folder=str(wheels), extra_wheels=str(opencv), online=False))
    steps = detector_env.setup_steps(choice(tmp_path, wheel_folder=str(wheels), extra_wheels=str(opencv)),
                                     tmp_path / "home" / "env-1")
    pip = steps[1].argv
    assert pip[pip.index("--no-index") + 2] == str(wheels) and str(opencv) in pip
    assert detector_env.CPU_INDEX not in pip and set(REQUIREMENTS) <= set(pip)
    online = detector_env.setup_steps(choice(tmp_path), tmp_path / "home" / "env-1")[1].argv
    assert "--no-index" not in online and (detector_env.CPU_INDEX in online) == (sys.platform != "darwin")


def test_pip_failures_are_explained_in_one_line(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    completed = subprocess.run([sys.executable, "-m", "pip", "install", "--dry-run", "--ignore-installed", "--no-index", "--find-links",
                                str(empty), "torch==2.14.1"], capture_output=True, text=True)
    assert completed.returncode != 0
    log = completed.stdout + completed.stderr
    assert explain_pip_failure(log, choice(tmp_path, wheel_folder=str(empty))) == (
        f"the wheel folder {empty} has no usable wheel of torch==2.14.1 for this Python")
    offline = ("WARNING: Retrying ... NewConnectionError('...: Failed to establish a new connection: [Errno -3] "
               "Temporary failure in name resolution')\nERROR: No matching distribution found for torch==2.14.1")
    assert explain_pip_failure(offline, choice(tmp_path)).startswith("cannot reach the package index for "
                                                                   "torch==2.14.1 (no network?)")
    full = "ERROR: Could not install packages due to an OSError: [Errno 28] No space left on device"
    assert explain_pip_failure(full, choice(tmp_path)) == ("the disk filled up while installing: free some space "
                                                           "and set up again")


def scripted_setup(tmp_path, monkeypatch, install: str) -> EnvSetup:
    """A setup whose steps are real processes: a venv without pip, ``install`` run by its Python
    in place of pip, and the import check printing the versions the real one would."""
    versions = {"python": [3, 11, 0], "torch": "2.14.1", "torchvision": "0.29.1", "numpy": "1.26.4",
                "opencv": "4.11.0", "cuda": False}

    def steps(c, env_dir):
        python = str(venv_python(env_dir))
        return [Step("creating", (sys.executable, "-m", "venv", "--without-pip", str(env_dir))),
                Step("installing", (python, "-c", install), pip=True),
                Step("checking", (python, "-c", f"print({json.dumps(json.dumps(versions))})"))]

    monkeypatch.setattr(detector_env, "setup_steps", steps)
    return EnvSetup(choice(tmp_path, extension_version="0.2.0"))


def test_a_setup_that_works_switches_to_the_new_environment_and_removes_the_old(tmp_path, monkeypatch):
    home = tmp_path / "home"
    home.mkdir()
    old = fake_env(home, "env-1", requirements=("torch==2.1.0",))
    setup = scripted_setup(tmp_path, monkeypatch, "print('Collecting torch==2.14.1'); print('Installing')")
    setup.start()
    events = []
    assert setup.wait(timeout=120, on_event=events.append) == "done"
    assert [e.text for e in events if e.kind == "step"] == ["creating", "installing", "checking"]
    assert [(e.step, e.steps) for e in events if e.kind == "step"] == [(1, 3), (2, 3), (3, 3)]
    assert "Collecting torch==2.14.1" in [e.text for e in events if e.kind == "line"]
    assert current_env(home) == home / "env-2" and not old.exists()
    status = env_status(home)
    assert status.ready and status.stamp["extension_version"] == "0.2.0"
    assert status.stamp["versions"]["torch"] == "2.14.1"
    log = (home / detector_env.LOG_NAME).read_text()
    assert "Collecting torch==2.14.1" in log and log.rstrip().endswith(f"done: {setup.message}")


def test_a_failed_or_cancelled_setup_keeps_the_environment_in_use(tmp_path, monkeypatch):
    home = tmp_path / "home"
    home.mkdir()
    working = fake_env(home, "env-1")
    failing = scripted_setup(tmp_path, monkeypatch,
                             "import sys; print('ERROR: No matching distribution found for torch==2.14.1'); sys.exit(1)")
    failing.start()
    assert failing.wait(timeout=120) == "failed"
    assert failing.message.startswith("installing failed: no wheel of torch==2.14.1 for this Python and platform")
    assert failing.message.endswith(f"(the full log: {home / detector_env.LOG_NAME})")
    assert current_env(home) == working and env_status(home).ready and not (home / "env-2").exists()

    slow = scripted_setup(tmp_path, monkeypatch, "import time; print('Downloading', flush=True); time.sleep(60)")
    slow.start()

    def cancel_when_downloading(event):
        return not (event.kind == "line" and event.text == "Downloading")

    assert slow.wait(timeout=100, on_event=cancel_when_downloading) == "cancelled"
    assert slow.message == "setup cancelled; the environment in use is unchanged"
    assert current_env(home) == working and env_status(home).ready and not list(home.glob("env-[2-9]"))


def served(folder: Path):
    """An HTTP server on this machine serving ``folder`` (a thread); its base URL."""
    import functools
    import http.server
    import threading

    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(folder))
    handler.log_message = lambda *a: None
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, f"http://127.0.0.1:{server.server_port}"


def test_the_default_weights_are_fetched_once_and_kept_only_when_they_are_the_extensions(tmp_path, monkeypatch):
    from roadsign_addon.core import default_weights

    site = tmp_path / "site"
    site.mkdir()
    weights = bytes(range(256)) * 40_000   # 10 MB: several progress lines
    (site / "default.pt").write_bytes(weights)
    (site / "other.pt").write_bytes(weights[:-1] + b"x")
    server, base = served(site)
    try:
        source = {"url": f"{base}/default.pt", "sha256": __import__("hashlib").sha256(weights).hexdigest(),
                  "bytes": len(weights)}
        home = tmp_path / "home"
        wrong = scripted_setup(tmp_path, monkeypatch, "print('installed')")
        # The real steps, with the weights step; the environment's own steps stay scripted.
        scripted = detector_env.setup_steps
        monkeypatch.setattr(detector_env, "setup_steps", lambda c, env: [
            *[s for s in original_steps(c, env) if s.weights], *scripted(c, env)])
        wrong.choice = choice(tmp_path, weights={**source, "url": f"{base}/other.pt"})
        wrong.start()
        assert wrong.wait(timeout=120) == "failed"
        assert wrong.message.startswith(f"the default weights fetched from {base}/other.pt are not the extension's "
                                        f"(SHA-256 ")
        assert list((home / "weights").iterdir()) == [] and current_env(home) is None

        gone = EnvSetup(choice(tmp_path, weights={**source, "url": f"{base}/missing.pt"}))
        gone.start()
        assert gone.wait(timeout=120) == "failed"
        assert gone.message.startswith(f"fetching the default weights failed: cannot fetch them from {base}/missing.pt "
                                       "(urllib.error.HTTPError: HTTP Error 404: File not found)")

        right = EnvSetup(choice(tmp_path, weights=source))
        right.start()
        events = []
        assert right.wait(timeout=120, on_event=events.append) == "done"
        fetched = default_weights.fetched_path(home, source)
        assert fetched.read_bytes() == weights and "fetched 4 of 10 MB" in [e.text for e in events]
        # Fetched once: the next setup has no weights step.
        assert not [s for s in original_steps(choice(tmp_path, weights=source), home / "env-9") if s.weights]
    finally:
        server.shutdown()

    # Offline: the wheel folder must hold a copy; the copy is what is fetched.
    wheels = tmp_path / "offline"
    wheels.mkdir()
    for name in ("torch-2.14.1-x.whl", "torchvision-0.29.1-x.whl", "numpy-1.26.4-x.whl",
                 "opencv_contrib_python_headless-4.11.0.86-x.whl"):
        (wheels / name).write_bytes(b"")
    with pytest.raises(SetupError, match=r"holds no copy of the default weights \(a file of 10240000 bytes with SHA-256"):
        check_choice(choice(tmp_path, weights=source, wheel_folder=str(wheels), online=False))
    (wheels / "roadsign-default.pt").write_bytes(weights)
    steps = original_steps(choice(tmp_path / "elsewhere", weights=source, wheel_folder=str(wheels)), tmp_path / "e")
    assert [s.argv[-2] for s in steps if s.weights] == [str(wheels / "roadsign-default.pt")]


original_steps = detector_env.setup_steps


def test_a_detector_for_a_ray_cluster_also_gets_ray(tmp_path):
    from roadsign_addon.core.detector_env import RAY_REQUIREMENT

    assert RAY_REQUIREMENT.startswith("ray==") and RAY_REQUIREMENT not in REQUIREMENTS
    plain = detector_env.setup_steps(choice(tmp_path), tmp_path / "home" / "env-1")
    cluster = detector_env.setup_steps(choice(tmp_path, cluster=True), tmp_path / "home" / "env-1")
    assert RAY_REQUIREMENT not in plain[1].argv and RAY_REQUIREMENT in cluster[1].argv
    assert "import ray" not in plain[-1].argv[-1] and cluster[-1].argv[-1].startswith("import ray; ")
    wheels = tmp_path / "wheels"
    wheels.mkdir()
    for name in ("torch-2.14.1-cp311-cp311-x.whl", "torchvision-0.29.1-cp311-cp311-x.whl",
                 "numpy-1.26.4-cp311-cp311-x.whl", "opencv_contrib_python_headless-4.11.0.86-cp37-abi3-x.whl"):
        (wheels / name).write_bytes(b"")
    check_choice(choice(tmp_path, wheel_folder=str(wheels)))
    with pytest.raises(SetupError, match=rf"holds no wheel of {RAY_REQUIREMENT}"):
        check_choice(choice(tmp_path, wheel_folder=str(wheels), cluster=True))
    # An environment set up with Ray is as ready as one without.
    (tmp_path / "home").mkdir()
    env = fake_env(tmp_path / "home", requirements=(*REQUIREMENTS, RAY_REQUIREMENT))
    assert env_status(tmp_path / "home").ready and env_status(tmp_path / "home").python == str(venv_python(env))
