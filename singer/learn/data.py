"""Streaming training batches from samples.parquet (+ heatmaps.parquet), in bounded memory.

The stream reads one row group at a time (only the columns it needs), joins the samples
and heatmaps files row by row (same row order; the sample ids are checked), and shuffles in
two levels: the order of row groups over all files, then rows inside a buffer of at most
`shuffle_buffer` + one row group. Both levels draw from `numpy.random.default_rng([seed,
epoch])`, so a (seed, epoch) pair always gives the same batches. Memory is bounded by the
buffer and the row-group size, not by the dataset: write the Parquet files with row groups
of a few hundred rows (e.g. `row_group_size=256`), ideally the same for both files, since a
heatmaps row group that straddles two sample row groups is decoded once per sample row group.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from singer.policy.history import HISTORY_DIM
from singer.policy.svnet import IMAGE_KINDS, command_state_from, images_to_tensor, vision_state_from
from singer.sim.frames import INPUT_DIM, STATE_DIM

SAMPLE_COLUMNS = ("sample_id", "branch_id", "state", "history", "expert_cmd", "mass_factor", "thrust_factor")
HEATMAP_COLUMNS = ("sample_id", "bearing", "elevation", "size")
DEFAULT_SHUFFLE_BUFFER = 2048


def split_branches(branch_ids, val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Split the distinct branch ids into (train, val), each sorted; no branch is in both.

    With 0 < val_fraction the validation set has round(val_fraction * n) branches, at least
    one, and the training set keeps at least one.
    """
    ids = np.unique(np.asarray(branch_ids, dtype=np.int64))
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    n = ids.size
    if val_fraction == 0.0:
        return [int(i) for i in ids], []
    if n < 2:
        raise ValueError(f"need at least 2 distinct branches to split off a validation set, got {n}")
    n_val = int(min(max(round(val_fraction * n), 1), n - 1))
    perm = np.random.default_rng(seed).permutation(n)
    val = np.sort(ids[perm[:n_val]])
    train = np.sort(ids[perm[n_val:]])
    return [int(i) for i in train], [int(i) for i in val]


def read_branch_ids(samples_paths: Sequence[Path]) -> np.ndarray:
    """The branch_id column of all samples files, concatenated (reads only that column)."""
    parts = [pq.read_table(p, columns=["branch_id"]).column("branch_id").to_numpy() for p in samples_paths]
    return np.concatenate(parts) if parts else np.zeros(0, np.int32)


def _fixed_list(col: pa.ChunkedArray | pa.Array, width: int, name: str) -> np.ndarray:
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if arr.null_count:
        raise ValueError(f"column {name!r} has {arr.null_count} null rows")
    flat = arr.flatten().to_numpy(zero_copy_only=False)
    if flat.size != len(arr) * width:
        raise ValueError(f"column {name!r} must hold {width} values per row, got {flat.size} for {len(arr)} rows")
    return flat.astype(np.float32, copy=False).reshape(len(arr), width)


def _binary_images(col: pa.ChunkedArray | pa.Array, shape: tuple[int, int, int], name: str) -> np.ndarray:
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    n = len(arr)
    if arr.null_count:
        raise ValueError(f"column {name!r} has {arr.null_count} null rows")
    if not (pa.types.is_binary(arr.type) or pa.types.is_large_binary(arr.type)):
        raise ValueError(f"column {name!r} must be binary, got {arr.type}")
    per_row = int(np.prod(shape))
    offset_type = np.int64 if pa.types.is_large_binary(arr.type) else np.int32
    _, offsets_buf, data_buf = arr.buffers()
    offsets = np.frombuffer(offsets_buf, dtype=offset_type)[arr.offset: arr.offset + n + 1]
    lengths = np.diff(offsets)
    if n and not np.all(lengths == per_row):
        bad = int(lengths[lengths != per_row][0])
        raise ValueError(f"column {name!r}: a row holds {bad} bytes, expected {per_row} for (H, W, C) = {shape}; "
                         "does policy.image_size match the stage that wrote the data?")
    if n == 0:
        return np.zeros((0, *shape), np.uint8)
    data = np.frombuffer(data_buf, dtype=np.uint8)[offsets[0]: offsets[-1]]
    return data.reshape(n, *shape)


class _RowRangeReader:
    """Reads rows [start, stop) of a Parquet file through its row groups, keeping one decoded."""

    def __init__(self, path: Path, columns: list[str]) -> None:
        self.path = Path(path)
        self.file = pq.ParquetFile(self.path)
        self.columns = columns
        sizes = [self.file.metadata.row_group(i).num_rows for i in range(self.file.num_row_groups)]
        self.starts = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self._cached: tuple[int, pa.Table] | None = None

    def _group(self, i: int) -> pa.Table:
        if self._cached is None or self._cached[0] != i:
            self._cached = (i, self.file.read_row_group(i, columns=self.columns))
        return self._cached[1]

    def read(self, start: int, stop: int) -> pa.Table:
        first = int(np.searchsorted(self.starts, start, side="right") - 1)
        pieces = []
        i = first
        while i < len(self.starts) - 1 and self.starts[i] < stop:
            g = self._group(i)
            lo = max(start, self.starts[i]) - self.starts[i]
            hi = min(stop, self.starts[i + 1]) - self.starts[i]
            pieces.append(g.slice(int(lo), int(hi - lo)))
            i += 1
        return pa.concat_tables(pieces) if len(pieces) > 1 else pieces[0]


class ParquetSampleStream:
    """An iterable over dict batches of torch tensors (see `__iter__` for the keys).

    samples_paths / heatmaps_paths: lists of files, the i-th heatmaps file row-aligned with
    the i-th samples file (heatmaps_paths may be None for an RGB policy without centroids).
    image_size is (W, H). filter_branch_ids keeps only rows of those branches (train / val
    split). load_images=False skips the image columns (the history-net phase needs none).
    """

    def __init__(
        self,
        samples_paths: Sequence[Path],
        heatmaps_paths: Sequence[Path] | None,
        *,
        image_kind: str = "heatmap",
        image_size: tuple[int, int],
        batch_size: int = 64,
        shuffle: bool = False,
        seed: int = 0,
        epoch: int = 0,
        filter_branch_ids=None,
        shuffle_buffer: int = DEFAULT_SHUFFLE_BUFFER,
        load_images: bool = True,
        drop_last: bool = False,
        load_arrival: bool = False,
    ) -> None:
        self.samples_paths = [Path(p) for p in samples_paths]
        self.heatmaps_paths = None if heatmaps_paths is None else [Path(p) for p in heatmaps_paths]
        if not self.samples_paths:
            raise ValueError("ParquetSampleStream needs at least one samples file")
        if self.heatmaps_paths is not None and len(self.heatmaps_paths) != len(self.samples_paths):
            raise ValueError(f"{len(self.samples_paths)} samples files but {len(self.heatmaps_paths)} heatmaps files; they pair up one to one")
        if image_kind not in IMAGE_KINDS:
            raise ValueError(f"image_kind must be one of {IMAGE_KINDS}, got {image_kind!r}")
        if load_images and image_kind == "heatmap" and self.heatmaps_paths is None:
            raise ValueError("image_kind='heatmap' needs heatmaps_paths")
        w, h = (int(v) for v in image_size)
        if w < 1 or h < 1:
            raise ValueError(f"image_size must be positive (W, H), got {image_size}")
        if batch_size < 1 or shuffle_buffer < 1:
            raise ValueError(f"batch_size and shuffle_buffer must be >= 1, got {batch_size}, {shuffle_buffer}")
        self.image_kind = image_kind
        self.image_size = (w, h)
        self.batch_size = int(batch_size)
        self.shuffle = bool(shuffle)
        self.seed = int(seed)
        self.epoch = int(epoch)
        self.filter_branch_ids = None if filter_branch_ids is None else np.unique(np.asarray(list(filter_branch_ids), dtype=np.int64))
        self.shuffle_buffer = max(int(shuffle_buffer), self.batch_size)
        self.load_images = bool(load_images)
        self.drop_last = bool(drop_last)
        self.load_arrival = bool(load_arrival)
        self.peak_buffered_rows = 0  # the largest number of rows held at once, over all iterations
        self._check_files()

    # -- setup ------------------------------------------------------------------------------
    def _sample_columns(self) -> list[str]:
        cols = list(SAMPLE_COLUMNS)
        if self.load_images and self.image_kind == "rgb":
            cols.append("rgb")
        if self.load_arrival:
            cols.append("arrival")  # the declared-arrival label (see singer.policy.arrival)
        return cols

    def _heatmap_columns(self) -> list[str]:
        cols = list(HEATMAP_COLUMNS)
        if self.load_images and self.image_kind == "heatmap":
            cols.append("heatmap_turbo")
        return cols

    def _check_files(self) -> None:
        self._row_counts = []
        for i, sp in enumerate(self.samples_paths):
            if not sp.is_file():
                raise FileNotFoundError(f"samples file not found: {sp}")
            meta = pq.ParquetFile(sp)
            missing = set(self._sample_columns()) - set(meta.schema_arrow.names)
            if missing:
                raise ValueError(f"{sp}: missing columns {sorted(missing)}")
            rows = meta.metadata.num_rows
            self._row_counts.append(rows)
            if self.heatmaps_paths is not None:
                hp = self.heatmaps_paths[i]
                if not hp.is_file():
                    raise FileNotFoundError(f"heatmaps file not found: {hp}")
                hmeta = pq.ParquetFile(hp)
                missing = set(self._heatmap_columns()) - set(hmeta.schema_arrow.names)
                if missing:
                    raise ValueError(f"{hp}: missing columns {sorted(missing)}")
                if hmeta.metadata.num_rows != rows:
                    raise ValueError(f"{hp} has {hmeta.metadata.num_rows} rows but {sp} has {rows}; they must be row-aligned")

    @property
    def total_rows(self) -> int:
        """Rows in the files, before the branch filter."""
        return int(sum(self._row_counts))

    def count_rows(self) -> int:
        """Rows that pass the branch filter (reads only the branch_id column)."""
        ids = read_branch_ids(self.samples_paths)
        if self.filter_branch_ids is None:
            return int(ids.size)
        return int(np.isin(ids, self.filter_branch_ids).sum())

    def _group_may_match(self, pf: pq.ParquetFile, group: int, branch_col: int) -> bool:
        if self.filter_branch_ids is None:
            return True
        stats = pf.metadata.row_group(group).column(branch_col).statistics
        if stats is None or not stats.has_min_max:
            return True
        lo, hi = np.searchsorted(self.filter_branch_ids, [stats.min, stats.max + 1])
        return bool(hi > lo)

    # -- reading ----------------------------------------------------------------------------
    def _chunks(self, rng: np.random.Generator | None) -> Iterator[dict[str, np.ndarray]]:
        sample_files = [pq.ParquetFile(p) for p in self.samples_paths]
        heat_readers = None
        if self.heatmaps_paths is not None:
            heat_readers = [_RowRangeReader(p, self._heatmap_columns()) for p in self.heatmaps_paths]
        units = []
        for fi, pf in enumerate(sample_files):
            branch_col = pf.schema_arrow.names.index("branch_id")
            starts = 0
            for g in range(pf.num_row_groups):
                n = pf.metadata.row_group(g).num_rows
                if n and self._group_may_match(pf, g, branch_col):
                    units.append((fi, g, starts, starts + n))
                starts += n
        if rng is not None:
            units = [units[i] for i in rng.permutation(len(units))]
        w, h = self.image_size
        for fi, g, start, stop in units:
            table = sample_files[fi].read_row_group(g, columns=self._sample_columns())
            chunk = {
                "sample_id": table.column("sample_id").to_numpy().astype(np.int64),
                "branch_id": table.column("branch_id").to_numpy().astype(np.int64),
                "state": _fixed_list(table.column("state"), STATE_DIM, "state"),
                "history": _fixed_list(table.column("history"), HISTORY_DIM, "history"),
                "target": _fixed_list(table.column("expert_cmd"), INPUT_DIM, "expert_cmd"),
                "mass_thrust": np.stack([table.column("mass_factor").to_numpy(), table.column("thrust_factor").to_numpy()], 1).astype(np.float32),
            }
            if self.load_images and self.image_kind == "rgb":
                chunk["image"] = _binary_images(table.column("rgb"), (h, w, 3), "rgb")
            if self.load_arrival:
                chunk["arrival"] = table.column("arrival").to_numpy().astype(np.float32)
            if heat_readers is not None:
                ht = heat_readers[fi].read(start, stop)
                hid = ht.column("sample_id").to_numpy().astype(np.int64)
                if not np.array_equal(hid, chunk["sample_id"]):
                    k = int(np.flatnonzero(hid != chunk["sample_id"])[0])
                    raise ValueError(f"{self.heatmaps_paths[fi]} is not row-aligned with {self.samples_paths[fi]}: "
                                     f"row {start + k} has sample_id {hid[k]} vs {chunk['sample_id'][k]}")
                chunk["centroid"] = np.stack([ht.column(c).to_numpy() for c in ("bearing", "elevation", "size")], 1).astype(np.float32)
                if self.load_images and self.image_kind == "heatmap":
                    chunk["image"] = _binary_images(ht.column("heatmap_turbo"), (h, w, 3), "heatmap_turbo")
            if self.filter_branch_ids is not None:
                keep = np.isin(chunk["branch_id"], self.filter_branch_ids)
                if not keep.all():
                    chunk = {k: v[keep] for k, v in chunk.items()}
            if len(chunk["sample_id"]):
                yield chunk

    def _to_batch(self, rows: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        state = rows["state"]
        batch = {
            "sample_id": torch.from_numpy(rows["sample_id"].copy()),
            "branch_id": torch.from_numpy(rows["branch_id"].copy()),
            "state": torch.from_numpy(state.copy()),
            "vision_state": torch.from_numpy(np.ascontiguousarray(vision_state_from(state))),
            "command_state": torch.from_numpy(np.ascontiguousarray(command_state_from(state))),
            "history": torch.from_numpy(rows["history"].copy()),
            "target": torch.from_numpy(rows["target"].copy()),
            "mass_thrust": torch.from_numpy(rows["mass_thrust"].copy()),
        }
        if "centroid" in rows:
            batch["centroid"] = torch.from_numpy(rows["centroid"].copy())
        if "arrival" in rows:
            batch["arrival"] = torch.from_numpy(rows["arrival"].copy())
        if "image" in rows:
            batch["image"] = images_to_tensor(rows["image"])
        return batch

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        """Yields dicts: image (B, 3, H, W) float32 in [0, 1] (if load_images), vision_state
        (B, 5), command_state (B, 8), history (B, 75), centroid (B, 3) (if heatmaps given),
        target (B, 4) expert command, mass_thrust (B, 2), arrival (B,) float32 (if
        load_arrival), plus state (B, 10), sample_id and branch_id (B,) int64."""
        rng = np.random.default_rng([self.seed, self.epoch]) if self.shuffle else None
        bs = self.batch_size
        buf: dict[str, np.ndarray] | None = None

        def take(b, idx):
            return {k: v[idx] for k, v in b.items()}

        for chunk in self._chunks(rng):
            buf = chunk if buf is None else {k: np.concatenate([buf[k], chunk[k]]) for k in buf}
            n = len(buf["sample_id"])
            self.peak_buffered_rows = max(self.peak_buffered_rows, n)
            if self.shuffle:
                if n < self.shuffle_buffer:
                    continue
                buf = take(buf, rng.permutation(n))
                # Emit down to half the buffer; the rest mixes with the next row groups.
                n_emit = ((n - self.shuffle_buffer // 2) // bs) * bs
            else:
                n_emit = (n // bs) * bs
            for s in range(0, n_emit, bs):
                yield self._to_batch(take(buf, slice(s, s + bs)))
            buf = take(buf, slice(n_emit, n))
        if buf is None:
            return
        n = len(buf["sample_id"])
        if self.shuffle and n:
            buf = take(buf, rng.permutation(n))
        for s in range(0, n, bs):
            if self.drop_last and s + bs > n:
                break
            yield self._to_batch(take(buf, slice(s, s + bs)))


def training_streams(samples, heatmaps, *, image_kind, image_size, batch_size, seed, train_ids, val_ids,
                     load_images=True, images_once=False, load_arrival=False):
    """Factories epoch -> batches for the train and validation splits.

    images_once: decode images in the first epoch only (the frozen-vision feature cache of
    DAgger's retraining serves the later epochs by sample id).
    """
    def make(ids, shuffle):
        return lambda epoch: ParquetSampleStream(samples, heatmaps, image_kind=image_kind, image_size=image_size,
                                                 batch_size=batch_size, shuffle=shuffle, seed=seed, epoch=epoch,
                                                 filter_branch_ids=ids,
                                                 load_images=load_images and (epoch == 1 or not images_once),
                                                 load_arrival=load_arrival)
    return make(train_ids, True), make(val_ids, False)
