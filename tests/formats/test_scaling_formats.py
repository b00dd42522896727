"""What keeps the LeRobot v3.0 reader and writers O(1) per episode: the bounded-memory stats
(tread_local.formats.stats) against numpy, row-group reads of single episodes, the writers' data-file
roll-over and batched meta/episodes rows. Counts and bytes only, no wall-clock assertions."""

from __future__ import annotations

import json
import tracemalloc
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as npst

from tread_local.episodes import EpisodeError
from tread_local.formats import stats
from tread_local.formats.lerobot_v3 import (
    DatasetError,
    LeRobotV3Dataset,
    NewEpisode,
    SubEpisode,
    reader,
    write_dataset,
    write_subepisodes,
    writer,
)
from tread_local.formats.stats import QUANTILES, Moments, exact_stats, moments_of, quantiles
from tread_local.hooks.norm_stats import compute_norm_stats

FPS = 10


def _streamed(values: np.ndarray, rows: int) -> dict[str, np.ndarray]:
    """min/max/mean/std/count/quantiles of `values` as the bounded computation gives them, fed `rows` frames at a
    time."""

    def chunks():
        return ({"x": values[i : i + rows]} for i in range(0, len(values), rows))

    moments = moments_of(chunks())
    return moments["x"].stats() | quantiles(chunks, moments)["x"]


def _assert_numpy_equal(got: dict[str, np.ndarray], values: np.ndarray) -> None:
    """Quantiles, min, max and count exactly numpy's; mean and std to 1e-12 relative."""
    as_float = values.astype(np.float64)
    for name, q in QUANTILES.items():
        np.testing.assert_array_equal(got[name], np.quantile(as_float, q, axis=0), err_msg=name)
    np.testing.assert_array_equal(got["min"], values.min(axis=0))
    np.testing.assert_array_equal(got["max"], values.max(axis=0))
    assert got["min"].dtype == values.dtype and got["count"].tolist() == [len(values)]
    np.testing.assert_allclose(got["mean"], as_float.mean(axis=0), rtol=1e-12, atol=1e-300)
    np.testing.assert_allclose(
        got["std"], as_float.std(axis=0), rtol=1e-12, atol=1e-12 * np.abs(as_float).max(initial=0)
    )


@pytest.fixture
def small_windows(monkeypatch: pytest.MonkeyPatch) -> None:
    """Windows of 8 values and 16 bins, so that a few hundred frames take several narrowing passes."""
    monkeypatch.setattr(stats, "_CANDIDATES", 8)
    monkeypatch.setattr(stats, "_BINS", 16)


def _cases() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(7)
    ties = rng.integers(0, 4, (300, 3)).astype(np.float64) / 4
    constant = np.full((250, 2), -3.25, np.float32)
    mixed = np.column_stack([rng.normal(size=400), np.full(400, 0.5), rng.integers(-2, 3, 400)]).astype(np.float32)
    spread = np.concatenate([rng.normal(size=(200, 2)), rng.normal(size=(200, 2)) * 1e-300, [[1e150, -1e150]]])
    two_values = np.where(rng.random((300, 2)) < 0.3, -1.0, np.nextafter(-1.0, 0))  # adjacent floats, many ties
    zeros = np.where(rng.random((300, 2)) < 0.5, -0.0, 0.0) + (rng.random((300, 2)) < 0.02)  # -0.0 == 0.0, other bits
    return {
        "ties": ties,
        "constant": constant,
        "float32": mixed,
        "int64": rng.integers(-1000, 1000, (500, 4)),
        "uint8": rng.integers(0, 256, (333, 3)).astype(np.uint8),
        "spread over 450 orders of magnitude": spread,
        "adjacent floats": two_values,
        "signed zeros": zeros,
        "single row": rng.normal(size=(1, 3)),
        "two rows": rng.normal(size=(2, 3)),
    }


@pytest.mark.parametrize("name", list(_cases()))
@pytest.mark.parametrize("rows", [1, 7, 10_000])
def test_streamed_stats_equal_numpy(small_windows: None, name: str, rows: int) -> None:
    values = _cases()[name]
    _assert_numpy_equal(_streamed(values, rows), values)


@settings(
    max_examples=150, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    values=npst.arrays(
        st.sampled_from([np.float64, np.float32, np.int32]),
        st.tuples(st.integers(1, 120), st.integers(1, 3)),
        elements={
            "allow_nan": False,
            "allow_infinity": False,
            "allow_subnormal": True,
            "min_value": -1e6,
            "max_value": 1e6,
        },
    ),
    rows=st.integers(1, 50),
)
def test_streamed_stats_equal_numpy_property(small_windows: None, values: np.ndarray, rows: int) -> None:
    _assert_numpy_equal(_streamed(values, rows), values)


def test_default_windows_on_a_large_array_in_chunks() -> None:
    """The real window and bin sizes, with more frames than one window holds (histogram, then collection)."""
    rng = np.random.default_rng(3)
    values = np.column_stack([rng.normal(size=150_000), rng.integers(0, 50, 150_000), np.zeros(150_000)]).astype(
        np.float32
    )
    _assert_numpy_equal(_streamed(values, 65_536), values)


def test_any_data_take_at_most_seven_passes(monkeypatch: pytest.MonkeyPatch) -> None:
    """Clusters 300 orders of magnitude apart, each larger than a window: six histograms at most, then a collection."""
    rng = np.random.default_rng(6)
    values = np.concatenate([rng.normal(size=(30_000, 1)) * scale for scale in (1e-150, 1.0, 1e150)])
    passes = []
    scan = stats._scan
    monkeypatch.setattr(stats, "_scan", lambda chunks, windows: passes.append(1) or scan(chunks, windows))
    _assert_numpy_equal(_streamed(values, 20_000), values)
    assert 2 <= len(passes) <= 7


def test_nan_and_infinite_values_follow_numpy(small_windows: None) -> None:
    values = np.random.default_rng(1).normal(size=(200, 3))
    values[5, 0], values[7, 1], values[9, 1], values[:, 2] = np.nan, np.inf, -np.inf, -np.inf
    with np.errstate(invalid="ignore"):  # inf - inf, in numpy's computation as in ours
        got = _streamed(values, 13)
        for name, q in QUANTILES.items():
            np.testing.assert_array_equal(got[name], np.quantile(values, q, axis=0), err_msg=name)
        assert np.isnan(got["mean"][0]) and np.isnan(got["max"][0]) and got["mean"][2] == -np.inf


def test_exact_stats_of_one_array_are_numpys_bit_for_bit() -> None:
    values = np.random.default_rng(2).normal(size=(300, 5)).astype(np.float32)
    got, as_float = exact_stats(values), values.astype(np.float64)
    np.testing.assert_array_equal(got["mean"], as_float.mean(axis=0))
    np.testing.assert_array_equal(got["std"], as_float.std(axis=0))
    np.testing.assert_array_equal(got["q90"], np.quantile(as_float, 0.9, axis=0))


def test_moments_combine_like_one_pass() -> None:
    rng = np.random.default_rng(4)
    parts = [rng.normal(loc=1e6, size=(n, 2)) for n in (1, 5, 300, 2)]  # a large mean: no cancellation either way
    merged = Moments.of(parts[0])
    for part in parts[1:]:
        merged = merged.merged(Moments.of(part))
    everything = np.concatenate(parts)
    np.testing.assert_allclose(merged.stats()["std"], everything.std(axis=0), rtol=1e-9)
    np.testing.assert_allclose(merged.mean, everything.mean(axis=0), rtol=1e-15)
    assert merged.count == len(everything)


def test_quantiles_hold_a_bounded_number_of_frames() -> None:
    """6.4 million frames (49 MiB as float64), generated chunk by chunk: the computation holds a few MiB."""
    rows, chunk = 6_400_000, 1 << 16

    def chunks():
        for start in range(0, rows, chunk):
            yield {"x": np.random.default_rng(start).normal(size=(min(chunk, rows - start), 1))}

    moments = moments_of(chunks())
    tracemalloc.start()
    try:
        quantiles(chunks, moments)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 12 * 2**20, f"{peak / 2**20:.1f} MiB"  # 4.6 MiB measured: a chunk (0.5 MiB), its copies, the windows


# ------------------------------------------------------------------------------------ reader


def _episode(e: int, length: int) -> NewEpisode:
    t = np.arange(length)
    return NewEpisode(
        task=f"task {e % 2}",
        frames={},
        arrays={
            "observation.state": np.stack([np.full(length, e), t, np.sin(t + e)], 1).astype(np.float32),
            "action": (np.stack([t, -t], 1) * (e + 1) / 7).astype(np.float32),
        },
    )


LENGTHS = (5, 9, 3, 12, 7)


@pytest.fixture
def source(tmp_path: Path) -> Path:
    root = tmp_path / "source"
    write_dataset(root, fps=FPS, episodes=[_episode(e, n) for e, n in enumerate(LENGTHS)])
    return root


def _count_row_group_reads(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    reads: list[int] = []
    original = reader._read_row_group

    def counted(data, group):
        reads.append(group)
        return original(data, group)

    monkeypatch.setattr(reader, "_read_row_group", counted)
    return reads


def test_row_groups_hold_whole_episodes_up_to_a_size(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Episodes are buffered into row groups of at least _ROWS_PER_GROUP rows (the last one: what is left)."""
    monkeypatch.setattr(writer, "_ROWS_PER_GROUP", 10)
    write_dataset(tmp_path / "d", fps=FPS, episodes=[_episode(e, n) for e, n in enumerate(LENGTHS)])
    meta = pq.ParquetFile(tmp_path / "d/data/chunk-000/file-000.parquet").metadata
    assert [meta.row_group(g).num_rows for g in range(meta.num_row_groups)] == [5 + 9, 3 + 12, 7]


def test_an_episode_reads_only_its_row_group(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(writer, "_ROWS_PER_GROUP", 1)  # a row group per episode
    write_dataset(tmp_path / "d", fps=FPS, episodes=[_episode(e, n) for e, n in enumerate(LENGTHS)])
    reads = _count_row_group_reads(monkeypatch)
    ds = LeRobotV3Dataset(tmp_path / "d")
    assert pq.ParquetFile(tmp_path / "d/data/chunk-000/file-000.parquet").metadata.num_row_groups == len(LENGTHS)
    for e in (3, 3, 1, 4, 0, 2):
        np.testing.assert_array_equal(ds.read_arrays(e)["action"], _episode(e, LENGTHS[e]).arrays["action"])
    assert reads == [3, 1, 4, 0, 2]  # one row group each; the repeat came from the cache


def test_episodes_across_row_groups_of_a_foreign_layout(source: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Row groups of 4 rows, whatever the episodes (as another writer might lay them out): the same rows."""
    path = source / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    pq.write_table(table, path, row_group_size=4)
    reads = _count_row_group_reads(monkeypatch)
    ds = LeRobotV3Dataset(source)
    for e in range(len(LENGTHS)):
        want = table.filter(pa.compute.equal(table["episode_index"], e))
        assert ds.episode_table(e).equals(want)
    assert sorted(set(reads)) == list(range(pq.ParquetFile(path).metadata.num_row_groups))
    assert len(reads) <= pq.ParquetFile(path).metadata.num_row_groups + len(
        LENGTHS
    )  # a boundary group may be read twice


def test_rows_out_of_frame_order_come_back_sorted(source: Path) -> None:
    path = source / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    order = list(range(5)) + list(range(13, 4, -1)) + list(range(14, len(table)))  # episode 1 reversed, in place
    pq.write_table(table.take(order), path)
    assert LeRobotV3Dataset(source).episode_table(1)["frame_index"].to_pylist() == list(range(9))


def test_scattered_episode_rows_are_a_dataset_error(source: Path) -> None:
    path = source / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    pq.write_table(
        table.take([0, 1, 2, 5, 6, 7, 3, 4, *range(8, len(table))]), path
    )  # episode 0's last 2 rows after 3 of 1's
    message = rf"{path}: episode 0: field 'episode_index': rows not contiguous \(rows 0-2, then from row 6\)"
    with pytest.raises(DatasetError, match=message):
        LeRobotV3Dataset(source).read_arrays(4)


def test_length_mismatch_and_missing_column(source: Path) -> None:
    path = source / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    pq.write_table(table.slice(0, len(table) - 2), path)  # episode 4 loses two rows
    with pytest.raises(
        EpisodeError, match=r"episode 4: field 'episode_index': 5 rows, but field 'length' in .* says 7"
    ):
        LeRobotV3Dataset(source).episode_table(4)
    pq.write_table(table.drop_columns(["episode_index"]), path)
    with pytest.raises(DatasetError, match=rf"{path}: field 'episode_index': column missing from the data parquet"):
        LeRobotV3Dataset(source).episode_table(0)


# ------------------------------------------------------------------------------------ writers


def test_data_files_roll_over_and_stats_cover_them_all(
    source: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, small_windows: None
) -> None:
    monkeypatch.setattr(writer, "_EPISODES_PER_DATA_FILE", 2)
    monkeypatch.setattr(writer, "_EPISODE_ROWS_PER_WRITE", 3)
    items = [SubEpisode(e % 5, 1, LENGTHS[e % 5], f"part {e}") for e in range(7)]
    write_subepisodes(source, tmp_path / "out", items)
    out, src = LeRobotV3Dataset(tmp_path / "out"), LeRobotV3Dataset(source)
    files = sorted(p.name for p in (tmp_path / "out/data/chunk-000").iterdir())
    assert files == ["file-000.parquet", "file-001.parquet", "file-002.parquet", "file-003.parquet"]
    assert [m.data_file_index for m in out.episodes] == [0, 0, 1, 1, 2, 2, 3]
    assert [m.dataset_from_index for m in out.episodes] == np.cumsum(
        [0] + [it.end - it.start for it in items[:-1]]
    ).tolist()
    assert pq.ParquetFile(tmp_path / "out/meta/episodes/chunk-000/file-000.parquet").metadata.num_row_groups == 3
    states = []
    for n, item in enumerate(items):
        want = src.read_arrays(item.source_episode)["observation.state"][item.start : item.end]
        np.testing.assert_array_equal(out.read_arrays(n)["observation.state"], want)
        meta = out.episodes[n]
        assert out.episode_table(n)["index"].to_pylist() == list(range(meta.dataset_from_index, meta.dataset_to_index))
        states.append(want)
    written = json.loads((tmp_path / "out/meta/stats.json").read_text())["observation.state"]
    as_written = {k: np.asarray(v, dtype=np.float32 if k in ("min", "max") else None) for k, v in written.items()}
    _assert_numpy_equal(as_written, np.concatenate(states))
    norm = compute_norm_stats(tmp_path / "out")  # streams all four data files
    np.testing.assert_array_equal(
        norm["state"].q01, np.quantile(np.concatenate(states).astype(np.float64), 0.01, axis=0)
    )


def test_batched_episode_rows_equal_one_write(source: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    items = [SubEpisode(e % 5, 0, LENGTHS[e % 5], f"part {e}") for e in range(6)]
    write_subepisodes(source, tmp_path / "one", items)
    monkeypatch.setattr(writer, "_EPISODE_ROWS_PER_WRITE", 4)
    write_subepisodes(source, tmp_path / "batched", items)
    one, batched = (
        pq.read_table(tmp_path / d / "meta/episodes/chunk-000/file-000.parquet") for d in ("one", "batched")
    )
    assert batched.equals(one)


def test_video_stats_are_the_count_weighted_combination(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    episodes = []
    for e, n in enumerate((3, 6, 2)):
        episode = _episode(e, n)
        episode.frames = {"observation.images.cam": rng.integers(0, 256, (n, 4, 6, 3), dtype=np.uint8)}
        episodes.append(episode)
    write_dataset(tmp_path / "d", fps=FPS, episodes=episodes)
    ds = LeRobotV3Dataset(tmp_path / "d")
    parts = [ds.episode_stats(e, ["observation.images.cam"])["observation.images.cam"] for e in range(3)]
    got = json.loads((tmp_path / "d/meta/stats.json").read_text())["observation.images.cam"]
    counts = np.array([3, 6, 2]).reshape(-1, 1, 1, 1)
    weights = counts / counts.sum()
    means = np.stack([p["mean"] for p in parts])
    mean = (weights * means).sum(axis=0)
    np.testing.assert_allclose(got["mean"], mean, rtol=1e-14)
    variance = (weights * (np.stack([p["std"] for p in parts]) ** 2 + (means - mean) ** 2)).sum(axis=0)
    np.testing.assert_allclose(got["std"], np.sqrt(variance), rtol=1e-12)
    np.testing.assert_allclose(got["q10"], (weights * np.stack([p["q10"] for p in parts])).sum(axis=0), rtol=1e-14)
    np.testing.assert_array_equal(got["min"], np.min(np.stack([p["min"] for p in parts]), axis=0))
    assert got["count"] == [11]
