"""Executors (geocond_core.executors): local and Ray build the same table bytes, resumable shards,
the scene-folder evaluation per tuple on Ray, the CLI options, job errors.

Ray runs as a private local instance: 2 CPUs, bound to 127.0.0.1, no dashboard, usage statistics
off (nothing leaves the host)."""

from __future__ import annotations

import json
import os
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

from geocond_core.executors import (JobError, LocalExecutor, RayExecutor, TaskResources, backbone_resources,
                                    make_executor)
from geocond_core.pairtable import COLUMNS
from geocond_core.data.table_builder import BuildConfig, build_table, scene_folder_table

# Two tiny scenes (train / val / test needs 3; the splits of 2 are train and test): each a couple of
# seconds of rendering, 3 backbone passes per tuple, BA and teachers.
TINY = BuildConfig(families=("object",), scenes=2, frames_per_scene=4, tuple_size=3, tuples_per_scene=2,
                   orbit_permutations=2, width=160, height=120, seed=11)


@pytest.fixture(scope="module")
def ray_executor():
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    ex = RayExecutor(address=None, workers=2)
    yield ex
    ex.close()


def _table_bytes(folder: Path) -> dict[str, bytes]:
    """meta.json, every shard file and every array in it (the .npy members of the .npz files)."""
    out = {"meta.json": (folder / "meta.json").read_bytes()}
    for shard in sorted((folder / "shards").glob("*.npz")):
        out[shard.name] = shard.read_bytes()
        with zipfile.ZipFile(shard) as z:
            for name in sorted(z.namelist()):
                out[f"{shard.name}/{name}"] = z.read(name)
    return out


def _same_folder_name(tmp: Path, sub: str) -> Path:
    # meta.json records the folder's name: build both tables in folders of the same name
    return tmp / sub / "tiny"


def test_private_ray_instance_stays_on_loopback(ray_executor: RayExecutor):
    import ray

    res = ray_executor.resources()
    assert res["CPU"] == 2.0 and res.get("GPU", 0) == 0
    nodes = ray.nodes()
    assert len(nodes) == 1 and nodes[0]["NodeManagerAddress"] == "127.0.0.1"
    # every server socket of the instance (GCS, raylet, agents, workers: children of this process)
    import psutil

    listening = [c.laddr.ip for proc in psutil.Process().children(recursive=True)
                 for c in _connections(proc) if c.status == psutil.CONN_LISTEN]
    assert listening and all(ip in ("127.0.0.1", "::ffff:127.0.0.1") for ip in listening), listening
    assert os.environ["RAY_USAGE_STATS_ENABLED"] == "0"
    # workers at the driver's priority (as the local pool's processes), not Ray's 15 levels lower
    assert ray_executor.map(os.nice, [0, 0]) == [os.nice(0)] * 2
    assert "127.0.0.1" in ray_executor.describe() or "local instance" in ray_executor.describe()


def _connections(proc):
    import psutil

    try:
        return proc.net_connections(kind="inet")
    except (psutil.NoSuchProcess, psutil.AccessDenied):
        return []


def test_local_and_ray_build_the_same_table_bytes_and_resume(tmp_path: Path, ray_executor: RayExecutor):
    local = _same_folder_name(tmp_path, "local")
    build_table(local, TINY, workers=1, progress=False)
    remote = _same_folder_name(tmp_path, "ray")
    table = build_table(remote, TINY, progress=False, executor=ray_executor)
    assert len(table) == 2 * 2 * 3 and set(COLUMNS) <= set(table.columns)
    ref = _table_bytes(local)
    assert len(ref) >= 1 + 2 * (1 + len(COLUMNS))  # meta.json, 2 shards and their arrays
    assert _table_bytes(remote) == ref

    # resumable: an interrupted local build (one shard missing, a torn temp file) is completed by
    # Ray to the same bytes; the shard already there is not rewritten
    part = tmp_path / "resume" / "tiny"
    shutil.copytree(local, part)
    shards = sorted((part / "shards").glob("*.npz"))
    shards[0].unlink()
    (part / "shards" / ".x.npz.999.tmp").write_bytes(b"torn")
    kept = shards[1].stat().st_mtime_ns
    build_table(part, TINY, progress=False, executor=ray_executor)
    assert shards[1].stat().st_mtime_ns == kept
    assert _table_bytes(part) == ref


def test_scene_folder_evaluation_per_tuple_on_ray(tmp_path: Path, ray_executor: RayExecutor):
    from geocond_core.cli import main
    from geocond_core.data.scene_folder import load_scene_folder

    scene = tmp_path / "scene"
    assert main(["render", str(scene), "--family", "object", "--frames", "4", "--trajectory", "orbit",
                 "--seed", "2", "--width", "160", "--height", "120"]) == 0
    folder = load_scene_folder(scene)
    a = scene_folder_table(folder, tuple_size=3, orbit_permutations=2)
    b = scene_folder_table(folder, tuple_size=3, orbit_permutations=2, executor=ray_executor)
    assert len(a) == len(b) == 2 * 3  # two windows of 3 frames
    for name in COLUMNS:
        x, y = a[name], b[name]
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert x.tobytes() == y.tobytes(), name


def _cli_error(argv: list[str], capsys: pytest.CaptureFixture) -> str:
    """Run the CLI expecting a refusal; returns its message (a SystemExit's, or the error line)."""
    from geocond_core.cli import main

    try:
        rc = main(argv)
    except SystemExit as exc:
        rc, text = exc.code, str(exc.code)
    else:
        text = ""
    assert rc not in (0, None)
    return text + capsys.readouterr().err


def test_cli_options(tmp_path: Path, capsys: pytest.CaptureFixture):
    out = str(tmp_path / "t")
    assert "--executor ray only" in _cli_error(["dataset", "build", "--family", "object", "--scenes", "1",
                                               "--address", "auto", "--out", out, "--quiet"], capsys)
    assert "dask" in _cli_error(["dataset", "build", "--family", "object", "--executor", "dask", "--out", out], capsys)
    assert not (tmp_path / "t").exists()
    with pytest.raises(ValueError, match="executor"):
        make_executor("spark")


def test_map_order_results_and_job_errors(ray_executor: RayExecutor):
    import math

    # jobs are module-level functions importable on every worker (here: the standard library's)
    items = [0, 1, 4, 9, 16, 25]
    for ex in (LocalExecutor(1), LocalExecutor(2), ray_executor):
        assert ex.map(math.isqrt, items) == [0, 1, 2, 3, 4, 5]
        assert sorted(ex.map_unordered(math.isqrt, items)) == list(enumerate([0, 1, 2, 3, 4, 5]))
    with pytest.raises(ValueError, match="nonnegative"):
        LocalExecutor(2).map(math.isqrt, [1, 4, -1, 9])
    with pytest.raises(JobError, match="ray job 2 failed(.|\n)*nonnegative"):
        ray_executor.map(math.isqrt, [1, 4, -1, 9])


def test_backbone_resources():
    class Gpu:
        device = "cuda:0"

    class Cpu:
        device = "cpu"

    assert backbone_resources(None) == TaskResources(1.0, 0.0)
    assert backbone_resources(Cpu()) == TaskResources(1.0, 0.0)
    assert backbone_resources(Gpu()) == TaskResources(1.0, 1.0)
    with pytest.raises(ValueError):
        TaskResources(num_gpus=-1)
    with pytest.raises(ValueError):
        LocalExecutor(0)


_AFTER_THREADED_CV2 = """
import math, sys
import cv2, numpy as np
from geocond_core.executors import LocalExecutor
if __name__ == "__main__":
    cv2.setNumThreads(2)
    for _ in range(3):  # a multi-threaded OpenCV call in the parent starts OpenCV's thread pool
        cv2.resize(np.random.default_rng(0).random((2000, 2000), np.float32), (1000, 1000))
    with LocalExecutor(2) as ex:
        print(ex.map(math.isqrt, [0, 1, 4, 9, 16]))
"""


def test_the_local_pool_runs_after_a_multi_threaded_opencv_call_in_the_parent(tmp_path: Path):
    # with forked workers this hangs in every run: the workers' cv2.setNumThreads(1) waits on the
    # parent's OpenCV thread pool, which a forked child has without its threads (POOL_START_METHOD)
    import subprocess
    import sys

    script = tmp_path / "after_cv2.py"
    script.write_text(_AFTER_THREADED_CV2)
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[0, 1, 2, 3, 4]"
