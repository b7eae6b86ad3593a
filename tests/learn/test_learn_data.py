import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from singer.learn.data import ParquetSampleStream, read_branch_ids, split_branches
from singer.learn.synthetic import write_synthetic_dataset

SIZE = (24, 18)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    d = tmp_path_factory.mktemp("synthetic")
    return write_synthetic_dataset(d, n_branches=12, steps_per_branch=25, image_size=SIZE, row_group_size=32)


def _stream(dataset, **kw):
    sp, hp = dataset
    args = dict(image_size=SIZE, batch_size=16)
    args.update(kw)
    return ParquetSampleStream([sp], [hp], **args)


def test_split_branches_is_disjoint_deterministic_and_covers_all():
    ids = np.repeat(np.arange(20), 7)
    train, val = split_branches(ids, 0.25, seed=3)
    assert len(val) == 5 and not set(train) & set(val) and sorted(train + val) == list(range(20))
    assert split_branches(ids, 0.25, seed=3) == (train, val)
    assert split_branches(ids, 0.25, seed=4) != (train, val)
    assert split_branches([1, 2], 0.01, 0)[1] != []  # at least one validation branch
    with pytest.raises(ValueError, match="val_fraction"):
        split_branches(ids, 1.0, 0)


def test_batches_carry_the_rows_of_both_files(dataset):
    sp, hp = dataset
    samples, heat = pq.read_table(sp), pq.read_table(hp)
    batch = next(iter(_stream(dataset)))
    w, h = SIZE
    assert batch["image"].shape == (16, 3, h, w) and batch["image"].dtype == torch.float32
    assert batch["vision_state"].shape == (16, 5) and batch["command_state"].shape == (16, 8)
    assert batch["history"].shape == (16, 75) and batch["centroid"].shape == (16, 3)
    assert batch["target"].shape == (16, 4) and batch["mass_thrust"].shape == (16, 2)
    row = 5
    turbo = np.frombuffer(heat.column("heatmap_turbo")[row].as_py(), np.uint8).reshape(h, w, 3)
    np.testing.assert_allclose(batch["image"][row].permute(1, 2, 0).numpy(), turbo / 255.0, atol=1e-7)
    state = np.array(samples.column("state")[row].as_py(), np.float32)
    np.testing.assert_array_equal(batch["command_state"][row].numpy(), state[[2, 3, 4, 5, 6, 7, 8, 9]])
    np.testing.assert_array_equal(batch["target"][row].numpy(), np.array(samples.column("expert_cmd")[row].as_py(), np.float32))
    assert batch["centroid"][row, 0].item() == pytest.approx(heat.column("bearing")[row].as_py())
    rgb = next(iter(_stream(dataset, image_kind="rgb")))["image"][row]
    expected = np.frombuffer(samples.column("rgb")[row].as_py(), np.uint8).reshape(h, w, 3)
    np.testing.assert_allclose(rgb.permute(1, 2, 0).numpy(), expected / 255.0, atol=1e-7)


def test_shuffle_is_deterministic_per_epoch_and_complete(dataset):
    def ids(stream):
        return torch.cat([b["sample_id"] for b in stream]).tolist()

    a = ids(_stream(dataset, shuffle=True, seed=1, epoch=1, shuffle_buffer=64))
    assert ids(_stream(dataset, shuffle=True, seed=1, epoch=1, shuffle_buffer=64)) == a
    b = ids(_stream(dataset, shuffle=True, seed=1, epoch=2, shuffle_buffer=64))
    assert a != b and sorted(a) == sorted(b) == list(range(300))
    assert ids(_stream(dataset)) == list(range(300))


def test_memory_is_bounded_by_buffer_and_row_group(dataset):
    stream = _stream(dataset, shuffle=True, shuffle_buffer=64)
    n = sum(len(b["sample_id"]) for b in stream)
    assert n == 300
    assert stream.peak_buffered_rows <= 64 + 32  # buffer + one row group, never the 300 rows
    plain = _stream(dataset)
    sum(1 for _ in plain)
    assert plain.peak_buffered_rows < 16 + 32


def test_branch_filter(dataset):
    sp, _ = dataset
    train, val = split_branches(read_branch_ids([sp]), 0.25, seed=0)
    stream = _stream(dataset, filter_branch_ids=val, shuffle=True)
    got = torch.cat([b["branch_id"] for b in stream])
    assert set(got.tolist()) == set(val) and len(got) == 25 * len(val) == stream.count_rows()
    assert stream.total_rows == 300


def test_heatmaps_with_other_row_groups_still_align(tmp_path, dataset):
    sp, hp = dataset
    regrouped = tmp_path / "heatmaps.parquet"
    pq.write_table(pq.read_table(hp), regrouped, row_group_size=50)
    a = [b["centroid"] for b in ParquetSampleStream([sp], [regrouped], image_size=SIZE, batch_size=16, shuffle=True, seed=2)]
    b = [b["centroid"] for b in ParquetSampleStream([sp], [hp], image_size=SIZE, batch_size=16, shuffle=True, seed=2)]
    torch.testing.assert_close(torch.cat(a), torch.cat(b))


def test_misalignment_and_wrong_size_are_named(tmp_path, dataset):
    sp, hp = dataset
    t = pq.read_table(hp)
    shuffled = t.take(np.r_[1, 0, np.arange(2, t.num_rows)])
    pq.write_table(shuffled, tmp_path / "bad.parquet")
    with pytest.raises(ValueError, match="row-aligned"):
        list(ParquetSampleStream([sp], [tmp_path / "bad.parquet"], image_size=SIZE))
    pq.write_table(t.slice(0, 10), tmp_path / "short.parquet")
    with pytest.raises(ValueError, match="row-aligned"):
        ParquetSampleStream([sp], [tmp_path / "short.parquet"], image_size=SIZE)
    with pytest.raises(ValueError, match="image_size"):
        list(ParquetSampleStream([sp], [hp], image_size=(32, 18)))
    with pytest.raises(ValueError, match="heatmaps_paths"):
        ParquetSampleStream([sp], None, image_size=SIZE)
