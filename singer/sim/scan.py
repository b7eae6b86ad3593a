"""A capture's Gaussians brought into singer's world: frame transform, crop, region labels.

A splatfacto or 3DGS export is in the capture's frame (COLMAP / nerfstudio: arbitrary scale,
origin and up axis) and carries no labels. The scene YAML says how to fix both
(`singer.sim.ply.read_scene` applies them in this order, and every other coordinate of the
YAML is in the world frame that results):

    transform:                       # p_world = scale * R p_capture + translation
      up: -y                         # the capture's up axis (x, y, z, -x, -y, -z) -> world +z;
                                     # or rotation: 3x3, or quaternion: [w, x, y, z]
      scale: 0.42                    # uniform; metres per capture unit
      translation: [0.0, 0.0, 1.2]
      # or matrix: 4x4 (a uniform scale times a rotation, plus a translation; last row 0 0 0 1)
      sh: rotate                     # rotate the view-dependent SH bands with R (default),
                                     # or drop: keep only the DC colour (no warning: asked for)
    crop: [[x0, y0, z0], [x1, y1, z1]]    # or {center, size, yaw_deg}: drop the Gaussians outside
    regions:                         # label Gaussians by where they are; later entries win
      - {label: green clock, box: {center: [x, y, z], size: [sx, sy, sz], yaw_deg: 30}}
      - {label: plant, sphere: {center: [x, y, z], radius: 0.4}}
    background: background           # the label of the Gaussians no region and no label file names
    collision_max_scale_m: 0.5       # Gaussians larger than this (largest std) stay out of the
                                     # collision field: far background and floater splats

Rotating a Gaussian rotates its covariance (the quaternion) and the directions its colour is
seen from (the SH bands above DC). Each band of degree l is rotated by the (2l+1)x(2l+1) matrix
that maps the basis functions evaluated at rotated directions onto themselves, solved by least
squares on a fixed set of directions: exact for real SH, and in the renderer's own convention.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}
SH_MODES = ("rotate", "drop")
ROTATION_TOLERANCE = 1e-5  # |R^T R - I| and |det R - 1| a rotation must meet


class ScanError(ValueError):
    """A transform, crop, region or label file that cannot be applied; the CLI exits 2."""

    exit_code = 2


@dataclass(frozen=True)
class Transform:
    scale: float
    rotation: np.ndarray      # (3, 3)
    translation: np.ndarray   # (3,)
    sh: str = "rotate"

    def apply_points(self, points: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(points, np.float64) @ self.rotation.T + self.translation

    def inverse(self) -> "Transform":
        r = self.rotation.T
        return Transform(1.0 / self.scale, r, -(r @ self.translation) / self.scale, self.sh)


def _numbers(value, shape: tuple, what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ScanError(f"{what} must be numbers of shape {shape}, got {value!r}") from exc
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise ScanError(f"{what} must be finite numbers of shape {shape}, got {value!r}")
    return arr


def _check_rotation(r: np.ndarray, what: str) -> np.ndarray:
    orth = float(np.max(np.abs(r.T @ r - np.eye(3))))
    det = float(np.linalg.det(r))
    if orth > ROTATION_TOLERANCE or abs(det - 1.0) > ROTATION_TOLERANCE:
        raise ScanError(f"{what} is not a rotation: max |R^T R - I| = {orth:.3g}, det R = {det:.6g} "
                        f"(a reflection or a non-uniform scale cannot be applied to Gaussians)")
    return r


def quaternion_to_matrix(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def matrix_to_quaternion(r: np.ndarray) -> np.ndarray:
    """(w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method: stable for every angle)."""
    r = np.asarray(r, np.float64)
    t = np.trace(r)
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    return q if q[0] >= 0 else -q


def up_rotation(axis: str) -> np.ndarray:
    """The smallest rotation taking the capture's `axis` ("x" ... "-z") to world +z."""
    text = str(axis).strip().lower()
    sign = -1.0 if text.startswith("-") else 1.0
    name = text.lstrip("+-")
    if name not in AXES:
        raise ScanError(f"transform.up must be one of x, y, z, -x, -y, -z, got {axis!r}")
    a = sign * np.asarray(AXES[name])
    z = np.array([0.0, 0.0, 1.0])
    c = float(a @ z)
    if c > 1 - 1e-12:
        return np.eye(3)
    if c < -1 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])  # half a turn about x
    v = np.cross(a, z)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


def parse_transform(value, where: str = "transform") -> Transform:
    """The YAML's `transform:` mapping as a `Transform` (see the module docstring)."""
    if not isinstance(value, dict):
        raise ScanError(f"{where} must be a mapping (up / rotation / quaternion / matrix, scale, translation, sh)")
    known = {"up", "rotation", "quaternion", "matrix", "scale", "translation", "sh"}
    unknown = sorted(set(value) - known)
    if unknown:
        raise ScanError(f"{where}: unknown keys {unknown}; expected some of {sorted(known)}")
    given = [k for k in ("up", "rotation", "quaternion", "matrix") if k in value]
    if len(given) > 1:
        raise ScanError(f"{where}: give one of up, rotation, quaternion, matrix, not {given}")
    sh = str(value.get("sh", "rotate"))
    if sh not in SH_MODES:
        raise ScanError(f"{where}.sh must be one of {', '.join(SH_MODES)}, got {sh!r}")
    if "matrix" in value:
        if "scale" in value or "translation" in value:
            raise ScanError(f"{where}: a matrix already holds the scale and translation; give them in it")
        m = _numbers(value["matrix"], (4, 4), f"{where}.matrix")
        if np.max(np.abs(m[3] - [0, 0, 0, 1])) > 1e-9:
            raise ScanError(f"{where}.matrix: the last row must be [0, 0, 0, 1], got {m[3].tolist()}")
        linear = m[:3, :3]
        det = float(np.linalg.det(linear))
        if det <= 0:
            raise ScanError(f"{where}.matrix is not a rotation with a uniform scale: det = {det:.6g} "
                            f"(a reflection or a collapse)")
        scale = det ** (1.0 / 3.0)
        return Transform(scale, _check_rotation(linear / scale, f"{where}.matrix / its scale {scale:.6g}"),
                         m[:3, 3].copy(), sh)
    if "up" in value:
        rotation = up_rotation(value["up"])
    elif "rotation" in value:
        rotation = _check_rotation(_numbers(value["rotation"], (3, 3), f"{where}.rotation"), f"{where}.rotation")
    elif "quaternion" in value:
        q = _numbers(value["quaternion"], (4,), f"{where}.quaternion")
        if abs(float(np.linalg.norm(q)) - 1.0) > 1e-3:
            raise ScanError(f"{where}.quaternion must be a unit quaternion [w, x, y, z], |q| = {np.linalg.norm(q):.6g}")
        rotation = quaternion_to_matrix(q)
    else:
        rotation = np.eye(3)
    scale = value.get("scale", 1.0)
    if not isinstance(scale, (int, float)) or isinstance(scale, bool) or not math.isfinite(scale) or scale <= 0:
        raise ScanError(f"{where}.scale must be a positive number (uniform), got {scale!r}")
    translation = _numbers(value.get("translation", [0.0, 0.0, 0.0]), (3,), f"{where}.translation")
    return Transform(float(scale), rotation, translation, sh)


# ---- spherical harmonics ---------------------------------------------------------------------
def sh_basis(dirs: np.ndarray, degree: int) -> np.ndarray:
    """(M, (degree+1)^2) real SH basis at unit directions, in the renderer's convention
    (`singer.sim._render_kernels._sh_channel`: colour = 0.5 + sum_k basis_k(d) sh_k)."""
    from singer.sim import _render_kernels as k

    x, y, z = (np.asarray(dirs, np.float64)[:, i] for i in range(3))
    cols = [np.full_like(x, k.SH_C0)]
    if degree > 0:
        cols += [-k.SH_C1 * y, k.SH_C1 * z, -k.SH_C1 * x]
    if degree > 1:
        xx, yy, zz = x * x, y * y, z * z
        cols += [k.SH_C2_0 * x * y, k.SH_C2_1 * y * z, k.SH_C2_2 * (2 * zz - xx - yy), k.SH_C2_3 * x * z,
                 k.SH_C2_4 * (xx - yy)]
    if degree > 2:
        cols += [k.SH_C3_0 * y * (3 * xx - yy), k.SH_C3_1 * x * y * z, k.SH_C3_2 * y * (4 * zz - xx - yy),
                 k.SH_C3_3 * z * (2 * zz - 3 * xx - 3 * yy), k.SH_C3_4 * x * (4 * zz - xx - yy),
                 k.SH_C3_5 * z * (xx - yy), k.SH_C3_6 * x * (xx - 3 * yy)]
    if degree > 3:
        raise ScanError(f"SH degree {degree} is above the renderer's 3")
    return np.stack(cols, axis=1)


def sh_band_rotations(rotation: np.ndarray, degree: int) -> list[np.ndarray]:
    """Per band l = 1..degree, the matrix M_l with sh'_l = M_l sh_l for Gaussians rotated by
    `rotation`: the colour seen along R d afterwards is the colour seen along d before."""
    rng = np.random.default_rng(0)  # any directions that span the bands do; fixed ones repeat
    dirs = rng.normal(size=(64, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    before = sh_basis(dirs @ np.asarray(rotation, np.float64), degree)  # Y(R^T d): rows d^T R
    after = sh_basis(dirs, degree)                                      # Y(d)
    out = []
    for band in range(1, degree + 1):
        cols = slice(band * band, (band + 1) * (band + 1))
        m, *_ = np.linalg.lstsq(after[:, cols], before[:, cols], rcond=None)
        out.append(m)
    return out


def _quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    w2, x2, y2, z2 = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], axis=-1)


def apply_transform(g: dict, transform: Transform) -> dict:
    """Gaussians (`means`, `log_scales`, `quats` wxyz, `sh` (N, K, 3), others passed through)
    moved by `transform`: means, covariances and view-dependent colour alike."""
    out = dict(g)
    r = transform.rotation
    out["means"] = transform.apply_points(g["means"])
    out["log_scales"] = np.asarray(g["log_scales"], np.float64) + math.log(transform.scale)
    quats = _quat_multiply(matrix_to_quaternion(r)[None, :], np.asarray(g["quats"], np.float64))
    out["quats"] = quats / np.linalg.norm(quats, axis=1, keepdims=True)
    sh = np.asarray(g["sh"], np.float64)
    degree = int(round(math.sqrt(sh.shape[1]))) - 1
    if transform.sh == "drop":
        out["sh"] = sh[:, :1].copy()
    elif degree > 0:
        sh = sh.copy()
        for band, m in enumerate(sh_band_rotations(r, degree), start=1):
            cols = slice(band * band, (band + 1) * (band + 1))
            sh[:, cols] = np.einsum("jk,nkc->njc", m, sh[:, cols])
        out["sh"] = sh
    return out


# ---- boxes, spheres, crop, regions -------------------------------------------------------------
def _shape_mask(value, means: np.ndarray, where: str) -> np.ndarray:
    """Which `means` lie in a box ([[lo], [hi]] or {center, size, yaw_deg}) or a sphere
    ({center, radius})."""
    if isinstance(value, (list, tuple)):
        box = _numbers(value, (2, 3), where)
        if not np.all(box[1] > box[0]):
            raise ScanError(f"{where}: the high corner must lie above the low corner, got {value!r}")
        return np.all((means >= box[0]) & (means <= box[1]), axis=1)
    if not isinstance(value, dict):
        raise ScanError(f"{where} must be [[x0, y0, z0], [x1, y1, z1]] or a mapping")
    if "radius" in value:
        unknown = sorted(set(value) - {"center", "radius"})
        if unknown:
            raise ScanError(f"{where}: unknown keys {unknown} for a sphere (center, radius)")
        center = _numbers(value.get("center"), (3,), f"{where}.center")
        radius = value["radius"]
        if not isinstance(radius, (int, float)) or isinstance(radius, bool) or not radius > 0:
            raise ScanError(f"{where}.radius must be a positive number, got {radius!r}")
        return np.linalg.norm(means - center, axis=1) <= float(radius)
    unknown = sorted(set(value) - {"center", "size", "yaw_deg"})
    if unknown:
        raise ScanError(f"{where}: unknown keys {unknown} for a box (center, size, yaw_deg)")
    center = _numbers(value.get("center"), (3,), f"{where}.center")
    size = _numbers(value.get("size"), (3,), f"{where}.size")
    if not np.all(size > 0):
        raise ScanError(f"{where}.size must be positive, got {size.tolist()}")
    yaw = math.radians(float(value.get("yaw_deg", 0.0)))
    c, s = math.cos(yaw), math.sin(yaw)
    local = (means - center) @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # into the box's axes
    return np.all(np.abs(local) <= size / 2, axis=1)


def crop_mask(value, means: np.ndarray, where: str = "crop") -> np.ndarray:
    keep = _shape_mask(value, means, where)
    if not keep.any():
        lo, hi = np.percentile(means, 1, axis=0), np.percentile(means, 99, axis=0)
        raise ScanError(f"{where} keeps none of the {len(means)} Gaussians (their 1-99 % extent: "
                        f"{np.round(lo, 2).tolist()} to {np.round(hi, 2).tolist()}, after the transform)")
    return keep


def region_labels(regions, means: np.ndarray, labels: np.ndarray, label_names: list[str],
                  where: str = "regions") -> tuple[np.ndarray, list[str]]:
    """Labels after `regions` (a list of {label, box | sphere}), later entries winning; region
    labels not yet in `label_names` are appended. A region that selects no Gaussian is an error."""
    if not isinstance(regions, list):
        raise ScanError(f"{where} must be a list of {{label, box | sphere}}")
    labels = labels.copy()
    names = list(label_names)
    for i, entry in enumerate(regions):
        at = f"{where}[{i}]"
        if not isinstance(entry, dict) or not isinstance(entry.get("label"), str) or not entry["label"].strip():
            raise ScanError(f"{at} must be a mapping with a 'label' text and a 'box' or a 'sphere'")
        shapes = [k for k in ("box", "sphere") if k in entry]
        unknown = sorted(set(entry) - {"label", "box", "sphere"})
        if unknown or len(shapes) != 1:
            raise ScanError(f"{at} ({entry['label']!r}) needs exactly one of box, sphere" +
                            (f"; unknown keys {unknown}" if unknown else ""))
        shape = entry[shapes[0]]
        if shapes[0] == "sphere" and not (isinstance(shape, dict) and "radius" in shape):
            raise ScanError(f"{at}.sphere must be {{center, radius}}")
        inside = _shape_mask(shape, means, f"{at}.{shapes[0]}")
        if not inside.any():
            raise ScanError(f"{at} ({entry['label']!r}) selects no Gaussians (of {len(means)}): check its "
                            f"{shapes[0]} against the scene's extent after the transform and crop")
        if entry["label"] not in names:
            names.append(entry["label"])
        labels[inside] = names.index(entry["label"])
    return labels, names


def label_file(path, count: int, label_names: list[str]) -> np.ndarray:
    """Per-Gaussian labels from a `.npy` (integers indexing `label_names`), one per Gaussian of
    the PLY as it comes (before the crop)."""
    try:
        values = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise ScanError(f"scene.labels {path}: cannot read it as a .npy array ({exc})") from exc
    if values.ndim != 1 or values.dtype.kind not in "ui":
        raise ScanError(f"scene.labels {path}: must be a 1-d integer array, got {values.dtype} {values.shape}")
    if values.shape[0] != count:
        raise ScanError(f"scene.labels {path}: {values.shape[0]} labels for the PLY's {count} Gaussians")
    bad = (values < 0) | (values >= len(label_names))
    if bad.any():
        raise ScanError(f"scene.labels {path}: values outside 0..{len(label_names) - 1} (label_names), "
                        f"{int(bad.sum())} Gaussians, e.g. {int(values[bad][0])}")
    return values.astype(np.int64)
