"""Replay: window sampling, FIFO capacity, chunk persistence and exact reload."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from s2hwm.training.replay import Replay, ReplayError

E = 3  # streams


def _spec():
    return {
        "obs": ((2,), np.float32),  # [step index, stream index]
        "action": ((), np.int64),
        "reward": ((), np.float32),
        "is_first": ((), bool),
        "is_terminal": ((), bool),
        "is_last": ((), bool),
    }


def _fill(replay: Replay, steps: int, start: int = 0) -> None:
    for i in range(start, start + steps):
        replay.add(
            {
                "obs": np.stack([np.full(E, i), np.arange(E)], 1).astype(np.float32),
                "action": np.full(E, i % 5),
                "reward": np.full(E, i, np.float32),
                "is_first": np.full(E, i % 10 == 0),
                "is_terminal": np.zeros(E, bool),
                "is_last": np.full(E, i % 10 == 9),
            }
        )


def test_sample_shapes_and_windows_are_contiguous_stored_rows():
    replay = Replay(_spec(), E, capacity=E * 100, seed=0)
    _fill(replay, 250)  # 150 evicted per stream
    batch = replay.sample(16, 8)
    assert batch["obs"].shape == (16, 8, 2)
    assert batch["action"].shape == (16, 8) and batch["action"].dtype == np.int64
    assert batch["is_first"].dtype == bool
    steps, streams = batch["obs"][..., 0], batch["obs"][..., 1]
    assert (np.diff(steps, axis=1) == 1).all()  # consecutive rows of one stream
    assert (streams == streams[:, :1]).all()
    assert steps.min() >= 150 and steps.max() <= 249  # only rows still held
    assert len(replay) == E * 100
    # Windows may span episode boundaries; is_first stays where it was stored.
    np.testing.assert_array_equal(batch["is_first"], steps % 10 == 0)


def test_sample_within_a_step_range_keeps_windows_inside_it():
    replay = Replay(_spec(), E, capacity=E * 100, seed=0)
    _fill(replay, 250)  # rows 150..249 held
    steps = replay.sample(2000, 8, within=(120, 180))["obs"][..., 0]
    assert steps.min() == 150 and steps.max() == 179  # clipped to the held rows, both ends hit
    assert replay.holds(8, (120, 180)) and not replay.holds(8, (100, 155))
    with pytest.raises(ReplayError, match="no 8-step window inside steps 100..155"):
        replay.sample(4, 8, within=(100, 155))  # only 150..154 held: shorter than a window


def test_sample_with_steps_names_each_rows_vector_step():
    replay = Replay(_spec(), E, capacity=E * 100, seed=0)
    _fill(replay, 250)
    batch = replay.sample(64, 8, steps=True)
    np.testing.assert_array_equal(batch["step"], batch["obs"][..., 0])  # _fill stores the step
    again = Replay(_spec(), E, capacity=E * 100, seed=0)
    _fill(again, 250)
    plain = again.sample(64, 8)  # the same draws without the extra key
    assert "step" not in plain
    np.testing.assert_array_equal(plain["obs"], batch["obs"])


def test_sampling_is_roughly_uniform_over_starts_and_streams():
    replay = Replay(_spec(), E, capacity=E * 50, seed=1)
    _fill(replay, 60)
    batch = replay.sample(30_000, 11)
    starts = batch["obs"][:, 0, 0].astype(int) - 10  # possible starts 10..49 -> 0..39
    counts = np.bincount(starts, minlength=40)
    assert counts.min() > 0.8 * counts.mean() and counts.max() < 1.2 * counts.mean()
    per_stream = np.bincount(batch["obs"][:, 0, 1].astype(int), minlength=E)
    assert per_stream.min() > 0.9 * per_stream.mean()


def test_sample_needs_enough_rows():
    replay = Replay(_spec(), E, capacity=300, seed=0)
    _fill(replay, 5)
    with pytest.raises(ReplayError):
        replay.sample(2, 8)


def test_sampling_is_seeded():
    a, b = (Replay(_spec(), E, capacity=300, seed=7) for _ in range(2))
    _fill(a, 80)
    _fill(b, 80)
    np.testing.assert_array_equal(a.sample(4, 5)["obs"], b.sample(4, 5)["obs"])


def test_sampling_is_fast():
    spec = {**_spec(), "obs": ((4, 64, 64), np.uint8)}
    replay = Replay(spec, 1, capacity=5000, seed=0)
    row = {k: np.zeros((1, *shape), dtype) for k, (shape, dtype) in spec.items()}
    for _ in range(2000):
        replay.add(row)
    replay.sample(16, 64)
    start = time.perf_counter()
    for _ in range(20):
        replay.sample(16, 64)
    assert (time.perf_counter() - start) / 20 < 0.05  # 16 MB gathered per batch


def test_persistence_round_trip_restores_exact_contents(tmp_path):
    kw = dict(num_streams=E, capacity=E * 40, seed=3, directory=tmp_path, chunk=E * 16)
    replay = Replay(_spec(), **kw)
    _fill(replay, 75)  # 4 full chunks of 16 vector steps, 11 rows pending
    state = replay.save()
    assert any(p.name.startswith("partial_") for p in tmp_path.iterdir())
    expected = replay.sample(8, 6)

    again = Replay(_spec(), **kw)
    again.load(state)
    assert again.count == 75 and len(again) == len(replay)
    for k in replay.data:  # every held row identical, in the same ring positions
        np.testing.assert_array_equal(again.data[k], replay.data[k])
    np.testing.assert_array_equal(again.sample(8, 6)["obs"], expected["obs"])  # rng restored


def test_reload_ignores_rows_written_after_the_checkpoint(tmp_path):
    kw = dict(num_streams=E, capacity=E * 40, seed=3, directory=tmp_path, chunk=E * 16)
    replay = Replay(_spec(), **kw)
    _fill(replay, 40)
    state = replay.save()  # checkpoint at 40 (partial 32..40)
    snapshot = {k: v.copy() for k, v in replay.data.items()}
    _fill(replay, 30, start=1000)  # the run goes on (chunk 32..48 written), then is killed
    names = sorted(p.name for p in tmp_path.iterdir())
    assert "chunk_000000000032_000000000048.npz" in names

    resumed = Replay(_spec(), **kw)
    resumed.load(state)
    assert resumed.count == 40
    cols = np.arange(40) % resumed.capacity
    for k in snapshot:
        np.testing.assert_array_equal(resumed.data[k][:, cols], snapshot[k][:, cols])
    # Files from beyond the resume point are gone, the loaded tail is on disk.
    assert all(int(p.stem.split("_")[2]) <= 40 for p in tmp_path.glob("*.npz"))
    again = Replay(_spec(), **kw)
    again.load(state)
    np.testing.assert_array_equal(again.data["obs"][:, cols], snapshot["obs"][:, cols])


def test_missing_chunk_is_a_clear_error(tmp_path):
    replay = Replay(_spec(), E, capacity=E * 40, seed=0, directory=tmp_path, chunk=E * 8)
    _fill(replay, 30)
    state = replay.save()
    (tmp_path / "chunk_000000000008_000000000016.npz").unlink()
    with pytest.raises(ReplayError, match="miss vector steps 8..15"):
        Replay(_spec(), E, capacity=E * 40, seed=0, directory=tmp_path, chunk=E * 8).load(state)


def test_prune_keeps_files_needed_by_kept_checkpoints(tmp_path):
    replay = Replay(_spec(), E, capacity=E * 16, seed=0, directory=tmp_path, chunk=E * 8)
    _fill(replay, 64)
    replay.prune(keep_from=48)  # rows >= 32 may still be needed
    starts = sorted(int(p.stem.split("_")[1]) for p in tmp_path.glob("chunk_*.npz"))
    assert starts == [32, 40, 48, 56]


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@pytest.mark.skipif(not os.path.exists("/proc/self/statm"), reason="needs /proc")
def test_replay_storage_is_committed_only_where_written():
    """A replay reserves capacity x obs bytes (GBs for images); the pages must stay
    uncommitted until written, also with a replay freed before it and other memory allocated
    after it (a reused process)."""
    from s2hwm.training.replay import lazy_zeros

    shape = (1, 120_000, 4, 64, 64)  # ~2 GB of uint8
    first = lazy_zeros(shape, np.uint8)
    first[0, :10] = 1
    pin = np.ones(1 << 20)  # allocated after it: the heap cannot shrink below this
    del first
    before = _rss_bytes()
    arr = lazy_zeros(shape, np.uint8)
    arr[0, :1000] = 7  # 16 MB written
    grown = _rss_bytes() - before
    assert (arr[0, :1000] == 7).all() and arr[0, 1000:1010].max() == 0 and pin[0] == 1
    assert grown < 200 * 2**20, f"{grown / 2**20:.0f} MB resident after writing 16 MB"
