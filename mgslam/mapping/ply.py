"""The map as a PLY file in the standard 3DGS layout (binary little endian).

Per vertex: x y z, nx ny nz (zeros), f_dc_0..2 (degree-0 spherical harmonics: colour =
0.5 + C0 f_dc), opacity (logit), scale_0..2 (log), rot_0..3 (quaternion w x y z).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mgslam.atomic import atomic_open
from mgslam.errors import MgslamError

SH_C0 = 0.28209479177387814
FIELDS = (
    "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
    "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
)  # fmt: skip


def write_ply(
    path: str | Path,
    means: np.ndarray,
    quats: np.ndarray,
    log_scales: np.ndarray,
    opacity_logits: np.ndarray,
    colours: np.ndarray,
) -> None:
    """Write N Gaussians (quats w x y z, colours RGB in [0, 1]) atomically."""
    n = len(means)
    data = np.zeros((n, len(FIELDS)), dtype="<f4")
    data[:, 0:3] = means
    data[:, 6:9] = (np.asarray(colours) - 0.5) / SH_C0
    data[:, 9] = np.asarray(opacity_logits).reshape(-1)
    data[:, 10:13] = log_scales
    data[:, 13:17] = quats
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property float {name}" for name in FIELDS]
    header += ["end_header", ""]
    with atomic_open(path, "wb") as handle:
        handle.write("\n".join(header).encode("ascii"))
        handle.write(data.tobytes())


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """Read a 3DGS PLY (any extra float properties ignored): means, quats, log_scales,
    opacity_logits, colours; MgslamError where the file is not one."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise MgslamError(f"cannot read map: {exc.strerror}", path) from None
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply") or end < 0:
        raise MgslamError("not a PLY file", path)
    lines = raw[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        raise MgslamError("only binary little-endian PLY maps are supported", path)
    count, names = None, []
    for line in lines:
        parts = line.split()
        if parts[:2] == ["element", "vertex"]:
            count = int(parts[2])
        elif parts[:1] == ["property"] and count is not None:
            if parts[1] != "float":
                raise MgslamError(f"property {parts[-1]} is {parts[1]}, expected float", path)
            names.append(parts[2])
    missing = [f for f in FIELDS if f not in names and not f.startswith("n")]
    if count is None or missing:
        raise MgslamError(f"not a 3DGS map (missing {', '.join(missing) or 'vertices'})", path)
    body = raw[end + len(b"end_header\n") :]
    if len(body) < count * 4 * len(names):
        raise MgslamError("map file is truncated", path)
    data = np.frombuffer(body, dtype="<f4", count=count * len(names)).reshape(count, len(names))
    col = {name: data[:, i] for i, name in enumerate(names)}

    def stack(keys: list[str]) -> np.ndarray:
        return np.stack([col[k] for k in keys], axis=1).astype(np.float32)

    return {
        "means": stack(["x", "y", "z"]),
        "quats": stack([f"rot_{i}" for i in range(4)]),
        "log_scales": stack([f"scale_{i}" for i in range(3)]),
        "opacity_logits": col["opacity"].astype(np.float32),
        "colours": stack([f"f_dc_{i}" for i in range(3)]) * SH_C0 + 0.5,
    }
