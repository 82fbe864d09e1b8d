"""warp_accel.distributed on a LocalCluster of 2 worker processes: results bit-identical to a local
trace, a worker killed mid-run, resume, bad input; trace_split on the CPU device list."""

import logging
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

import warp_accel as wa
from warp_accel import rays as R
from warp_accel.scenes.procedural import make_scene

import distributed  # in the test extra: never skipped
import warp_accel.distributed as wd

FIELDS = ("t", "prim", "u", "v", "cost", "tests")
KIND = "bvh"


@pytest.fixture(scope="module")
def scene():
    return make_scene("room")


@pytest.fixture(scope="module")
def local(scene):
    return wa.build(scene, KIND)


@pytest.fixture(scope="module")
def client():
    # a small memory_limit so that the too-large-scene check can be met with a cheap scene
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                                       memory_limit="1.5GiB", silence_logs=logging.CRITICAL)
    c = distributed.Client(cluster)
    yield c
    c.close()
    cluster.close()


def local_view(accel, scene, v, fields=None):
    o, d = R.camera_rays(scene, v.width, v.height, eye=v.eye, target=v.target, up=v.up, fov=v.fov)
    return accel.trace(o, d, fields=fields)


def assert_same(got, ref, fields=FIELDS):
    assert getattr(got, "capped", 0) == getattr(ref, "capped", 0)  # a count, where this Hits has it
    for k in fields:
        a, b = np.asarray(getattr(got, k)), np.asarray(getattr(ref, k))
        assert a.dtype == b.dtype, k
        assert a.size == b.size and a.tobytes() == b.tobytes(), k  # bit for bit (NaN normals of misses too)


def npz_files(d):
    return sorted(f for f in os.listdir(d) if f.endswith(".npz"))


def wait_workers(client, n=2):
    client.wait_for_workers(n, timeout=60)
    while len(client.run(os.getpid)) < n:
        time.sleep(0.1)


# ---------------------------------------------------------------- results


def test_views_in_memory_identical_and_built_once(client, scene, local):
    views = wd.orbit_views(scene, 5, 48, 32) + [wd.View("inside", (1.0, 1.5, 0.5), (5.0, 1.0, 0.0), fov=75,
                                                        width=40, height=30)]
    run = wd.trace_views(client, scene, KIND, views, fields=("normal", "geom_id"), progress=False)
    assert sorted(run.results) == sorted(v.view_id for v in views)
    for v in views:
        got = run.results[v.view_id]
        assert got.t.shape == (v.height, v.width)
        assert_same(got, local_view(local, scene, v, fields=("normal", "geom_id")), FIELDS + ("normal", "geom_id"))
    again = wd.trace_views(client, scene, KIND, views[:2], progress=False)
    assert_same(again.results[views[0].view_id], run.results[views[0].view_id])
    # shipped once per run, built once per worker: the second run found the structure cached
    key = wd._prepare_ship(scene, KIND, None)[0].key
    stats = wd.worker_stats(client)
    assert len(stats) == 2
    for s in stats.values():
        assert sum(b["key"] == key for b in s["builds"]) == 1
    assert all(r["build_seconds"] == 0.0 for r in again.builds.values())


def test_views_written_deterministic_bytes_and_png(client, scene, local, tmp_path, capsys):
    views = wd.orbit_views(scene, 4, 40, 30)
    a, b = tmp_path / "a", tmp_path / "b"
    run = wd.trace_views(client, scene, KIND, views, out_dir=a, png=True, progress=True)
    assert "4 views to trace on 2 workers" in capsys.readouterr().err
    assert run.results is None and sorted(run.traced) == [v.view_id for v in views]
    wd.trace_views(client, scene, KIND, views, out_dir=b, progress=False, fsync=True)
    for v in views:
        hits, meta = wd.load_result(a / f"{v.view_id}.npz")
        assert meta["view"]["view_id"] == v.view_id and meta["run"]["kind"] == KIND
        assert_same(hits, local_view(local, scene, v))
        assert (a / f"{v.view_id}.png").stat().st_size > 0
        # the same view written by another task (other worker, other time) has the same bytes
        assert (a / f"{v.view_id}.npz").read_bytes() == (b / f"{v.view_id}.npz").read_bytes()


def test_batches_identical(client, scene, local, tmp_path):
    o, d = R.random_rays(scene, 3000, seed=1)
    rng = np.random.default_rng(0)
    tmax = rng.uniform(0.5, 20.0, 3000).astype(np.float32)
    batches = {"rand": (o, d), "short": (o.reshape(50, 60, 3), d.reshape(50, 60, 3), 0.0, tmax.reshape(50, 60)),
               "f64": (o[:100].astype(np.float64), d[:100].astype(np.float64))}
    run = wd.trace_batches(client, scene, KIND, batches, progress=False)
    assert_same(run.results["rand"], local.trace(o, d))
    assert run.results["short"].t.shape == (50, 60)
    o2, d2 = o.reshape(50, 60, 3), d.reshape(50, 60, 3)
    assert_same(run.results["short"], local.trace(o2, d2, 0.0, tmax.reshape(50, 60)))
    assert_same(run.results["f64"], local.trace(o[:100].astype(np.float64), d[:100].astype(np.float64)))
    shadow = wd.trace_batches(client, scene, KIND, [(o, d, 0.0, tmax)], out_dir=tmp_path, any_hit=True,
                              progress=False)
    hits, meta = wd.load_result(shadow.path(0))
    assert_same(hits, local.trace(o, d, 0.0, tmax, any_hit=True))
    assert meta["run"]["any_hit"] is True
    # a changed batch under the same id is another run's result, not mistaken for done
    with pytest.raises(ValueError, match="another run"):
        wd.trace_batches(client, scene, KIND, [(o, d)], out_dir=tmp_path, any_hit=True, progress=False)


def test_prebuilt_structure_shipped(client, scene, tmp_path):
    accel = wa.build(scene, "bvh", max_leaf_size=4)
    accel.save(tmp_path / "s.pkl")
    loaded = wa.load(tmp_path / "s.pkl")
    views = wd.orbit_views(scene, 3, 32, 24, prefix="p")
    run = wd.trace_views(client, loaded, None, views, progress=False)
    for v in views:
        assert_same(run.results[v.view_id], local_view(accel, scene, v))
    with pytest.raises(ValueError, match="kind"):
        wd.trace_views(client, loaded, "kdtree", views, progress=False)


# ---------------------------------------------------------------- faults and resume


@pytest.mark.parametrize("victims", ["one", "all"])
def test_worker_killed_mid_run(client, scene, local, tmp_path, victims):
    views = wd.orbit_views(scene, 30, 160, 120, prefix=f"k{victims}")
    wait_workers(client)
    pids = client.run(os.getpid)
    out = tmp_path / "out"
    out.mkdir()
    seen = {}

    def killer():  # SIGKILL a worker while it runs a view task, once a few views are written
        t0 = time.time()
        while time.time() - t0 < 60:
            if len(npz_files(out)) >= 3:
                busy = [w for w, keys in client.processing().items() if keys and w in pids]
                if busy:
                    seen.update(busy=busy, written=len(npz_files(out)))
                    for w in (busy[:1] if victims == "one" else list(pids)):
                        os.kill(pids[w], signal.SIGKILL)
                    return
            time.sleep(0.002)

    th = threading.Thread(target=killer)
    th.start()
    run = wd.trace_views(client, scene, KIND, views, out_dir=out, progress=False)
    th.join()
    assert seen and seen["written"] < len(views), "the kill did not land mid-run"
    assert sorted(run.traced + run.reused) == [v.view_id for v in views]
    assert npz_files(out) == [f"{v.view_id}.npz" for v in views]
    assert not [f for f in os.listdir(out) if f.startswith(".")], "temporary files left"
    for v in views:
        assert_same(wd.load_result(out / f"{v.view_id}.npz")[0], local_view(local, scene, v))
    wait_workers(client)
    new = set(client.run(os.getpid).values())
    assert not new & {pids[w] for w in (seen["busy"][:1] if victims == "one" else pids)}, "the worker was not restarted"


def test_resume_after_interruption(client, scene, local, tmp_path):
    views = wd.orbit_views(scene, 12, 64, 48, prefix="r")
    ids = [v.view_id for v in views]
    wait_workers(client)

    class Stop(Exception):
        pass

    def stop_after_4(done, total, item_id):
        if done == 4:
            raise Stop

    with pytest.raises(Stop):  # the client dies mid-run: in-flight tasks are cancelled
        wd.trace_views(client, scene, KIND, views, out_dir=tmp_path, progress=stop_after_4, window=4)
    while any(client.processing().values()):  # let tasks already running finish writing
        time.sleep(0.05)
    time.sleep(0.5)  # a cancelled task still runs to its end on its worker
    first = npz_files(tmp_path)
    assert 4 <= len(first) < len(views)
    stamps = {f: os.stat(tmp_path / f).st_mtime_ns for f in first}
    # a temporary file of a killed task, and foreign files
    (tmp_path / f".{ids[-1]}.0123456789ab.tmp.npz").write_bytes(b"half a file")
    (tmp_path / "notes.txt").write_text("not ours")
    (tmp_path / "other.npz").write_bytes(b"not ours")
    before = sum(s["views"] for s in wd.worker_stats(client).values())
    run = wd.trace_views(client, scene, KIND, views, out_dir=tmp_path, progress=False)
    ran = sum(s["views"] for s in wd.worker_stats(client).values()) - before
    assert sorted(run.skipped) == [f[:-4] for f in first]
    assert sorted(run.traced) == sorted(set(ids) - set(run.skipped)) and ran == len(run.traced)
    assert run.ignored == ["notes.txt", "other.npz"] and run.removed == [f".{ids[-1]}.0123456789ab.tmp.npz"]
    assert all(os.stat(tmp_path / f).st_mtime_ns == t for f, t in stamps.items()), "finished views rewritten"
    for v in views:
        assert_same(wd.load_result(tmp_path / f"{v.view_id}.npz")[0], local_view(local, scene, v))
    # complete: nothing runs
    again = wd.trace_views(client, scene, KIND, views, out_dir=tmp_path, progress=False)
    assert again.traced == [] and sorted(again.skipped) == ids
    assert sum(s["views"] for s in wd.worker_stats(client).values()) - before == ran
    with pytest.raises(FileExistsError, match="on_existing"):
        wd.trace_views(client, scene, KIND, views, out_dir=tmp_path, on_existing="error", progress=False)
    # a damaged file, and another view under the same id: errors naming them, nothing overwritten
    (tmp_path / f"{ids[0]}.npz").write_bytes(b"PK garbage")
    moved = [wd.View(ids[1], (9.0, 2.0, 1.0), views[1].target, views[1].up, width=64, height=48)] + views[2:]
    with pytest.raises(ValueError, match=rf"{ids[0]}\.npz cannot be read.*{ids[1]}\.npz holds a result of another "
                                         rf"run \(eye differ\)"):
        wd.trace_views(client, scene, KIND, views[:1] + moved, out_dir=tmp_path, progress=False)
    with pytest.raises(ValueError, match="another run .*kind"):
        wd.trace_views(client, scene, "brute_force", views[2:3], out_dir=tmp_path, progress=False)
    over = wd.trace_views(client, scene, KIND, views, out_dir=tmp_path, on_existing="overwrite", progress=False)
    assert sorted(over.traced) == ids
    assert_same(wd.load_result(tmp_path / f"{ids[0]}.npz")[0], local_view(local, scene, views[0]))


# ---------------------------------------------------------------- bad input


def test_unreachable_scheduler_and_closed_client(client, scene):
    views = wd.orbit_views(scene, 1, 8, 8)
    t0 = time.perf_counter()
    with pytest.raises(ConnectionError, match=r"tcp://127\.0\.0\.1:9"):
        wd.trace_views("tcp://127.0.0.1:9", scene, KIND, views, timeout=2, progress=False)
    assert time.perf_counter() - t0 < 15
    other = distributed.Client(client.scheduler.address, set_as_default=False)
    other.close()
    with pytest.raises(ConnectionError, match="status"):
        wd.trace_views(other, scene, KIND, views, progress=False)
    with pytest.raises(TypeError, match="Client"):
        wd.trace_views(object(), scene, KIND, views, progress=False)


def test_worker_without_warp(client, scene):
    wait_workers(client)
    victim = sorted(client.scheduler_info()["workers"])[0]

    def hide():  # as if warp-lang were not installed there: imports of warp fail
        import sys as s

        s.modules["_wa_test_warp"] = s.modules.get("warp")
        s.modules["warp"] = None

    def restore():
        import sys as s

        s.modules["warp"] = s.modules.pop("_wa_test_warp")

    client.run(hide, workers=[victim])
    try:
        with pytest.raises(RuntimeError, match=rf"worker {victim} cannot import warp-lang.*warp-accel\[distributed\]"):
            wd.trace_views(client, scene, KIND, wd.orbit_views(scene, 1, 8, 8), progress=False)
    finally:
        client.run(restore, workers=[victim])


def test_scene_too_large_for_worker_memory(client):
    n = 8_000_000  # about 1.5 GiB with the structure: over a 1.5 GiB worker's pause threshold
    big = wa.Scene(np.eye(3, dtype=np.float32), np.tile(np.arange(3, dtype=np.int32), (n, 1)))
    with pytest.raises(MemoryError, match=r"worker tcp://.*memory_limit 1536 MiB"):
        wd.trace_views(client, big, KIND, [wd.View("a", (0, 0, 5), (0, 0, 0), width=8, height=8)], progress=False)


def test_bad_views_batches_and_parameters(client, scene, tmp_path):
    v = wd.View("a", (0, 0, 5), (0, 0, 0), width=8, height=8)
    with pytest.raises(ValueError, match="duplicate view ids.*'a'"):
        wd.trace_views(client, scene, KIND, [v, v], progress=False)
    with pytest.raises(ValueError, match="duplicate view ids.*'1'"):
        wd.trace_views(client, scene, KIND, [wd.View(1, (0, 0, 5), (0, 0, 0)), wd.View("1", (0, 0, 4), (0, 0, 0))],
                       progress=False)
    with pytest.raises(ValueError, match="duplicate batch ids"):
        wd.trace_batches(client, scene, KIND, {1: (np.zeros((1, 3)), np.ones((1, 3))),
                                               "1": (np.zeros((1, 3)), np.ones((1, 3)))}, progress=False)
    for kw, msg in [(dict(fov=0), "fov"), (dict(width=0), "width"), (dict(target=(0, 0, 5)), "coincide"),
                    (dict(view_id="../x"), "file name"), (dict(eye=(np.nan, 0, 0)), "eye"),
                    (dict(up=(0, 0, 0)), "up")]:
        args = dict(view_id="a", eye=(0, 0, 5), target=(0, 0, 0))
        args.update(kw)
        with pytest.raises(ValueError, match=msg):
            wd.View(**args)
    o = np.zeros((4, 3), np.float32)
    for batch, err, msg in [((o, o[:2]), ValueError, "different shapes"), ((o.astype(int), o), TypeError, "floating"),
                            ((o, o, 0.0, np.ones(3)), ValueError, "tmax"), ((o,), ValueError, "expected")]:
        with pytest.raises(err, match=msg):
            wd.trace_batches(client, scene, KIND, [batch], progress=False)
    bad = np.ones((4, 3), np.float32)
    bad[2] = np.nan  # checked in the trace kernel on the worker: the task fails, the run names the batch
    with pytest.raises(RuntimeError, match=r"batch 'nan' failed on the cluster.*ValueError.*ray 2: a direction"):
        wd.trace_batches(client, scene, KIND, {"nan": (o, bad)}, retries=1, progress=False)
    with pytest.raises(ValueError, match="unknown structure kind"):
        wd.trace_views(client, scene, "no_such_kind", [v], progress=False)
    with pytest.raises(TypeError, match="unknown parameters"):
        wd.trace_views(client, scene, KIND, [v], params={"leaf": 3}, progress=False)
    with pytest.raises(ValueError, match="unknown fields"):
        wd.trace_views(client, scene, KIND, [v], fields=("colour",), progress=False)
    with pytest.raises(ValueError, match="builder"):  # a bad value fails the build on the workers: raised here
        wd.trace_views(client, scene, KIND, [v], params={"builder": "nope"}, progress=False)
    with pytest.raises(RuntimeError, match="no Warp device cuda:7"):
        wd.trace_views(client, scene, KIND, [v], devices=["cuda:7"], progress=False)
    (tmp_path / "file").write_text("x")
    with pytest.raises(NotADirectoryError):
        wd.trace_views(client, scene, KIND, [v], out_dir=tmp_path / "file", progress=False)
    with pytest.raises(TypeError, match="progress"):
        wd.trace_views(client, scene, KIND, [v], progress="bar")
    with pytest.raises(ValueError, match="window"):
        wd.trace_views(client, scene, KIND, [v], window=0, progress=False)
    with pytest.raises(ValueError, match="on_existing"):
        wd.trace_views(client, scene, KIND, [v], out_dir=tmp_path, on_existing="skip", progress=False)


def test_dask_is_optional(monkeypatch):
    code = "import sys, warp_accel.distributed; assert 'distributed' not in sys.modules and 'dask' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
    monkeypatch.setitem(sys.modules, "distributed", None)
    with pytest.raises(ImportError, match=r"pip install 'warp-accel\[distributed\]'"):
        wd.trace_views("tcp://127.0.0.1:9", make_scene("sphere", subdivisions=1), KIND, [], progress=False)


# ---------------------------------------------------------------- several devices in one process


def test_trace_split_cpu_device_list(scene, local):
    accels = wd.build_on_devices(scene, KIND, ["cpu", "cpu"])
    assert len(accels) == 2 and accels[0] is not accels[1]
    o, d = R.random_rays(scene, 5000, seed=3)
    tmax = np.random.default_rng(1).uniform(0.1, 30.0, 5000).astype(np.float32)
    fields = ("normal", "point", "geom_id")
    ref = local.trace(o, d, 0.0, tmax, fields=fields)
    for weights in (None, [1, 3], [0, 1], [1, 0]):
        assert_same(wd.trace_split(accels, o, d, 0.0, tmax, weights=weights, fields=fields), ref,
                    FIELDS + fields)
    # one structure: the same code path, the same bits as its own trace
    assert_same(wd.trace_split(local, o, d, 0.0, tmax, fields=fields), ref, FIELDS + fields)
    # built on each device (no clone), shaped input, any-hit, more structures than rays
    each = wd.build_on_devices(scene, KIND, ["cpu", "cpu", "cpu"], clone=False)
    img = wd.trace_split(each, o[:4800].reshape(60, 80, 3), d[:4800].reshape(60, 80, 3), any_hit=True, threads=1)
    assert img.t.shape == (60, 80)
    assert_same(img, local.trace(o[:4800].reshape(60, 80, 3), d[:4800].reshape(60, 80, 3), any_hit=True))
    assert_same(wd.trace_split(each, o[:2], d[:2]), local.trace(o[:2], d[:2]))
    assert wd.trace_split(each, o[:0], d[:0]).t.shape == (0,)
    bad = d.copy()
    bad[4000] = 0.0
    with pytest.raises(ValueError, match=r"ray 1500: a direction is zero \(counted within the part traced on "
                                         r"cpu: rays 2500\.\.4999 .*add 2500"):
        wd.trace_split(accels, o, bad)
    with pytest.raises(ValueError, match="same structure"):
        wd.trace_split([local, wa.build(scene, "brute_force")], o, d)
    with pytest.raises(ValueError, match="one entry per structure"):
        wd.trace_split(accels, o, d, weights=[1, 1, 1])
