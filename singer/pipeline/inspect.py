"""`singer show`: what an artifact is (format, size) and a summary of its content.

Parquet: schema, row count, first rows. JSON: the content. MCAP: channels and message counts.
safetensors: tensor names, dtypes and shapes (read from the header; nothing is unpickled or
loaded). PLY: the header. Text: the first lines. Heavy readers (pyarrow, mcap) are imported
only here, only when needed.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

HEAD_ROWS = 5
TEXT_LINES = 20
JSON_LIMIT = 64 * 1024

_EXTENSIONS = {
    ".parquet": "parquet", ".json": "json", ".mcap": "mcap", ".safetensors": "safetensors",
    ".ply": "ply", ".png": "png", ".jpg": "jpeg", ".jpeg": "jpeg", ".yaml": "yaml", ".yml": "yaml",
    ".md": "text", ".txt": "text", ".csv": "text", ".npz": "npz", ".npy": "npy", ".svg": "text",
}


def detect_format(path: Path, file_name: str | None) -> str:
    if file_name:
        suffix = Path(file_name).suffix.lower()
        if suffix in _EXTENSIONS:
            return _EXTENSIONS[suffix]
    with open(path, "rb") as handle:
        head = handle.read(16)
    if head.startswith(b"PAR1"):
        return "parquet"
    if head.startswith(b"\x89MCAP"):
        return "mcap"
    if head.startswith(b"\x89PNG"):
        return "png"
    if head.startswith(b"ply\n") or head.startswith(b"ply\r\n"):
        return "ply"
    if head.lstrip()[:1] in (b"{", b"["):
        try:
            json.loads(path.read_bytes())
            return "json"
        except ValueError:
            pass
    return "binary"


def _plain(value: Any, depth: int = 0) -> Any:
    """JSON-able, size-bounded rendering of a cell value."""
    if isinstance(value, (bytes, bytearray)):
        return f"<{len(value)} bytes>"
    if isinstance(value, (list, tuple)):
        if len(value) > 8:
            return [_plain(v, depth + 1) for v in value[:8]] + [f"... ({len(value)} items)"]
        return [_plain(v, depth + 1) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v, depth + 1) for k, v in value.items()}
    if isinstance(value, float) and value != value:
        return "NaN"
    if value is None or isinstance(value, (int, float, str, bool)):
        return value
    return str(value)


def describe(path: Path, file_name: str | None) -> dict:
    """{"format", "rows"?, "columns"?, ...details} for one stored file."""
    fmt = detect_format(path, file_name)
    info: dict[str, Any] = {"format": fmt}
    try:
        if fmt == "parquet":
            import pyarrow.parquet as pq

            parquet = pq.ParquetFile(path)
            schema = parquet.schema_arrow
            info["rows"] = parquet.metadata.num_rows
            info["columns"] = list(schema.names)
            info["schema"] = [{"name": f.name, "type": str(f.type)} for f in schema]
            head = parquet.read_row_group(0).slice(0, HEAD_ROWS).to_pylist() if parquet.num_row_groups else []
            info["head"] = [_plain(row) for row in head]
        elif fmt == "json":
            data = path.read_bytes()
            info["content"] = json.loads(data) if len(data) <= JSON_LIMIT else f"<{len(data)} bytes of JSON; use `singer export`>"
        elif fmt == "mcap":
            info["channels"] = _mcap_channels(path)
        elif fmt == "safetensors":
            with open(path, "rb") as handle:
                (length,) = struct.unpack("<Q", handle.read(8))
                header = json.loads(handle.read(length))
            meta = header.pop("__metadata__", None)
            info["tensors"] = [{"name": k, "dtype": v["dtype"], "shape": v["shape"]} for k, v in sorted(header.items())]
            if meta:
                info["metadata"] = meta
        elif fmt == "ply":
            with open(path, "rb") as handle:
                lines = []
                for raw in handle:
                    line = raw.decode("ascii", errors="replace").rstrip()
                    lines.append(line)
                    if line == "end_header" or len(lines) > 200:
                        break
            info["header"] = lines
            vertex = [l for l in lines if l.startswith("element vertex")]
            if vertex:
                info["rows"] = int(vertex[0].split()[-1])
            info["columns"] = [l.split()[-1] for l in lines if l.startswith("property")]
        elif fmt == "png":
            with open(path, "rb") as handle:
                head = handle.read(24)
            width, height = struct.unpack(">II", head[16:24])
            info["width"], info["height"] = width, height
        elif fmt in ("text", "yaml"):
            with open(path, "r", encoding="utf-8", errors="replace") as handle:
                info["head"] = [line.rstrip("\n") for _, line in zip(range(TEXT_LINES), handle)]
        elif fmt == "npy":
            with open(path, "rb") as handle:
                info["header"] = handle.read(128).split(b"\n")[0][10:].decode("latin-1").strip()
    except Exception as error:  # a damaged or unusual file still gets its hash and size shown
        info["error"] = f"{type(error).__name__}: {error}"
    return info


def _mcap_channels(path: Path) -> list[dict]:
    from mcap.reader import make_reader

    with open(path, "rb") as handle:
        reader = make_reader(handle)
        summary = reader.get_summary()
        if summary is not None and summary.statistics is not None:
            counts = summary.statistics.channel_message_counts
            channels = summary.channels
            schemas = summary.schemas
        else:
            counts, channels, schemas = {}, {}, {}
            for schema, channel, _message in reader.iter_messages():
                channels[channel.id] = channel
                if schema is not None:
                    schemas[schema.id] = schema
                counts[channel.id] = counts.get(channel.id, 0) + 1
    out = []
    for cid, channel in sorted(channels.items()):
        schema = schemas.get(channel.schema_id)
        out.append({
            "topic": channel.topic,
            "schema": schema.name if schema is not None else None,
            "encoding": channel.message_encoding,
            "messages": int(counts.get(cid, 0)),
        })
    return out


def show_entry(label: str, out: dict, path: Path) -> dict:
    name = label.rsplit(".", 1)[-1] if "." in label else label
    entry = {"name": name, "target": label, "hash": out["hash"], "size": out.get("size", path.stat().st_size), "file": out.get("file")}
    entry.update(describe(path, out.get("file")))
    return entry


def format_text(entry: dict) -> str:
    lines = [f"{entry['target']}  {entry['hash']}  {_size(entry['size'])}  {entry['format']}" + (f"  ({entry['file']})" if entry.get("file") else "")]
    if "error" in entry:
        lines.append(f"  unreadable: {entry['error']}")
    if "rows" in entry:
        lines.append(f"  rows: {entry['rows']}")
    if "schema" in entry:
        lines.append("  schema: " + ", ".join(f"{f['name']}: {f['type']}" for f in entry["schema"]))
    if entry.get("format") == "parquet" and entry.get("head"):
        lines.append("  head:")
        lines.extend("    " + json.dumps(row, default=str) for row in entry["head"])
    if "content" in entry:
        text = json.dumps(entry["content"], indent=2, sort_keys=True, default=str)
        lines.extend("  " + line for line in text.splitlines()[:200])
    if "channels" in entry:
        lines.append("  channels:")
        lines.extend(f"    {c['topic']}  {c['schema']}  {c['encoding']}  {c['messages']} messages" for c in entry["channels"])
    if "tensors" in entry:
        lines.extend(f"  {t['name']}  {t['dtype']}  {t['shape']}" for t in entry["tensors"])
    if "header" in entry and isinstance(entry["header"], list):
        lines.extend("  " + l for l in entry["header"])
    elif "header" in entry:
        lines.append("  " + entry["header"])
    if entry.get("format") in ("text", "yaml"):
        lines.extend("  " + l for l in entry.get("head", []))
    if "width" in entry:
        lines.append(f"  {entry['width']} x {entry['height']}")
    return "\n".join(lines)


def _size(count: int) -> str:
    value = float(count)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if value < 1024 or unit == "GiB":
            return f"{value:.0f} {unit}" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1024
    return f"{count} B"
