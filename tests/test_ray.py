"""City scale on a Ray cluster: a local one of two CPUs started here detects the ci scene as the
single process does, survives a killed actor, resumes, locates by ground cells as tasks, and says
clearly what is wrong with a cluster it cannot use."""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import sys
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

from roadsign_addon.core.detection_store import file_key
from roadsign_addon.core.errors import InputError
from roadsign_addon.detector import inference
from roadsign_addon.detector.inference import TileSettings
from roadsign_addon.ray_cluster import Cluster, connect
from tests.truth_detector import save_truth_checkpoint

ROOT = Path(__file__).resolve().parents[1]
WHOLE_PHOTO = TileSettings(tile=2048, overlap=128)   # the truth detector sees whole photos only


@pytest.fixture(scope="module")
def _workers_import_this_checkout():
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("PYTHONPATH", str(ROOT))
        yield
    ray.shutdown()


@pytest.fixture
def cluster(_workers_import_this_checkout):
    """The address of the module's cluster (started again where a test before took it down)."""
    if not ray.is_initialized():
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    return ray.get_runtime_context().gcs_address


@pytest.fixture(scope="module")
def truth(tmp_path_factory, ci_scene):
    folder = tmp_path_factory.mktemp("ray-truth")
    save_truth_checkpoint(ci_scene, folder / "truth.pt")
    save_truth_checkpoint(ci_scene, folder / "slow.pt", seconds_per_tile=0.4)
    save_truth_checkpoint(ci_scene, folder / "deadly.pt", dies_on=("020_east.jpg",))
    return folder


def detect_args(ci_scene, checkpoint, out, store, *more):
    parser = argparse.ArgumentParser()
    inference.add_arguments(parser)
    return parser.parse_args(["--checkpoint", str(checkpoint), "--images", str(ci_scene / "photos"),
                              "--cameras", str(ci_scene / "cameras.xml"), "--out", str(out),
                              "--tile", "2048", "--overlap", "128", "--device", "cpu",
                              "--detections-dir", str(store), *more])


def photo_paths(ci_scene):
    return sorted(str(p) for p in (ci_scene / "photos").glob("*.jpg"))


@pytest.fixture(scope="module")
def local_det(truth, ci_scene, tmp_path_factory):
    folder = tmp_path_factory.mktemp("local-det")
    assert inference.run(detect_args(ci_scene, truth / "truth.pt", folder / "DET.json", folder / "store")) == 0
    return json.loads((folder / "DET.json").read_text())


def test_the_cluster_detects_the_ci_scene_as_one_process_does(cluster, truth, ci_scene, local_det, tmp_path):
    args = detect_args(ci_scene, truth / "truth.pt", tmp_path / "DET.json", tmp_path / "store",
                       "--ray", cluster, "--ray-threads", "1")
    assert inference.run(args) == 0
    assert json.loads((tmp_path / "DET.json").read_text()) == local_det
    assert sum(map(len, local_det["images"].values())) > 20 and len(local_det["images"]) == 27
    assert len(list((tmp_path / "store").rglob("*.json"))) == 27   # every photo kept as it came


def test_a_resumed_run_on_the_cluster_detects_only_the_missing_photos(cluster, truth, ci_scene, local_det,
                                                                     tmp_path, capsys):
    store = tmp_path / "store"
    assert inference.run(detect_args(ci_scene, truth / "truth.pt", tmp_path / "first.json", store)) == 0
    kept = sorted(store.rglob("*.json"))
    for gone in kept[:5]:           # as if the first run had stopped before these
        gone.unlink()
    before = {p: p.stat().st_mtime_ns for p in kept[5:]}
    capsys.readouterr()
    args = detect_args(ci_scene, truth / "truth.pt", tmp_path / "DET.json", store, "--resume",
                       "--ray", cluster, "--ray-threads", "1")
    assert inference.run(args) == 0
    assert "(5 detected, 22 kept)" in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in kept[5:]} == before
    assert all(p.is_file() for p in kept[:5])
    assert json.loads((tmp_path / "DET.json").read_text()) == local_det


def _answers(events):
    results = [e for e in events if e["type"] != "progress"]
    return {Path(e["path"]).name: e for e in results}, results


def test_a_photo_whose_actor_is_killed_mid_photo_is_detected_again_once(cluster, truth, ci_scene, local_det):
    from roadsign_addon.detector.fan_out import ClusterDetector

    fanned = ClusterDetector(connect(cluster), truth / "slow.pt", "cpu", threads=1)
    paths = photo_paths(ci_scene)[:6]
    events, killed = [], None
    try:
        for event in fanned.detect(paths, WHOLE_PHOTO):
            events.append(event)
            if killed is None and event["type"] == "progress" and event["photo"] == "013_north.jpg":
                killed = event["actor"]["pid"]
                os.kill(killed, signal.SIGKILL)
    finally:
        fanned.close()
    answers, results = _answers(events)
    assert killed is not None and fanned.lost == 1
    assert len(results) == len(paths) and all(e["type"] == "result" for e in results)   # each photo once
    assert answers["013_north.jpg"]["tries"] == 2 and answers["013_north.jpg"]["actor"]["pid"] != killed
    for name, event in answers.items():
        assert event["detections"] == local_det["images"][f"photos/{name}"], name
        assert event["photo_key"] == file_key(ci_scene / "photos" / name)   # hashed on the node


def test_a_photo_that_kills_every_actor_is_reported_and_the_others_are_detected(cluster, truth, ci_scene,
                                                                                local_det):
    from roadsign_addon.detector.fan_out import ClusterDetector

    fanned = ClusterDetector(connect(cluster), truth / "deadly.pt", "cpu", threads=1, retries=1)
    paths = photo_paths(ci_scene)[:8]
    assert any(p.endswith("020_east.jpg") for p in paths)
    try:
        answers, results = _answers(list(fanned.detect(paths, WHOLE_PHOTO)))
    finally:
        fanned.close()
    assert len(results) == 8 and fanned.lost == 2
    lost = answers.pop("020_east.jpg")
    assert lost["type"] == "error" and lost["code"] == "worker_lost" and lost["tries"] == 2
    assert "died on each of 2 tries" in lost["message"]
    assert {n: e["detections"] for n, e in answers.items()} == \
        {n: local_det["images"][f"photos/{n}"] for n in answers}


def test_a_cancel_kills_the_actors_and_the_next_run_starts_new_ones(cluster, truth, ci_scene, local_det):
    from roadsign_addon.detector.fan_out import ClusterDetector

    fanned = ClusterDetector(connect(cluster), truth / "slow.pt", "cpu", threads=1)
    pids, results = set(), 0
    with pytest.raises(InterruptedError):
        for event in fanned.detect(photo_paths(ci_scene), WHOLE_PHOTO, cancelled=lambda: results >= 3):
            if event["type"] == "progress":
                pids.add(event["actor"]["pid"])
            else:
                results += 1
    assert len(pids) == 2 and results == 3 and fanned.where == []
    end = time.monotonic() + 20.0
    while time.monotonic() < end and any(_alive(pid) for pid in pids):
        time.sleep(0.2)
    assert not any(_alive(pid) for pid in pids)
    try:
        answers, results = _answers(list(fanned.detect(photo_paths(ci_scene)[:3], WHOLE_PHOTO)))
    finally:
        fanned.close()
    assert len(results) == 3 and {e["actor"]["pid"] for e in results}.isdisjoint(pids)
    assert {n: e["detections"] for n, e in answers.items()} == {n: local_det["images"][f"photos/{n}"] for n in answers}


def test_when_no_actor_can_start_again_every_photo_left_is_reported_and_the_run_ends(cluster, truth, ci_scene,
                                                                                       monkeypatch):
    from roadsign_addon.detector import fan_out

    fanned = fan_out.ClusterDetector(connect(cluster), truth / "slow.pt", "cpu", threads=1)
    fanned.start()
    count, _, device, threads = fanned.plan()
    # From now on an actor asks more than the cluster has: no replacement can ever be placed.
    monkeypatch.setattr(fanned, "plan", lambda: (count, {"num_cpus": 64}, device, threads))
    monkeypatch.setattr(fan_out, "START_TIMEOUT_S", 2.0)
    paths, killed, events = photo_paths(ci_scene)[:6], set(), []
    try:
        for event in fanned.detect(paths, WHOLE_PHOTO):
            events.append(event)
            if event["type"] == "progress" and event["actor"]["pid"] not in killed:
                killed.add(event["actor"]["pid"])
                os.kill(event["actor"]["pid"], signal.SIGKILL)
    finally:
        fanned.close()
    answers, results = _answers(events)
    assert len(killed) == 2 and len(results) == 6 and sorted(answers) == sorted(Path(p).name for p in paths)
    assert all(e["type"] == "error" and e["code"] == "worker_lost" for e in results)
    assert "no detector actor is left on the cluster" in results[-1]["message"]
    assert "a replacement did not start within 2 s" in results[-1]["message"]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}/stat").is_file() and Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"


def test_embed_through_the_worker_on_the_cluster_locates_what_one_process_does(cluster, truth, ci_scene,
                                                                              tmp_path):
    from roadsign_addon.core.embed import EmbedJob, EmbedSettings

    def job(**more):
        return EmbedJob(ci_scene / "photos", ci_scene / "cameras.xml", sys.executable, str(truth / "truth.pt"),
                        ci_scene / "mesh", EmbedSettings(tile=2048, device="cpu"),
                        store_dir=tmp_path / ("cluster" if more else "here"), **more)

    from roadsign_addon.cell_tasks import locate_cells_on_ray

    here = job()
    here.run()
    there = job(ray=cluster, ray_threads=1)
    there.run()
    assert there.worker is None and there.counts["detected"] == 27 and there.cluster["actors"] == 2
    assert there.inventory.to_json() == here.inventory.to_json() and len(here.inventory.signs) == 8
    # As `roadsign embed --ray` runs it: the signs located by ground cells as the cluster's tasks.
    cells_done = []

    def on_ray(poses, photos_dir, parts, settings):
        for index, part in locate_cells_on_ray(poses, photos_dir, parts, settings):
            cells_done.append(index)
            yield index, part

    by_cells = job(ray=cluster, ray_threads=1, locate_cells=on_ray)
    by_cells.run()
    assert by_cells.counts["kept"] == 27   # the run before kept every photo in the same store
    assert len(cells_done) > 1 and sorted(cells_done) == list(range(len(cells_done)))
    assert _rounded(by_cells.inventory.to_json()) == _rounded(here.inventory.to_json())


def test_roadsign_embed_on_the_cluster_places_the_signs_and_names_the_cluster(cluster, truth, ci_scene, tmp_path):
    import subprocess

    pytest.importorskip("bpy")
    from roadsign_addon.core import templates as catalogue

    if not catalogue.TEMPLATES_BLEND.is_file():
        pytest.skip("templates.blend has not been built")
    out = tmp_path / "out" / "city-signs.blend"
    out.parent.mkdir()
    done = subprocess.run([sys.executable, "-m", "roadsign_addon.cli", "embed", "--images", str(ci_scene / "photos"),
                           "--cameras", str(ci_scene / "cameras.xml"), "--tiles", str(ci_scene / "mesh"),
                           "--checkpoint", str(truth / "truth.pt"), "--python", sys.executable, "--tile", "2048",
                           "--device", "cpu", "--detections-dir", str(tmp_path / "store"), "--out", str(out),
                           "--inventory", str(tmp_path / "signs.json"), "--ray", cluster, "--ray-threads", "1"],
                          capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads(out.with_name("city-signs.summary.json").read_text())
    assert summary["status"] == "ok" and summary["placed"] == 8 and summary["photos"]["detected"] == 27
    assert summary["cluster"]["address"] == cluster and summary["cluster"]["actors"] == 2


def test_check_detector_checks_the_cluster_and_its_result_holds_for_that_cluster_only(cluster, truth, tmp_path):
    from roadsign_addon.core.detector_check import check_detector, last_check, save_check

    result = check_detector(sys.executable, str(truth / "truth.pt"), "cpu", tile=256, ray=cluster, ray_threads=1)
    assert result.device == "ray" and result.cluster["actors"] == 2 and result.cluster["devices"] == ["cpu"]
    assert result.summary().startswith(f"Ray cluster at {cluster}: 2 actors on cpu, 1 nodes, 2 CPUs, 0 GPUs, ")
    save_check(tmp_path, result, "1.0", cluster)
    assert last_check(tmp_path, sys.executable, str(truth / "truth.pt"), "1.0", cluster)["cluster"]["actors"] == 2
    assert last_check(tmp_path, sys.executable, str(truth / "truth.pt"), "1.0") is None   # not checked without it


def test_sharded_localisation_on_the_cluster_equals_one_process(cluster, ci_scene, tmp_path, monkeypatch):
    from roadsign_addon import cell_tasks
    from roadsign_addon.cli import main
    from roadsign_addon.core.detections import write_detections
    from roadsign_addon.core.poses import read_poses
    from training.bench.localization import stand_in_detections

    truth = json.loads((ci_scene / "ground_truth.json").read_text())
    poses = read_poses(ci_scene / "cameras.xml", photos_dir=ci_scene / "photos")
    dets, _ = stand_in_detections(truth, poses, jitter_px=2.0, drop=0.05, seed=0)
    write_detections(tmp_path / "DET.json", dets)
    common = ["locate", "--cameras", str(ci_scene / "cameras.xml"), "--images", str(ci_scene / "photos"),
              "--detections", str(tmp_path / "DET.json"), "--mesh", str(ci_scene / "mesh")]
    assert main([*common, "--out", str(tmp_path / "whole.json")]) == 0
    cells_done, on_ray = [], cell_tasks.locate_cells_on_ray

    def counted(*args):
        for index, part in on_ray(*args):
            cells_done.append(index)
            yield index, part

    monkeypatch.setattr(cell_tasks, "locate_cells_on_ray", counted)
    assert main([*common, "--out", str(tmp_path / "cells.json"), "--cells", "8", "--ray", cluster]) == 0
    assert len(cells_done) == 42   # the ci scene's 8 m cells, each a task
    whole, cells = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("whole", "cells"))
    assert len(whole["signs"]) == 8
    assert _rounded(cells["signs"]) == _rounded(whole["signs"])
    assert sorted(map(json.dumps, cells["unlocated"])) == sorted(map(json.dumps, whole["unlocated"]))


def _rounded(value):
    """Floats to 9 decimals: cells locate each sign from the same views, summed in another order."""
    if isinstance(value, float):
        return round(value, 9)
    if isinstance(value, list):
        return [_rounded(v) for v in value]
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    return value


def test_without_ray_nothing_imports_it(truth, ci_scene, tmp_path):
    import subprocess

    argv = ["detect", "--checkpoint", str(truth / "truth.pt"), "--images", str(ci_scene / "photos"), "--tile", "2048",
            "--device", "cpu", "--detections-dir", str(tmp_path / "store"), "--out", str(tmp_path / "DET.json")]
    code = ("import sys\n"
            "from roadsign_addon.cli import main\n"
            f"rc = main({argv!r})\n"
            "import roadsign_addon.detector.worker, roadsign_addon.cell_tasks, roadsign_addon.batch\n"
            "print(rc, 'ray' in sys.modules)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.splitlines()[-1] == "0 False"


def test_bench_scale_times_each_setting_on_the_same_photos_with_the_same_answers(cluster, truth, tmp_path):
    from training.bench import scale

    parser = argparse.ArgumentParser()
    scale.add_arguments(parser)
    args = parser.parse_args(["--photos", "3", "--large", "0", "--checkpoint", str(truth / "truth.pt"),
                              "--tile", "2048", "--out", str(tmp_path / "scale.json")])
    assert scale.run(args) == 0
    result = json.loads((tmp_path / "scale.json").read_text())
    runs = result["runs"]
    assert [r["setting"] for r in runs] == ["single process", "Ray, 1 worker", "Ray, 2 workers"]
    assert result["tiles"] == 3 and runs[1]["same_detections"] and runs[2]["same_detections"]
    assert [len(r["peak_memory_mb"]) for r in runs] == [1, 1, 2]
    assert all(m > 100 for r in runs for m in r["peak_memory_mb"])   # torch and the model, at least


# --- bad input ---

def test_an_address_where_nobody_answers_is_named_within_seconds(truth, ci_scene, tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]       # free once closed: nothing listens there
    ray.shutdown()   # connect() keeps a cluster this process is attached to
    args = detect_args(ci_scene, truth / "truth.pt", tmp_path / "DET.json", tmp_path / "store",
                       "--ray", f"127.0.0.1:{port}")
    with pytest.raises(InputError, match=rf"--ray: cannot reach the Ray cluster at 127\.0\.0\.1:{port} "):
        inference.run(args)
    assert not (tmp_path / "DET.json").exists() and not ray.is_initialized()
    with pytest.raises(InputError, match="expected HOST:PORT"):
        connect("127.0.0.1:port")


def test_a_node_that_cannot_read_a_photo_is_named_before_any_photo_is_detected(cluster, truth, ci_scene):
    from roadsign_addon.detector.fan_out import ClusterDetector

    fanned = ClusterDetector(connect(cluster), truth / "truth.pt", "cpu", threads=1)
    paths = photo_paths(ci_scene)[:3] + ["/nowhere/on/the/nodes/100_north.jpg"]
    try:
        events = fanned.detect(paths, WHOLE_PHOTO)
        with pytest.raises(InputError) as e:
            next(events)
    finally:
        fanned.close()
    assert e.value.path == paths[-1] and e.value.element.startswith("node ")
    assert "no such file there" in e.value.message and "same path on every node" in e.value.message


def test_a_cluster_whose_nodes_lack_torch_is_named_before_any_photo(_workers_import_this_checkout, truth,
                                                                   tmp_path, monkeypatch):
    from roadsign_addon.detector.fan_out import ClusterDetector

    no_torch = tmp_path / "no-torch" / "torch"
    no_torch.mkdir(parents=True)
    (no_torch / "__init__.py").write_text("raise ImportError('torch is not installed on this node')\n")
    ray.shutdown()
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(no_torch.parent), str(ROOT)]))
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        fanned = ClusterDetector(connect("auto"), truth / "truth.pt", "cpu", threads=1)
        with pytest.raises(InputError) as e:
            fanned.start()
    finally:
        ray.shutdown()   # the next test that wants a cluster starts one whose nodes have torch
    assert e.value.element.startswith("node ")
    assert e.value.message.startswith("torch cannot be imported there (torch is not installed on this node)")


def test_the_plan_gives_one_actor_per_gpu_else_per_threads():
    from roadsign_addon.detector.fan_out import ClusterDetector

    two_cpu_nodes = Cluster("x:1", [{"ip": "a", "cpus": 8, "gpus": 0}, {"ip": "b", "cpus": 6, "gpus": 0}])
    assert ClusterDetector(two_cpu_nodes, "w.pt", threads=4).plan() == (2 + 1, {"num_cpus": 4}, "cpu", 4)
    assert ClusterDetector(two_cpu_nodes, "w.pt", threads=16).plan() == (1 + 0, {"num_cpus": 8}, "cpu", 8)
    gpus = Cluster("x:1", [{"ip": "a", "cpus": 32, "gpus": 4}])
    assert ClusterDetector(gpus, "w.pt").plan()[:3] == (4, {"num_gpus": 1, "num_cpus": 1}, "cuda")
    assert ClusterDetector(gpus, "w.pt", device="cpu").plan()[:2] == (8, {"num_cpus": 4})
    with pytest.raises(InputError, match="has no GPU"):
        ClusterDetector(two_cpu_nodes, "w.pt", device="cuda").plan()
