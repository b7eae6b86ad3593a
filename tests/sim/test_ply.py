import numpy as np
import pytest
import yaml

from singer.sim.ply import SceneFormatError, read_scene, write_scene
from singer.sim.room import build_room
from singer.sim.scene import SH_C0, Scene, Target

NUMPY_OF_PLY = {"float": "f4", "double": "f8", "uchar": "u1", "int": "i4", "ushort": "u2"}


def _random_scene(n=200, sh_degree=1, seed=0):
    rng = np.random.default_rng(seed)
    k = (sh_degree + 1) ** 2
    quats = rng.normal(size=(n, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    return Scene(
        means=rng.uniform(0, 4, (n, 3)).astype(np.float32),
        log_scales=rng.uniform(-5, -2, (n, 3)).astype(np.float32),
        quats=quats.astype(np.float32),
        opacity_logits=rng.normal(0, 2, n).astype(np.float32),
        sh=rng.normal(0, 0.5, (n, k, 3)).astype(np.float32),
        labels=rng.integers(0, 3, n).astype(np.int32),
        label_names=["floor", "green clock", "boxes"],
        bounds=np.array([[0.1, 0.2, 0.3], [3.9, 3.8, 2.5]]),
        targets=[Target("green clock", 1, np.array([1.0, 2.0, 1.5]), 2.0, 0.45),
                 Target("boxes", 2, np.array([3.0, 1.0, 0.5]), 1.75, 0.45)],
        start_regions={"seen": np.array([[0.5, 0.5, 0.8], [1.0, 1.0, 1.6]]),
                       "unseen": np.array([[2.5, 2.5, 0.8], [3.0, 3.0, 1.6]])},
        name="random",
    )


def _write_ply(path, columns, fmt="binary_little_endian"):
    """A PLY written by hand: columns is a list of (name, ply type, values)."""
    n = len(columns[0][2])
    header = ["ply", f"format {fmt} 1.0", f"element vertex {n}"]
    header += [f"property {ptype} {name}" for name, ptype, _ in columns] + ["end_header"]
    head = ("\n".join(header) + "\n").encode("ascii")
    if fmt == "ascii":
        rows = [" ".join(str(values[i]) for _, _, values in columns) for i in range(n)]
        path.write_bytes(head + ("\n".join(rows) + "\n").encode("ascii"))
        return
    order = "<" if fmt == "binary_little_endian" else ">"
    table = np.zeros(n, dtype=[(name, order + NUMPY_OF_PLY[ptype]) for name, ptype, _ in columns])
    for name, _, values in columns:
        table[name] = values
    path.write_bytes(head + table.tobytes())


def _base_columns(n, rng):
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    return [("x", "float", rng.uniform(0, 1, n)), ("y", "float", rng.uniform(0, 1, n)),
            ("z", "float", rng.uniform(0, 1, n)), ("nx", "float", np.zeros(n)),
            ("ny", "float", np.zeros(n)), ("nz", "float", np.zeros(n))], \
           [("opacity", "float", rng.normal(size=n))] + \
           [(f"scale_{i}", "float", np.full(n, -3.0)) for i in range(3)] + \
           [(f"rot_{i}", "float", quats[:, i]) for i in range(4)]


def _write_yaml(path, meta):
    path.write_text(yaml.safe_dump(meta))


UNLABELED_META = {"bounds": [[0, 0, 0], [1, 1, 1]],
                  "targets": [{"query": "green clock", "centroid": [0.5, 0.5, 0.5], "r1": 2.0, "r2": 0.45}]}


def _assert_same_scene(a, b):
    for name in ("means", "log_scales", "quats", "opacity_logits", "sh", "labels"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.label_names == b.label_names
    np.testing.assert_array_equal(a.bounds, b.bounds)
    assert a.name == b.name
    assert [(t.query, t.label_id, t.r1, t.r2) for t in a.targets] == [(t.query, t.label_id, t.r1, t.r2) for t in b.targets]
    for ta, tb in zip(a.targets, b.targets):
        np.testing.assert_array_equal(ta.centroid, tb.centroid)
    assert set(a.start_regions) == set(b.start_regions)
    for key in a.start_regions:
        np.testing.assert_array_equal(a.start_regions[key], b.start_regions[key])


def test_round_trip_is_exact_and_byte_deterministic(tmp_path):
    scene = _random_scene()
    write_scene(scene, tmp_path / "a.ply")
    loaded = read_scene(tmp_path / "a.ply")
    _assert_same_scene(scene, loaded)
    write_scene(scene, tmp_path / "b.ply")
    write_scene(loaded, tmp_path / "c.ply", tmp_path / "c-meta.yaml")
    first = (tmp_path / "a.ply").read_bytes()
    assert first == (tmp_path / "b.ply").read_bytes() == (tmp_path / "c.ply").read_bytes()
    assert (tmp_path / "a.yaml").read_text() == (tmp_path / "c-meta.yaml").read_text()


def test_room_round_trip(tmp_path):
    room = build_room(0, density=0.1)
    write_scene(room, tmp_path / "room.ply")
    _assert_same_scene(room, read_scene(tmp_path / "room.ply", tmp_path / "room.yaml"))


def test_f_rest_is_channel_major(tmp_path):
    scene = _random_scene(n=5, sh_degree=1)
    write_scene(scene, tmp_path / "s.ply")
    raw = (tmp_path / "s.ply").read_bytes()
    header, body = raw.split(b"end_header\n", 1)
    names = [line.split()[-1].decode() for line in header.splitlines() if line.startswith(b"property")]
    assert names[:9] == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    table = np.frombuffer(body, dtype=[(n, "<i4" if n == "label" else "<f4") for n in names])
    # 3 rest coefficients per channel: f_rest_0..2 are red bands 1..3, f_rest_3 is green band 1.
    np.testing.assert_array_equal(table["f_rest_0"], scene.sh[:, 1, 0])
    np.testing.assert_array_equal(table["f_rest_2"], scene.sh[:, 3, 0])
    np.testing.assert_array_equal(table["f_rest_3"], scene.sh[:, 1, 1])
    np.testing.assert_array_equal(table["f_rest_8"], scene.sh[:, 3, 2])


def test_truncated_file(tmp_path):
    write_scene(_random_scene(), tmp_path / "s.ply")
    data = (tmp_path / "s.ply").read_bytes()
    (tmp_path / "s.ply").write_bytes(data[:-100])
    with pytest.raises(SceneFormatError, match=r"s\.ply: truncated data: expected \d+ bytes.*got \d+") as info:
        read_scene(tmp_path / "s.ply")
    assert info.value.exit_code == 2
    assert isinstance(info.value, ValueError)
    (tmp_path / "s.ply").write_bytes(data[:40])
    with pytest.raises(SceneFormatError, match="bad header"):
        read_scene(tmp_path / "s.ply")


def test_missing_property(tmp_path):
    rng = np.random.default_rng(0)
    head, tail = _base_columns(10, rng)
    dc = [(f"f_dc_{i}", "float", np.zeros(10)) for i in range(3)]
    tail = [c for c in tail if c[0] != "scale_1"]
    _write_ply(tmp_path / "m.ply", head + dc + tail)
    _write_yaml(tmp_path / "m.yaml", UNLABELED_META)
    with pytest.raises(SceneFormatError, match=r"m\.ply: missing property scale_1"):
        read_scene(tmp_path / "m.ply")


def test_colors_variant_uchar_and_float(tmp_path):
    rng = np.random.default_rng(1)
    n = 12
    rgb = rng.integers(0, 256, (n, 3))
    head, tail = _base_columns(n, rng)
    colors = [(name, "uchar", rgb[:, i]) for i, name in enumerate(("red", "green", "blue"))]
    _write_ply(tmp_path / "splat.ply", head + colors + tail)
    _write_yaml(tmp_path / "splat.yaml", UNLABELED_META)
    scene = read_scene(tmp_path / "splat.ply")
    assert scene.label_names == ["scene"] and np.all(scene.labels == 0)
    assert scene.sh.shape == (n, 1, 3)
    np.testing.assert_allclose(0.5 + SH_C0 * scene.sh[:, 0, :], rgb / 255.0, atol=1e-6)
    np.testing.assert_allclose(scene.targets[0].centroid, [0.5, 0.5, 0.5])
    assert scene.targets[0].label_id == 0
    np.testing.assert_allclose(scene.means[:, 0], head[0][2].astype(np.float32))

    frgb = rng.uniform(0, 1, (n, 3))
    colors = [(name, "float", frgb[:, i]) for i, name in enumerate(("red", "green", "blue"))]
    _write_ply(tmp_path / "f.ply", head + colors + tail)
    scene = read_scene(tmp_path / "f.ply", tmp_path / "splat.yaml")
    np.testing.assert_allclose(0.5 + SH_C0 * scene.sh[:, 0, :], frgb, atol=1e-6)


def test_nerfstudio_single_colors_property_is_explained(tmp_path):
    # The exporter bug (nerfstudio #3377): one declared 'colors' uchar but three bytes written.
    rng = np.random.default_rng(2)
    n = 4
    head, tail = _base_columns(n, rng)
    _write_ply(tmp_path / "bug.ply", head + [("colors", "uchar", np.zeros(n))] + tail)
    data = bytearray((tmp_path / "bug.ply").read_bytes())
    (tmp_path / "bug.ply").write_bytes(bytes(data) + b"\0" * (2 * n))
    _write_yaml(tmp_path / "bug.yaml", UNLABELED_META)
    with pytest.raises(SceneFormatError, match="colors"):
        read_scene(tmp_path / "bug.ply")


def test_ascii_and_big_endian(tmp_path):
    rng = np.random.default_rng(3)
    n = 6
    head, tail = _base_columns(n, rng)
    dc = [(f"f_dc_{i}", "float", rng.normal(size=n).astype(np.float32)) for i in range(3)]
    labels = [("label", "int", np.array([0, 1, 1, 0, 1, 0]))]
    meta = {"bounds": [[0, 0, 0], [1, 1, 1]], "label_names": ["floor", "boxes"],
            "targets": [{"query": "boxes", "r1": 1.5, "r2": 0.45}]}
    _write_yaml(tmp_path / "a.yaml", meta)
    _write_ply(tmp_path / "a.ply", head + dc + tail + labels, fmt="ascii")
    ascii_scene = read_scene(tmp_path / "a.ply")
    _write_yaml(tmp_path / "b.yaml", meta)
    _write_ply(tmp_path / "b.ply", head + dc + tail + labels, fmt="binary_big_endian")
    big = read_scene(tmp_path / "b.ply")
    np.testing.assert_allclose(ascii_scene.means, big.means, atol=1e-6)
    np.testing.assert_allclose(ascii_scene.sh, big.sh, atol=1e-6)
    np.testing.assert_array_equal(big.labels, [0, 1, 1, 0, 1, 0])
    # Centroid defaults to the mean of the label's Gaussians.
    np.testing.assert_allclose(big.targets[0].centroid, big.means[big.labels == 1].mean(axis=0), atol=1e-6)


def test_metadata_errors(tmp_path):
    scene = _random_scene(n=20)
    ply, meta_path = write_scene(scene, tmp_path / "s.ply")
    meta = yaml.safe_load(meta_path.read_text())

    bad = dict(meta, targets=[dict(meta["targets"][0], query="purple clock", label="purple clock")])
    _write_yaml(tmp_path / "unknown.yaml", bad)
    with pytest.raises(SceneFormatError, match=r"unknown\.yaml.*unknown query label 'purple clock'"):
        read_scene(ply, tmp_path / "unknown.yaml")

    _write_yaml(tmp_path / "nobounds.yaml", {k: v for k, v in meta.items() if k != "bounds"})
    with pytest.raises(SceneFormatError, match="bounds"):
        read_scene(ply, tmp_path / "nobounds.yaml")

    _write_yaml(tmp_path / "radius.yaml", dict(meta, targets=[dict(meta["targets"][0], r1=-1)]))
    with pytest.raises(SceneFormatError, match="r1"):
        read_scene(ply, tmp_path / "radius.yaml")

    _write_yaml(tmp_path / "few.yaml", dict(meta, label_names=["floor", "green clock"]))
    with pytest.raises(SceneFormatError, match="label values outside"):
        read_scene(ply, tmp_path / "few.yaml")

    with pytest.raises(SceneFormatError, match="not found"):
        read_scene(ply, tmp_path / "absent.yaml")

    (tmp_path / "junk.yaml").write_text("bounds: [[0, 0\n")
    with pytest.raises(SceneFormatError, match="malformed YAML"):
        read_scene(ply, tmp_path / "junk.yaml")


def test_unlabeled_ply_needs_target_centroids(tmp_path):
    rng = np.random.default_rng(4)
    head, tail = _base_columns(8, rng)
    _write_ply(tmp_path / "u.ply", head + [(f"f_dc_{i}", "float", np.zeros(8)) for i in range(3)] + tail)
    _write_yaml(tmp_path / "u.yaml", {"bounds": [[0, 0, 0], [1, 1, 1]],
                                      "targets": [{"query": "boxes", "r1": 2.0, "r2": 0.45}]})
    with pytest.raises(SceneFormatError, match="centroid"):
        read_scene(tmp_path / "u.ply")


def test_nan_and_bad_header(tmp_path):
    rng = np.random.default_rng(5)
    head, tail = _base_columns(8, rng)
    dc = [(f"f_dc_{i}", "float", np.zeros(8)) for i in range(3)]
    head[1] = ("y", "float", np.array([0, 0, np.nan, 0, 0, 0, 0, 0]))
    _write_ply(tmp_path / "nan.ply", head + dc + tail)
    _write_yaml(tmp_path / "nan.yaml", UNLABELED_META)
    with pytest.raises(SceneFormatError, match=r"nan\.ply: NaN or infinite values in property y"):
        read_scene(tmp_path / "nan.ply")

    (tmp_path / "text.ply").write_bytes(b"hello world\n")
    with pytest.raises(SceneFormatError, match=r"text\.ply: bad header"):
        read_scene(tmp_path / "text.ply", tmp_path / "nan.yaml")

    (tmp_path / "fmt.ply").write_bytes(b"ply\nformat binary_middle_endian 1.0\nelement vertex 0\nend_header\n")
    with pytest.raises(SceneFormatError, match="unsupported format"):
        read_scene(tmp_path / "fmt.ply", tmp_path / "nan.yaml")

    with pytest.raises(SceneFormatError, match="cannot read"):
        read_scene(tmp_path / "missing.ply", tmp_path / "nan.yaml")
