"""Read and write scenes as a standard 3DGS PLY plus a YAML of metadata beside it.

PLY vertex properties (binary little-endian when written; binary big-endian and ascii are
read too):

    x y z                      mean, metres
    nx ny nz                   optional, ignored (3DGS writes zeros)
    f_dc_0 f_dc_1 f_dc_2       SH DC per channel
    f_rest_0 .. f_rest_{3(K-1)-1}   higher SH bands, channel-major: all of red, then green, blue
    opacity                    logit
    scale_0 scale_1 scale_2    log of the standard deviations
    rot_0 .. rot_3             quaternion w, x, y, z (normalized on load)
    label                      optional int: index into the YAML's label_names

nerfstudio's splatfacto export with `ply_color_mode=rgb` (and open3d-written clouds) carry
`red green blue` instead of `f_dc_*`: integer types are scaled by their maximum (uchar / 255),
float types are taken as [0, 1]; they become DC = (rgb - 0.5) / SH_C0.

YAML (same stem + `.yaml` by default):

    name: room-seed0
    label_names: [floor, wall, ...]      # required when the PLY has `label`
    bounds: [[x0, y0, z0], [x1, y1, z1]]
    start_regions: {seen: [[..], [..]], unseen: [[..], [..]]}   # optional
    absent_queries: [red chair, blue bicycle]   # optional: queries naming nothing here
    distractors: {green clock: [red clock]}     # optional: target query -> look-alike labels
    targets:
      - {query: green clock, label: green clock, centroid: [x, y, z], r1: 2.0, r2: 0.45}

A target's `label` (default: its query) must name a label; `centroid` defaults to the mean
of that label's Gaussians. A PLY without `label` loads with the single label "scene", and its
targets must then give `centroid`.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import yaml

from .scene import SH_C0, Scene, Target, absent_query_clashes

UNLABELED = "scene"
_MAX_HEADER_BYTES = 1 << 20
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_REQUIRED = ["x", "y", "z", "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


class SceneFormatError(ValueError):
    """A scene file is malformed; the CLI exits with `exit_code`."""

    exit_code = 2


# ---------------------------------------------------------------------------- reading
def _parse_header(path: Path, raw: bytes):
    if not raw.startswith(b"ply"):
        raise SceneFormatError(f"{path}: bad header: not a PLY file (does not start with 'ply')")
    end = re.search(rb"end_header\r?\n", raw[:_MAX_HEADER_BYTES])
    if end is None:
        raise SceneFormatError(f"{path}: bad header: no 'end_header' line")
    lines = raw[:end.start()].decode("ascii", errors="replace").splitlines()
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    for number, line in enumerate(lines[1:], start=2):
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            if len(words) != 3 or words[1] not in ("binary_little_endian", "binary_big_endian", "ascii"):
                raise SceneFormatError(f"{path}: bad header line {number}: unsupported format {line!r}")
            fmt = words[1]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise SceneFormatError(f"{path}: bad header line {number}: {line!r}")
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise SceneFormatError(f"{path}: bad header line {number}: property before any element")
            if words[1] == "list":
                elements[-1][2].append((words[-1], "list"))
                continue
            if len(words) != 3 or words[1] not in _PLY_TYPES:
                raise SceneFormatError(f"{path}: bad header line {number}: unsupported property {line!r}")
            elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
        else:
            raise SceneFormatError(f"{path}: bad header line {number}: unknown keyword {words[0]!r}")
    if fmt is None:
        raise SceneFormatError(f"{path}: bad header: no 'format' line")
    if not elements or elements[0][0] != "vertex":
        raise SceneFormatError(f"{path}: bad header: the first element must be 'vertex'")
    name, count, props = elements[0]
    if any(kind == "list" for _, kind in props):
        raise SceneFormatError(f"{path}: bad header: list properties in 'vertex' are not supported")
    names = [p for p, _ in props]
    duplicates = sorted({p for p in names if names.count(p) > 1})
    if duplicates:
        raise SceneFormatError(f"{path}: bad header: duplicate vertex properties {duplicates}")
    return fmt, count, props, len(elements) > 1, end.end()


def _read_vertices(path: Path) -> np.ndarray:
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SceneFormatError(f"{path}: cannot read PLY ({exc.strerror or exc})") from exc
    fmt, count, props, more_elements, body_start = _parse_header(path, raw)
    body = raw[body_start:]
    if fmt == "ascii":
        rows = body.split(b"\n")
        rows = [r for r in rows if r.strip()][:count]
        if len(rows) < count:
            raise SceneFormatError(f"{path}: truncated data: expected {count} vertex lines, got {len(rows)}")
        try:
            table = np.array([r.split() for r in rows], dtype=np.float64)
        except ValueError as exc:
            raise SceneFormatError(f"{path}: malformed ascii vertex data ({exc})") from exc
        if table.ndim != 2 or table.shape[1] != len(props):
            raise SceneFormatError(f"{path}: malformed ascii vertex data: expected {len(props)} values per line")
        out = np.empty(count, dtype=[(n, t) for n, t in props])
        for i, (n, _) in enumerate(props):
            out[n] = table[:, i]
        return out
    order = "<" if fmt == "binary_little_endian" else ">"
    dtype = np.dtype([(n, order + t) for n, t in props])
    expected = count * dtype.itemsize
    if len(body) < expected:
        raise SceneFormatError(f"{path}: truncated data: expected {expected} bytes of vertex data, got {len(body)}")
    if len(body) > expected and not more_elements:
        hint = ""
        if "colors" in dtype.names:
            hint = (" (a single 'colors' property with three values per vertex: the nerfstudio exporter "
                    "bug #3377; re-export with ply_color_mode=rgb)")
        raise SceneFormatError(f"{path}: malformed data: expected {expected} bytes of vertex data, "
                               f"got {len(body)}{hint}")
    return np.frombuffer(body, dtype=dtype, count=count)


def _colors_to_dc(path: Path, vertices: np.ndarray) -> np.ndarray:
    channels = []
    for name in ("red", "green", "blue"):
        column = vertices[name]
        if column.dtype.kind in "ui":
            channels.append(column.astype(np.float64) / np.iinfo(column.dtype).max)
        else:
            channels.append(column.astype(np.float64))
    rgb = np.stack(channels, axis=1)
    if not np.all(np.isfinite(rgb)):
        raise SceneFormatError(f"{path}: NaN or infinite values in property red/green/blue")
    return ((rgb - 0.5) / SH_C0)[:, None, :]


def _gaussians_from_vertices(path: Path, v: np.ndarray) -> dict:
    names = set(v.dtype.names)
    missing = [p for p in _REQUIRED if p not in names]
    has_dc = {"f_dc_0", "f_dc_1", "f_dc_2"} <= names
    has_rgb = {"red", "green", "blue"} <= names
    if not has_dc and not has_rgb:
        missing.append("f_dc_0..2 (or red/green/blue)")
    if missing:
        raise SceneFormatError(f"{path}: missing property {', '.join(missing)}")
    n = v.shape[0]
    if n == 0:
        raise SceneFormatError(f"{path}: no Gaussians (element vertex 0)")

    def column(*props):
        arr = np.stack([v[p].astype(np.float64) for p in props], axis=1)
        bad = ~np.isfinite(arr)
        if bad.any():
            prop = props[int(np.argwhere(bad)[0, 1])]
            raise SceneFormatError(f"{path}: NaN or infinite values in property {prop} "
                                   f"({int(bad.any(axis=1).sum())} Gaussians)")
        return arr

    means = column("x", "y", "z")
    opacity = column("opacity")[:, 0]
    log_scales = column("scale_0", "scale_1", "scale_2")
    quats = column("rot_0", "rot_1", "rot_2", "rot_3")
    norms = np.linalg.norm(quats, axis=1)
    if np.any(norms < 1e-12):
        raise SceneFormatError(f"{path}: zero-length quaternion in rot_0..3 "
                               f"({int((norms < 1e-12).sum())} Gaussians)")
    # Renormalize only what is off unit length, so a written scene reads back bit for bit.
    off = np.abs(norms - 1.0) > 1e-6
    quats[off] /= norms[off, None]

    if has_dc:
        dc = column("f_dc_0", "f_dc_1", "f_dc_2")[:, None, :]
        rest_names = sorted((p for p in names if p.startswith("f_rest_")), key=lambda p: int(p[7:]) if p[7:].isdigit() else -1)
        if rest_names:
            if rest_names != [f"f_rest_{i}" for i in range(len(rest_names))]:
                raise SceneFormatError(f"{path}: f_rest_* properties are not numbered 0..{len(rest_names) - 1}")
            bands = len(rest_names) // 3 + 1  # coefficients per channel, DC included
            if len(rest_names) % 3 or math.isqrt(bands) ** 2 != bands:
                raise SceneFormatError(f"{path}: {len(rest_names)} f_rest_* properties do not form full SH bands")
            per_channel = len(rest_names) // 3
            rest = column(*rest_names).reshape(n, 3, per_channel).transpose(0, 2, 1)
            sh = np.concatenate([dc, rest], axis=1)
        else:
            sh = dc
    else:
        sh = _colors_to_dc(path, v)

    labels = None
    if "label" in names:
        if v["label"].dtype.kind not in "ui":
            raise SceneFormatError(f"{path}: property label must be an integer type, got {v['label'].dtype}")
        labels = v["label"].astype(np.int64)
    return dict(means=means, opacity=opacity, log_scales=log_scales, quats=quats, sh=sh, labels=labels)


def _box(path: Path, value, what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise SceneFormatError(f"{path}: {what} must be [[x0, y0, z0], [x1, y1, z1]] numbers ({exc})") from exc
    if arr.shape != (2, 3) or not np.all(np.isfinite(arr)):
        raise SceneFormatError(f"{path}: {what} must be [[x0, y0, z0], [x1, y1, z1]], got {value!r}")
    if not np.all(arr[1] >= arr[0]):
        raise SceneFormatError(f"{path}: {what} has a high corner below its low corner: {value!r}")
    return arr


def _read_metadata(path: Path) -> dict:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise SceneFormatError(f"{path}: scene metadata file not found") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneFormatError(f"{path}: cannot read scene metadata ({exc})") from exc
    try:
        meta = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise SceneFormatError(f"{path}: malformed YAML ({exc})") from exc
    if not isinstance(meta, dict):
        raise SceneFormatError(f"{path}: scene metadata must be a mapping, got {type(meta).__name__}")
    known = {"name", "label_names", "bounds", "start_regions", "targets", "absent_queries", "distractors",
             *SCAN_KEYS}
    unknown = sorted(set(meta) - known)
    if unknown:
        raise SceneFormatError(f"{path}: unknown keys {unknown}; expected some of {sorted(known)}")
    if "bounds" not in meta:
        raise SceneFormatError(f"{path}: missing key 'bounds'")
    return meta


SCAN_KEYS = ("transform", "crop", "regions", "background", "collision_max_scale_m")  # singer.sim.scan


def _bring_in(ply_path: Path, yaml_path: Path, g: dict, meta: dict, labels_path) -> dict:
    """The capture's Gaussians in the world frame: the YAML's transform, a label file, the crop
    and the region labels, in that order (`singer.sim.scan`). Returns `g` with `labels` and, if
    anything labelled them, `label_names`."""
    from singer.sim import scan

    try:
        if meta.get("transform") is not None:
            g = scan.apply_transform(g, scan.parse_transform(meta["transform"]))
        if labels_path is not None:
            names = meta.get("label_names")
            if not isinstance(names, list) or not names or not all(isinstance(v, str) for v in names):
                raise scan.ScanError("scene.labels is given: the YAML's label_names must name its values")
            g = {**g, "labels": scan.label_file(labels_path, g["means"].shape[0], names), "label_names": list(names)}
        if meta.get("crop") is not None:
            keep = scan.crop_mask(meta["crop"], np.asarray(g["means"]))
            g = {k: (v[keep] if isinstance(v, np.ndarray) and v.shape[:1] == keep.shape else v) for k, v in g.items()}
        if meta.get("regions") is not None:
            n = g["means"].shape[0]
            background = str(meta.get("background", "background"))
            if g.get("labels") is None:
                if meta.get("label_names") is not None:
                    raise scan.ScanError("label_names is given but nothing labels the Gaussians with it (no 'label' "
                                         "property, no scene.labels): the regions name their own labels")
                labels, names = np.zeros(n, np.int64), [background]
            else:
                labels = g["labels"]
                names = list(g.get("label_names") or meta.get("label_names") or [])
                if not names:
                    raise scan.ScanError("the PLY has a 'label' property: label_names must name its values "
                                         "before regions add to them")
            labels, names = scan.region_labels(meta["regions"], np.asarray(g["means"]), labels, names)
            g = {**g, "labels": labels, "label_names": names}
        limit = meta.get("collision_max_scale_m")
        if limit is not None and (not isinstance(limit, (int, float)) or isinstance(limit, bool) or not limit > 0):
            raise scan.ScanError(f"collision_max_scale_m must be a positive number (metres), got {limit!r}")
    except scan.ScanError as exc:
        raise SceneFormatError(f"{yaml_path}: {exc}") from exc
    return g


def read_scene(ply_path: str | Path, yaml_path: str | Path | None = None, labels_path: str | Path | None = None) -> Scene:
    """Load a scene from a 3DGS PLY and its metadata YAML (default: same stem + .yaml);
    `labels_path`: per-Gaussian labels (.npy) for a PLY without a `label` property. A capture's
    frame, crop and region labels come from the YAML (`singer.sim.scan`)."""
    ply_path = Path(ply_path)
    yaml_path = Path(yaml_path) if yaml_path is not None else ply_path.with_suffix(".yaml")
    g = _gaussians_from_vertices(ply_path, _read_vertices(ply_path))
    meta = _read_metadata(yaml_path)
    if labels_path is not None and g["labels"] is not None:
        raise SceneFormatError(f"scene.labels {labels_path}: {ply_path.name} has its own 'label' property")
    g = _bring_in(ply_path, yaml_path, g, meta, labels_path)
    n = g["means"].shape[0]

    if g.get("label_names") is not None:
        label_names = g["label_names"]
        labels = g["labels"].astype(np.int32)
    elif g["labels"] is None:
        if meta.get("label_names") not in (None, [UNLABELED]):
            raise SceneFormatError(f"{yaml_path}: label_names given but {ply_path.name} has no 'label' property")
        label_names = [UNLABELED]
        labels = np.zeros(n, dtype=np.int32)
    else:
        label_names = meta.get("label_names")
        if not isinstance(label_names, list) or not label_names or not all(isinstance(s, str) for s in label_names):
            raise SceneFormatError(f"{yaml_path}: label_names must be a non-empty list of strings "
                                   f"(the PLY has a 'label' property)")
        if len(set(label_names)) != len(label_names):
            raise SceneFormatError(f"{yaml_path}: label_names has duplicates")
        bad = (g["labels"] < 0) | (g["labels"] >= len(label_names))
        if bad.any():
            raise SceneFormatError(f"{ply_path}: label values outside 0..{len(label_names) - 1} "
                                   f"({int(bad.sum())} Gaussians, e.g. {int(g['labels'][bad][0])})")
        labels = g["labels"].astype(np.int32)

    bounds = _box(yaml_path, meta["bounds"], "bounds")
    if not np.all(bounds[1] > bounds[0]):
        raise SceneFormatError(f"{yaml_path}: bounds must have positive extent, got {meta['bounds']!r}")
    start_regions = {}
    regions = meta.get("start_regions") or {}
    if not isinstance(regions, dict):
        raise SceneFormatError(f"{yaml_path}: start_regions must be a mapping of name -> box")
    for key, value in regions.items():
        start_regions[str(key)] = _box(yaml_path, value, f"start_regions.{key}")

    targets = []
    entries = meta.get("targets")
    if not isinstance(entries, list) or not entries:
        raise SceneFormatError(f"{yaml_path}: targets must be a non-empty list")
    for i, entry in enumerate(entries):
        where = f"{yaml_path}: targets[{i}]"
        if not isinstance(entry, dict) or "query" not in entry:
            raise SceneFormatError(f"{where} must be a mapping with at least 'query'")
        unknown = sorted(set(entry) - {"query", "label", "centroid", "r1", "r2"})
        if unknown:
            raise SceneFormatError(f"{where}: unknown keys {unknown}")
        query = str(entry["query"])
        if label_names == [UNLABELED]:
            label_id = 0
            if "centroid" not in entry:
                raise SceneFormatError(f"{where} ({query!r}): the PLY has no labels, so the target needs 'centroid'")
        else:
            label = str(entry.get("label", query))
            if label not in label_names:
                raise SceneFormatError(f"{where}: unknown query label {label!r}; labels are {label_names}")
            label_id = label_names.index(label)
        if "centroid" in entry:
            try:
                centroid = np.asarray(entry["centroid"], dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise SceneFormatError(f"{where}: centroid must be [x, y, z] ({exc})") from exc
            if centroid.shape != (3,) or not np.all(np.isfinite(centroid)):
                raise SceneFormatError(f"{where}: centroid must be [x, y, z], got {entry['centroid']!r}")
        else:
            members = labels == label_id
            if not members.any():
                raise SceneFormatError(f"{where}: label {label_names[label_id]!r} has no Gaussians and no centroid given")
            centroid = g["means"][members].mean(axis=0)
        radii = []
        for key in ("r1", "r2"):
            value = entry.get(key)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not value > 0 or not math.isfinite(value):
                raise SceneFormatError(f"{where}: {key} must be a positive number, got {value!r}")
            radii.append(float(value))
        targets.append(Target(query, label_id, centroid, radii[0], radii[1]))

    absent, distractors = _verification_metadata(yaml_path, meta, label_names, targets)
    return Scene(
        means=g["means"].astype(np.float32),
        log_scales=g["log_scales"].astype(np.float32),
        quats=g["quats"].astype(np.float32),
        opacity_logits=g["opacity"].astype(np.float32),
        sh=g["sh"].astype(np.float32),
        labels=labels,
        label_names=list(label_names),
        bounds=bounds,
        targets=targets,
        start_regions=start_regions,
        name=str(meta.get("name", ply_path.stem)),
        absent_queries=absent,
        distractors=distractors,
        collision_max_scale_m=(None if meta.get("collision_max_scale_m") is None
                               else float(meta["collision_max_scale_m"])),
    )


def _verification_metadata(yaml_path, meta: dict, label_names: list[str], targets) -> tuple[list[str], dict]:
    """`absent_queries` must name no label or target; `distractors` maps target queries to labels."""
    absent = meta.get("absent_queries") or []
    if not isinstance(absent, list) or not all(isinstance(q, str) and q.strip() for q in absent):
        raise SceneFormatError(f"{yaml_path}: absent_queries must be a list of non-empty strings")
    clashing = absent_query_clashes(absent, label_names, targets)
    if clashing:
        raise SceneFormatError(f"{yaml_path}: absent_queries {clashing} name labels or targets of this scene")
    distractors = meta.get("distractors") or {}
    if not isinstance(distractors, dict):
        raise SceneFormatError(f"{yaml_path}: distractors must be a mapping of target query -> list of labels")
    queries = {t.query for t in targets}
    out = {}
    for query, labels in distractors.items():
        if query not in queries:
            raise SceneFormatError(f"{yaml_path}: distractors: {query!r} is not a target query ({sorted(queries)})")
        if not isinstance(labels, list) or not labels:
            raise SceneFormatError(f"{yaml_path}: distractors[{query!r}] must be a non-empty list of labels")
        for label in labels:
            if label not in label_names:
                raise SceneFormatError(f"{yaml_path}: distractors[{query!r}]: unknown label {label!r}")
        out[str(query)] = [str(v) for v in labels]
    return [str(q) for q in absent], out


# ---------------------------------------------------------------------------- writing
def _vertex_table(scene: Scene) -> np.ndarray:
    n = scene.num_gaussians
    sh = np.asarray(scene.sh, dtype=np.float32)
    if sh.ndim != 3 or sh.shape[0] != n or sh.shape[2] != 3:
        raise ValueError(f"scene.sh must be (N, K, 3) with N = {n}, got {sh.shape}")
    rest = sh[:, 1:, :].transpose(0, 2, 1).reshape(n, -1)  # channel-major, as 3DGS writes it
    fields = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    fields += [f"f_rest_{i}" for i in range(rest.shape[1])]
    fields += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    table = np.zeros(n, dtype=[(f, "<f4") for f in fields] + [("label", "<i4")])
    for i, axis in enumerate("xyz"):
        table[axis] = scene.means[:, i]
    for i in range(3):
        table[f"f_dc_{i}"] = sh[:, 0, i]
        table[f"scale_{i}"] = scene.log_scales[:, i]
    for i in range(rest.shape[1]):
        table[f"f_rest_{i}"] = rest[:, i]
    table["opacity"] = scene.opacity_logits
    for i in range(4):
        table[f"rot_{i}"] = scene.quats[:, i]
    table["label"] = scene.labels
    return table


def _metadata(scene: Scene) -> dict:
    def box(a):
        return [[float(v) for v in row] for row in np.asarray(a, dtype=np.float64)]
    return {
        "name": str(scene.name),
        "label_names": [str(s) for s in scene.label_names],
        "bounds": box(scene.bounds),
        "start_regions": {str(k): box(v) for k, v in sorted(scene.start_regions.items())},
        "absent_queries": [str(q) for q in scene.absent_queries],
        "distractors": {str(k): [str(v) for v in vs] for k, vs in sorted(scene.distractors.items())},
        "targets": [{
            "query": t.query,
            "label": scene.label_names[t.label_id],
            "centroid": [float(v) for v in np.asarray(t.centroid, dtype=np.float64)],
            "r1": float(t.r1),
            "r2": float(t.r2),
        } for t in scene.targets],
        # written only when set, so a scene without it keeps its bytes
        **({"collision_max_scale_m": float(scene.collision_max_scale_m)}
           if scene.collision_max_scale_m is not None else {}),
    }


def write_scene(scene: Scene, ply_path: str | Path, yaml_path: str | Path | None = None) -> tuple[Path, Path]:
    """Write the scene as a binary little-endian 3DGS PLY (with a `label` property) and its
    metadata YAML; the same scene always gives the same bytes. Returns both paths."""
    ply_path = Path(ply_path)
    yaml_path = Path(yaml_path) if yaml_path is not None else ply_path.with_suffix(".yaml")
    table = _vertex_table(scene)
    if not all(np.all(np.isfinite(table[f])) for f in table.dtype.names if f != "label"):
        raise ValueError(f"scene {scene.name!r} has NaN or infinite values; refusing to write {ply_path}")
    header = ["ply", "format binary_little_endian 1.0", "comment singer scene",
              f"element vertex {scene.num_gaussians}"]
    header += [f"property float {f}" for f in table.dtype.names if f != "label"]
    header += ["property int label", "end_header"]
    ply_path.write_bytes(("\n".join(header) + "\n").encode("ascii") + table.tobytes())
    yaml_path.write_text(yaml.safe_dump(_metadata(scene), sort_keys=False, allow_unicode=True,
                                        default_flow_style=None, width=4096), encoding="utf-8")
    return ply_path, yaml_path
