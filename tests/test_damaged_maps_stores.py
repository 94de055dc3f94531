"""Damaged maps stores (issue 32, case 10 and its minor cases): a truncated maps.h5 is one line naming it, at
once, in every command that reads it (HDF5's SWMR read of a truncated file retried for ever), a resumed match
refuses it in one line, one damaged shard costs only its own pairs, and `maps merge` / `maps show` refuse bad
input in one line. Commands that used to hang run in a subprocess under a timeout."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from neurhal_loc.cli import main
from neurhal_loc.data import load_dataset
from neurhal_loc.errors import DatasetError
from neurhal_loc.naming import lock_path, shard_files, shards_dir
from neurhal_loc.pairs import exhaustive_pairs
from neurhal_loc.stores.lock import OutputLock, writer_is_live
from neurhal_loc.stores.maps import MapsReader, MapsWriter, read_superblock
from neurhal_loc.stores.pairs import write_pairs

from .test_maps_store import SETTINGS, random_nll
from .test_pose import write_oracle_store

HUNG = 60  # seconds: each command below ends in a few; a hang ran for ever


@pytest.fixture(scope="module")
def matched(small_scene_dir, tiny_weights, tmp_path_factory):
    """A real maps.h5 from `match` (tiny network), its pairs file, a results file, and the match arguments."""
    folder = tmp_path_factory.mktemp("matched")
    names = load_dataset(small_scene_dir).names
    pairs = write_pairs(folder / "pairs.txt", exhaustive_pairs(names[:2], names[:3]))
    store = folder / "maps.h5"
    args = ["match", "--dataset", str(small_scene_dir), "--pairs", str(pairs), "--output", str(store), "--weights",
            str(tiny_weights), "--resize", "96x72", "--precision", "fp32"]
    assert CliRunner().invoke(main, args).exit_code == 0
    results = folder / "identity.txt"
    r = CliRunner().invoke(main, ["localize", "--dataset", str(small_scene_dir), "--pairs", str(pairs), "--output",
                                  str(results), "--estimator", "identity"])
    assert r.exit_code == 0, r.output
    return {"store": store, "pairs": pairs, "results": results, "match": args}


def truncated_copy(store: Path, to: Path, size: int) -> Path:
    to.write_bytes(store.read_bytes()[:size])
    return to


def run_cli(args: list[str]) -> subprocess.CompletedProcess:
    """The real command in its own process, killed if it hangs."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "COLUMNS": "1000"}  # warnings unwrapped
    return subprocess.run([sys.executable, "-m", "neurhal_loc.cli", *args], capture_output=True, text=True,
                          timeout=HUNG, env=env)


def assert_one_error_line(done: subprocess.CompletedProcess, *expected: str) -> None:
    """Exit 2, no traceback, and the last line says it all (before it only the command's own progress lines)."""
    text = done.stdout + done.stderr
    assert done.returncode == 2 and "Traceback" not in text, text
    last = done.stdout.strip().splitlines()[-1]
    assert last.startswith("error: ") and all(e in last for e in expected), text


def reading_commands(matched: dict, store: Path, tmp_path: Path) -> dict[str, list[str]]:
    dataset = matched["match"][2]
    query, reference = matched["pairs"].read_text().split("\n")[0].split()
    inputs = ["--dataset", dataset, "--pairs", str(matched["pairs"])]
    return {
        "localize": ["localize", *inputs, "--output", str(tmp_path / "r.txt"), "--estimator", "nre", "--maps", str(store)],
        "evaluate": ["evaluate", *inputs, "--results", f"identity={matched['results']}", "--maps", str(store),
                     "--output-dir", str(tmp_path / "report")],
        "maps show": ["maps", "show", str(store), query, reference, "--dataset", dataset, "--output",
                      str(tmp_path / "pair.png")],
        "match": [a if a != str(matched["store"]) else str(store) for a in matched["match"]],
    }


@pytest.mark.parametrize("command", ["localize", "evaluate", "maps show", "match"])
def test_a_store_truncated_in_its_metadata_is_one_line_at_once_not_a_hang(command, matched, tmp_path):
    whole = matched["store"].stat().st_size
    store = truncated_copy(matched["store"], tmp_path / "maps.h5", 20_000)  # where an SWMR open retried for ever
    done = run_cli(reading_commands(matched, store, tmp_path)[command])
    assert_one_error_line(done, f"{store}: is damaged", f"truncated: 20000 bytes of {whole}")
    if command == "match":
        assert "move it away or pass another --output" in done.stdout
        assert store.stat().st_size == 20_000 and not Path(f"{store}.recover").exists()  # left as it was


def test_resuming_a_store_truncated_past_its_metadata_is_one_line_not_a_traceback(matched, tmp_path):
    """Cut in its data (where the match used to open it, then fail reading a chunk with a traceback)."""
    whole = matched["store"].stat().st_size
    store = truncated_copy(matched["store"], tmp_path / "maps.h5", whole * 2 // 3)
    done = run_cli(reading_commands(matched, store, tmp_path)["match"])
    assert_one_error_line(done, f"{store}: is damaged and cannot be resumed", f"truncated: {whole * 2 // 3} bytes of {whole}",
                          "move it away or pass another --output")


@pytest.mark.parametrize("command", ["localize", "evaluate", "maps show", "match"])
@pytest.mark.parametrize("attribute, value, says", [
    ("keypoint_layout", "grid", "setting 'keypoint_layout' is not what match writes ('grid')"),
    ("version", "x", "has no readable maps format version ('x')"),
])
def test_a_store_whose_settings_were_edited_is_one_line(attribute, value, says, command, matched, tmp_path):
    """A setting in the file's attributes that match did not write (edited by hand or by another tool) is named,
    in every command that reads the store; json's own error was the traceback before."""
    store = tmp_path / "maps.h5"
    shutil.copy(matched["store"], store)
    with h5py.File(store, "r+") as f:
        f.attrs[attribute] = value  # match writes its settings as JSON: "grid" unquoted is not
    done = run_cli(reading_commands(matched, store, tmp_path)[command])
    assert_one_error_line(done, f"{store}: {says}", "damaged")


@pytest.mark.parametrize("size, of", [(30, "of at least 48"), (45, "of {whole}")])
def test_a_store_cut_inside_its_superblock_is_one_line(size, of, matched, tmp_path):
    whole = matched["store"].stat().st_size
    store = truncated_copy(matched["store"], tmp_path / "maps.h5", size)
    done = run_cli(["maps", "merge", str(store)])  # no shards: merge only checks the store
    assert_one_error_line(done, f"{store}: is damaged and cannot be read", f"truncated: {size} bytes {of.format(whole=whole)}")


def test_a_store_longer_than_its_superblock_says_is_read(matched, tmp_path):
    """Only a file shorter than its end-of-file address is refused: bytes past it (a copy padded) are harmless."""
    store = tmp_path / "maps.h5"
    store.write_bytes(matched["store"].read_bytes() + bytes(4096))
    with MapsReader(store) as reader:
        assert len(reader) == len(matched["pairs"].read_text().splitlines())


def test_a_killed_writers_store_is_read_and_only_a_live_writer_counts(tmp_path):
    """A killed writer leaves its lock file and HDF5's open-for-write flag: no writer is live, the store reads
    (in SWMR mode, once its size is checked). A live writer's store is read while it writes."""
    path, settings = tmp_path / "m.h5", {**SETTINGS, "rotation_search": False}
    rng = np.random.default_rng(0)
    with MapsWriter(path, settings) as writer:
        writer.write("q.png", "r.png", rng.uniform(0, 60, (4, 2)), rng.uniform(1, 3, 4), np.eye(3),
                     random_nll(rng, 4, SETTINGS["log_omega"]))
        assert writer_is_live(path)
        with MapsReader(path) as reader:
            assert reader.pairs == [("q.png", "r.png")]
        shutil.copy(path, tmp_path / "killed.h5")  # the file as a kill now would leave it: flag set
    assert not writer_is_live(path) and not lock_path(path).exists()
    killed = tmp_path / "killed.h5"
    lock_path(killed).write_text("999999999")  # a killed writer's lock file: its pid, of no process
    assert read_superblock(killed).flags and not writer_is_live(killed)
    with MapsReader(killed) as reader:
        assert len(reader) == 1
    with MapsWriter(killed, settings) as writer:  # a resumed match recovers it
        assert ("q.png", "r.png") in writer


def test_a_damaged_store_file_is_one_line_when_its_lock_is_held_by_this_process(tmp_path):
    """Our own live lock means SWMR: a file whose HDF5 is gone entirely still fails in one line, not a hang."""
    path = tmp_path / "m.h5"
    path.write_bytes(b"not hdf5 at all")
    holder = OutputLock(path)
    try:
        with pytest.raises(DatasetError, match="m.h5: is not an HDF5 maps store"):
            MapsReader(path)
    finally:
        holder.release()


def test_merge_of_a_store_that_does_not_exist_is_one_line(tmp_path):
    r = CliRunner().invoke(main, ["maps", "merge", str(tmp_path / "nothere.h5")])
    assert r.exit_code == 2 and r.output.strip() == f"error: {tmp_path / 'nothere.h5'}: missing maps store", r.output
    not_a_store = tmp_path / "text.h5"
    not_a_store.write_text("hello")
    r = CliRunner().invoke(main, ["maps", "merge", str(not_a_store)])
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert "text.h5: is not an HDF5 maps store" in r.output


@pytest.fixture
def sharded(small_scene_dir, tmp_path):
    """A sharded store as `match --sharded` leaves it (no MAPS file yet), its second shard truncated."""
    ds = load_dataset(small_scene_dir)
    pairs = exhaustive_pairs(ds.names[:2], ds.names[2:4])  # 4 pairs
    store = tmp_path / "maps.h5"
    shards_dir(store).mkdir()
    write_oracle_store(ds, pairs[:2], shards_dir(store) / "a.h5", cell=16)
    damaged = write_oracle_store(ds, pairs[2:], shards_dir(store) / "b.h5", cell=16)
    damaged.write_bytes(damaged.read_bytes()[:10_000])
    return ds, pairs, store, damaged


def test_one_damaged_shard_is_skipped_with_a_warning_naming_it(sharded, tmp_path):
    ds, pairs, store, damaged = sharded
    (query, reference), root = pairs[0], str(ds.root)  # a pair of the good shard
    done = run_cli(["maps", "show", str(store), query, reference, "--dataset", root, "--output", str(tmp_path / "p.png")])
    assert done.returncode == 0 and (tmp_path / "p.png").is_file(), done.stdout + done.stderr
    warning = " ".join(done.stderr.split())
    assert f"{damaged}: is damaged and cannot be read (truncated: 10000 bytes of" in warning
    assert "move it out of the shards folder: the next match run redoes its pairs (its pairs are left out)" in warning
    query, reference = pairs[-1]  # a pair of the damaged shard: not in the store, said in one line
    done = run_cli(["maps", "show", str(store), query, reference, "--dataset", root, "--output", str(tmp_path / "q.png")])
    assert_one_error_line(done, f"{store}: has no maps for pair {query} {reference}")


def test_one_damaged_shard_is_skipped_by_localize(sharded, tmp_path):
    ds, pairs, store, damaged = sharded
    pairs_file = write_pairs(tmp_path / "pairs.txt", pairs)
    done = run_cli(["localize", "--dataset", str(ds.root), "--pairs", str(pairs_file), "--output", str(tmp_path / "r.txt"),
                    "--estimator", "nre", "--iterations", "50", "--maps", str(store)])
    text = " ".join(done.stdout.split())
    assert done.returncode == 0 and "1 queries localized, 1 failed" in text, done.stdout + done.stderr
    assert " ".join(done.stderr.split()).count(f"{damaged}: is damaged") == 1  # warned once, not per worker or pair


def test_merge_refuses_while_a_shard_is_damaged_and_removes_nothing(sharded):
    _, _, store, damaged = sharded
    done = run_cli(["maps", "merge", str(store)])
    assert_one_error_line(done, f"{damaged}: is damaged and cannot be read (truncated: 10000 bytes of",
                          "nothing was merged (no shard is removed while one is damaged)")
    assert done.stdout.strip().count("\n") == 0 and not done.stderr.strip(), done.stdout + done.stderr  # no warning too
    assert len(shard_files(store)) == 2 and not store.exists()  # every shard kept, no store made
    assert not any(p.name.endswith(".lock") for p in shards_dir(store).iterdir())
    damaged.unlink()  # the user moves it away: the merge goes on
    r = CliRunner().invoke(main, ["maps", "merge", str(store)])
    assert r.exit_code == 0 and "2 pairs copied from 1 shard files" in " ".join(r.output.split()), r.output


@pytest.mark.parametrize("keypoints, bad", [("99999", "'99999'"), ("0,-1", "'-1'"), ("1,x", "'x'")])
def test_maps_show_with_a_keypoint_the_pair_lacks_is_one_line(keypoints, bad, matched, tmp_path):
    with MapsReader(matched["store"]) as reader:
        (query, reference), count = reader.pairs[0], len(reader.read(*reader.pairs[0]).keypoints)
    r = CliRunner().invoke(main, ["maps", "show", str(matched["store"]), query, reference, "--dataset",
                                  matched["match"][2], "--keypoints", keypoints, "--output", str(tmp_path / "p.png")])
    lines = r.output.strip().splitlines()
    assert r.exit_code == 2 and len(lines) == 1, r.output
    assert f"pair {query} {reference} has {count} keypoints (indices 0 to {count - 1})" in lines[0]
    assert f"--keypoints {bad} is not one of them" in lines[0] and not (tmp_path / "p.png").exists()


def test_resuming_a_store_another_process_reads_says_so_not_damaged(matched, tmp_path):
    """A finished store held open by a reader (HDF5's file lock): nothing is wrong with it, so it is not called
    damaged, and a user is not told to move finished work away."""
    store = tmp_path / "maps.h5"
    store.write_bytes(matched["store"].read_bytes())
    with h5py.File(store, "r"):  # as a localize or maps show reading it
        done = run_cli(reading_commands(matched, store, tmp_path)["match"])
    assert_one_error_line(done, f"{store}: is open in another process", "rerun once it ends")
    assert "damaged" not in done.stdout
    store.write_text("my notes\n")  # not a store at all: never replaced
    done = run_cli(reading_commands(matched, store, tmp_path)["match"])
    assert_one_error_line(done, f"{store}: is not an HDF5 maps store")
    assert store.read_text() == "my notes\n"


def test_a_lock_of_another_machine_counts_as_a_live_writer(tmp_path):
    """Shards on a shared file system: a writer elsewhere holds a pid this machine cannot ask about."""
    import socket

    store = tmp_path / "maps.h5"
    dead = 2**22 + 12345  # above Linux's largest pid: no such process here
    for content, live in ((f"{dead} {socket.gethostname()}", False), (f"{dead}", False), (f"{dead} another-host", True),
                          (f"{os.getpid()} {socket.gethostname()}", True)):
        lock_path(store).write_text(content)
        assert writer_is_live(store) is live, content
