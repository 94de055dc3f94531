"""Executors: the Ray executor gives what the local one gives, survives a worker killed mid-run,
and records an item that keeps failing instead of losing the batch."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from neurhal_loc.data import load_dataset
from neurhal_loc.errors import DatasetError
from neurhal_loc.execution import ExecutorOptions, execute
from neurhal_loc.localization import LocalizeOptions, localize
from neurhal_loc.matching import MatchOptions, match_pairs
from neurhal_loc.naming import failures_path, records_path
from neurhal_loc.pairs import exhaustive_pairs
from neurhal_loc.stores.maps import MapsReader
from neurhal_loc.stores.results import read_results

ray = pytest.importorskip("ray", reason="Ray is the distributed extra: pip install 'neurhal-loc[distributed]'")


class FlakyWorker:
    """Doubles numbers; 'bad' is bad input, 'bug' always raises, 'crash' kills its process."""

    def __init__(self):
        self.calls = 0

    def factory(self):
        return self

    def __call__(self, item):
        self.calls += 1
        if item == "bad":
            raise DatasetError(None, "bad item")
        if item == "bug":
            raise ZeroDivisionError("division by zero")
        if item == "crash":
            os._exit(1)
        return 2 * item


class SlowWorker:
    """Takes 0.3 s an item and answers with its process id."""

    def factory(self):
        return self

    def __call__(self, item):
        time.sleep(0.3)
        return os.getpid()


def test_local_executor_retries_unexpected_errors_only():
    worker = FlakyWorker()
    outcomes = {o.item: o for o in execute(worker.factory, [1, "bad", "bug", 3], ExecutorOptions("local", max_attempts=3))}
    assert outcomes[1].value == 2 and outcomes[3].value == 6
    assert outcomes["bad"].error == "bad item" and outcomes["bad"].attempts == 1  # bad input: never retried
    assert outcomes["bug"].error == "ZeroDivisionError: division by zero" and outcomes["bug"].attempts == 3
    assert outcomes["bad"].bad_input and not outcomes["bug"].bad_input  # the summary tells only the bug to rerun
    assert worker.calls == 2 + 1 + 3


@pytest.fixture(scope="module")
def ray_runtime():
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers cannot import the tests package
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def test_ray_records_an_item_that_kills_its_worker_every_time(ray_runtime):
    items = [1, 2, "crash", 3, "bad", 4]
    outcomes = {o.item: o for o in execute(FlakyWorker().factory, items, ExecutorOptions("ray", 2, max_attempts=2))}
    assert sorted(outcomes, key=str) == sorted(items, key=str)  # every item comes back once
    assert [outcomes[i].value for i in (1, 2, 3, 4)] == [2, 4, 6, 8]
    assert outcomes["crash"].error.startswith("worker died") and outcomes["crash"].attempts == 2
    assert outcomes["bad"].error == "bad item"


@pytest.fixture(scope="module")
def scene_pairs(small_scene_dir):
    ds = load_dataset(small_scene_dir)
    names = ds.names[:5]
    return ds, exhaustive_pairs(names, names)  # 20 pairs


def test_ray_and_local_give_the_same_maps_and_poses(ray_runtime, scene_pairs, tiny_weights, tmp_path):
    ds, pairs = scene_pairs
    pairs = pairs[:8]
    stores = {}
    for kind in ("local", "ray"):
        stores[kind] = tmp_path / f"{kind}.h5"
        summary = match_pairs(ds, ds, pairs, stores[kind], MatchOptions(weights=tiny_weights, network_size=(96, 72)),
                              executor=ExecutorOptions(kind, 2))
        assert summary.done == len(pairs) and not summary.failed
    with MapsReader(stores["local"]) as a, MapsReader(stores["ray"]) as b:
        assert sorted(a.pairs) == sorted(b.pairs) == sorted(pairs)
        step = a.attrs["log_omega"] / 255
        for q, r in pairs:
            # other processes, other thread counts: the float maps may differ in the last bits,
            # so a stored cell may move by one quantisation step
            np.testing.assert_allclose(a.read(q, r).dense_nll(), b.read(q, r).dense_nll(), atol=step + 1e-6)

    results = {}
    for kind in ("local", "ray"):
        out = tmp_path / f"{kind}-results.txt"
        localize(ds, ds, pairs, out, LocalizeOptions("lo-ransac", maps=stores["local"]), executor=ExecutorOptions(kind, 2))
        results[kind] = read_results(out)
        assert len(records_path(out).read_text().splitlines()) == len({q for q, _ in pairs})
    assert results["local"].keys() == results["ray"].keys()
    for name, pose in results["local"].items():
        np.testing.assert_allclose(results["ray"][name], pose, atol=1e-9)


def test_ray_retries_the_items_of_a_worker_killed_while_running_one(ray_runtime):
    # Each worker holds two items (one running, one queued). When the first result comes back,
    # its worker has already started its second item: killing it then always loses work.
    items = list(range(8))
    outcomes, killed = [], []
    for outcome in execute(SlowWorker().factory, items, ExecutorOptions("ray", 2)):
        if not killed:
            os.kill(outcome.value, signal.SIGKILL)
            killed.append(outcome.value)
        outcomes.append(outcome)
    assert sorted(o.item for o in outcomes) == items  # every item comes back once
    assert all(o.ok for o in outcomes)
    assert any(o.attempts > 1 for o in outcomes)  # the killed worker's running item was retried
    assert all(o.value != killed[0] for o in outcomes if o.attempts > 1)  # retried in a live process


def _worker_pids() -> list[int]:
    """The worker actors of this test's Ray runtime: children of its raylet (not another run's)."""
    raylet = ray._private.worker._global_node.all_processes["raylet"][0].process.pid
    out = subprocess.run(["pgrep", "-P", str(raylet), "-f", "ray::_WorkerActor"], capture_output=True, text=True).stdout
    return [int(p) for p in out.split()]


def test_ray_worker_killed_mid_run_loses_no_pair(ray_runtime, scene_pairs, tiny_weights, tmp_path):
    ds, pairs = scene_pairs
    killed = []

    def kill_a_worker_after_two_pairs(done: int, total: int) -> None:
        if done == 2 and not killed:
            pids = _worker_pids()
            assert pids, "no Ray worker process found"
            os.kill(pids[0], signal.SIGKILL)
            killed.append(pids[0])

    out = tmp_path / "maps.h5"
    summary = match_pairs(ds, ds, pairs, out, MatchOptions(weights=tiny_weights, network_size=(96, 72)),
                          executor=ExecutorOptions("ray", 2), progress=kill_a_worker_after_two_pairs)
    assert killed
    # whether the killed worker had a pair in flight is a race here (a pair takes milliseconds):
    # test_ray_retries_the_items_of_a_worker_killed_while_running_one shows the retry itself
    assert summary.done == len(pairs) and not summary.failed
    assert not failures_path(out).exists()
    with MapsReader(out) as reader:
        assert sorted(reader.pairs) == sorted(pairs)  # every pair, none twice


def test_sharded_store_reads_as_one_and_merges_into_one_file(ray_runtime, scene_pairs, tiny_weights, tmp_path):
    from click.testing import CliRunner

    from neurhal_loc.cli import main
    from neurhal_loc.naming import shard_files, shards_dir

    ds, pairs = scene_pairs
    out = tmp_path / "maps.h5"
    first = match_pairs(ds, ds, pairs[:6], out, MatchOptions(weights=tiny_weights, network_size=(96, 72), sharded=True),
                        executor=ExecutorOptions("ray", 2))
    assert first.done == 6 and not out.exists() and 1 <= len(shard_files(out)) <= 2  # one shard per worker
    resumed = match_pairs(ds, ds, pairs[:10], out, MatchOptions(weights=tiny_weights, network_size=(96, 72), sharded=True),
                          executor=ExecutorOptions("ray", 2))
    assert resumed.skipped == 6 and resumed.done == 4
    with MapsReader(out) as reader:  # the shards read as one store
        assert sorted(reader.pairs) == sorted(pairs[:10])
        before = {p: reader.read(*p).dense_nll() for p in pairs[:10]}
    from neurhal_loc.stores.lock import OutputLock

    writing = OutputLock(shard_files(out)[0])  # as a match run still writing that shard holds it
    refused = CliRunner().invoke(main, ["maps", "merge", str(out)])
    assert refused.exit_code == 2 and "being written by another process" in refused.output
    writing.release()
    result = CliRunner().invoke(main, ["maps", "merge", str(out)])
    assert result.exit_code == 0, result.output
    assert "10 pairs copied" in result.output and out.is_file() and not shards_dir(out).exists()
    with MapsReader(out) as reader:
        assert len(reader.files) == 1 and sorted(reader.pairs) == sorted(pairs[:10])
        for p, nll in before.items():
            np.testing.assert_array_equal(reader.read(*p).dense_nll(), nll)  # merging loses nothing

    with pytest.raises(DatasetError, match="use --executor ray"):
        match_pairs(ds, ds, pairs, out, MatchOptions(weights=tiny_weights, network_size=(96, 72), sharded=True))


def test_local_feature_matches_on_ray_equal_local(ray_runtime, scene_pairs, tmp_path):
    from neurhal_loc.matching import match_pairs_local
    from neurhal_loc.matchers import MatcherSpec
    from neurhal_loc.stores.matches import read_matches

    ds, pairs = scene_pairs
    pairs = pairs[:8]
    for kind in ("local", "ray"):
        summary = match_pairs_local(ds, ds, pairs, tmp_path / f"{kind}.h5", MatcherSpec("sift"),
                                    executor=ExecutorOptions(kind, 2))
        assert summary.done == len(pairs) and not summary.failed
    for q, r in pairs:
        a = read_matches(tmp_path / "local.h5", tmp_path / "local-features.h5", q, r)
        b = read_matches(tmp_path / "ray.h5", tmp_path / "ray-features.h5", q, r)
        for x, y in zip(a, b):
            np.testing.assert_allclose(x, y, atol=1e-3)  # features.h5 complete: every image written once


def test_ray_starts_no_more_workers_than_items_or_cpus(ray_runtime, caplog):
    from neurhal_loc.execution import worker_count

    assert worker_count(ExecutorOptions("ray", 6), items=6, cpus=2) == 2
    assert worker_count(ExecutorOptions("ray", 6), items=3, cpus=16) == 3
    assert "2 CPU(s)" in caplog.text  # the CPU cap is said; the runtime here has 2
    # asked for 6 on the 2-CPU runtime: 3 items run on at most 2 worker processes. Uncapped, the extra workers
    # would wait for CPUs for ever with items sent to them: run it beside, so that this fails instead of hanging
    import threading

    outcomes: list = []
    run = threading.Thread(target=lambda: outcomes.extend(execute(SlowWorker().factory, [1, 2, 3], ExecutorOptions("ray", 6))),
                           daemon=True)
    run.start()
    run.join(timeout=120)
    assert not run.is_alive(), "items sent to workers that never start"
    assert len(outcomes) == 3 and all(o.ok for o in outcomes) and len({o.value for o in outcomes}) <= 2


def test_a_ray_address_where_nothing_listens_is_one_line_before_any_store(small_scene_dir, tmp_path):
    import socket

    from click.testing import CliRunner

    from neurhal_loc.cli import main

    with socket.socket() as s:  # a port nothing listens on: bound, then closed
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    pairs = tmp_path / "pairs.txt"
    names = [f.name for f in load_dataset(small_scene_dir).frames]
    pairs.write_text(f"{names[0]} {names[1]}\n")
    out = tmp_path / "r.txt"
    started = time.monotonic()
    r = CliRunner().invoke(main, ["localize", "--dataset", str(small_scene_dir), "--pairs", str(pairs), "--output",
                                  str(out), "--estimator", "identity", "--executor", "ray", "--address", f"127.0.0.1:{port}"])
    assert r.exit_code == 2 and f"--address 127.0.0.1:{port}: no Ray cluster answers there" in r.output, r.output
    assert time.monotonic() - started < 30 and not out.exists() and not records_path(out).exists()


def test_ray_that_cannot_start_is_one_line_before_any_store(small_scene_dir, tmp_path):
    from .privileges import as_a_user

    home = tmp_path / "home"
    home.mkdir(mode=0o555)  # Ray writes its token under HOME/.ray
    names = [f.name for f in load_dataset(small_scene_dir).frames]
    pairs, out = tmp_path / "pairs.txt", tmp_path / "r.txt"
    pairs.write_text(f"{names[0]} {names[1]}\n")
    done = subprocess.run([*as_a_user(), str(Path(sys.executable).parent / "neurhal-loc"), "localize", "--dataset",
                           str(small_scene_dir), "--pairs", str(pairs), "--estimator", "identity", "--executor", "ray",
                           "--output", str(out)], capture_output=True, text=True, timeout=300, env={**os.environ, "HOME": str(home)})
    assert done.returncode == 2 and "Ray could not start" in done.stdout + done.stderr, done.stdout + done.stderr
    assert "Traceback" not in done.stderr and not out.exists() and not records_path(out).exists()
