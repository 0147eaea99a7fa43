"""Procedural assets: vessel-like textures (PNG) and OBJ meshes with texture coordinates.

Everything is generated with numpy/OpenCV from its parameters and cached in a folder keyed by a hash of
those parameters, so parallel workers share files and a rerun is free. Files are written to a temp name
and renamed, so a reader never sees half a file.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

#: Environment variable that overrides the asset cache folder.
CACHE_ENV = "FLOWKIT_SIM_CACHE"

#: Base colours (RGB 0-255) and vessel colours of the texture kinds.
TEXTURE_PALETTES: dict[str, tuple[tuple[int, int, int], tuple[int, int, int]]] = {
    "intestine": ((222, 150, 140), (150, 40, 50)),
    "liver": ((120, 40, 35), (70, 15, 20)),
    "shell": ((230, 190, 170), (160, 60, 70)),
    "tumour": ((235, 225, 150), (170, 130, 60)),
    "bed": ((190, 90, 85), (120, 30, 40)),
    "needle": ((200, 205, 215), (60, 65, 80)),
}


def cache_dir() -> Path:
    """Folder holding generated assets (``$FLOWKIT_SIM_CACHE`` or ``<tmp>/flowkit_sim_assets``)."""
    d = Path(os.environ.get(CACHE_ENV, Path(tempfile.gettempdir()) / "flowkit_sim_assets"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def _key(kind: str, params: dict) -> str:
    blob = json.dumps({"kind": kind, **params}, sort_keys=True).encode()
    return hashlib.sha1(blob).hexdigest()[:16]


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def vessel_texture(kind: str, seed: int, size: int = 256) -> np.ndarray:
    """A tissue-like RGB texture: mottled base colour with branching dark vessels.

    Args:
        kind: a key of ``TEXTURE_PALETTES``.
        seed: pattern seed.
        size: side length, pixels.

    Returns:
        (size, size, 3) uint8 RGB.
    """
    base, vessel = TEXTURE_PALETTES[kind]
    rng = np.random.default_rng(seed)
    # Mottling: sum of blurred noise at a few scales, so a patch of any size has texture.
    img = np.zeros((size, size, 3), np.float32) + np.array(base, np.float32)
    for sigma, amp in ((size / 16, 30.0), (size / 64, 18.0), (1.0, 10.0)):
        noise = cv2.GaussianBlur(rng.standard_normal((size, size)).astype(np.float32), (0, 0), sigma)
        noise /= noise.std() + 1e-6
        img += amp * noise[..., None] * np.array([1.0, 0.8, 0.8], np.float32)
    canvas = img.copy()
    if kind == "needle":
        # Bands along the wire (u axis), so a point tracker can tell positions along the arc apart.
        for i in range(0, size, max(size // 12, 4)):
            w = int(rng.integers(2, max(size // 40, 3)))
            cv2.rectangle(canvas, (i, 0), (i + w, size - 1), tuple(float(c) for c in vessel), -1)
    else:
        # Vessels: random walks that branch, drawn thick-to-thin.
        stack = [
            (rng.uniform(0, size), rng.uniform(0, size), rng.uniform(0, 2 * np.pi), 3.5)
            for _ in range(5)
        ]
        n_seg = 0
        while stack and n_seg < 400:
            x, y, ang, width = stack.pop()
            for _ in range(int(rng.integers(8, 25))):
                ang += rng.normal(0.0, 0.35)
                step = rng.uniform(4, 9) * size / 256
                nx, ny = x + step * np.cos(ang), y + step * np.sin(ang)
                cv2.line(
                    canvas, (int(x), int(y)), (int(nx), int(ny)),
                    tuple(float(c) for c in vessel), max(round(width), 1), cv2.LINE_AA,
                )
                x, y = nx, ny
                n_seg += 1
                if rng.random() < 0.12 and width > 1.0:
                    stack.append((x, y, ang + rng.choice([-1, 1]) * rng.uniform(0.5, 1.2), width * 0.7))
            width *= 0.85
    img = cv2.GaussianBlur(canvas, (0, 0), 0.8)
    return np.clip(img, 0, 255).astype(np.uint8)


def texture_png(kind: str, seed: int, size: int = 256) -> Path:
    """Path of a cached PNG of :func:`vessel_texture` (generated on first use)."""
    path = cache_dir() / f"tex_{kind}_{_key(kind, {'seed': seed, 'size': size})}.png"
    if not path.exists():
        ok, buf = cv2.imencode(".png", cv2.cvtColor(vessel_texture(kind, seed, size), cv2.COLOR_RGB2BGR))
        assert ok
        _atomic_write_bytes(path, buf.tobytes())
    return path


def _write_obj(path: Path, vertices: np.ndarray, uvs: np.ndarray, faces: np.ndarray) -> Path:
    lines = [f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in vertices]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in uvs]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in faces]
    _atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())
    return path


def grid_sheet(
    nx: int, ny: int, size_x_m: float, size_y_m: float, *, slit_rows: tuple[int, int] | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A flat triangulated sheet in the z = 0 plane, centred at the origin.

    Args:
        nx, ny: vertices along x and y.
        size_x_m, size_y_m: extent, metres.
        slit_rows: optional ``(j0, j1)``: cut the sheet along its middle column between rows j0 and j1
            (an opening); ``nx`` must then be odd so a middle column exists.

    Returns:
        vertices (V, 3) metres, uvs (V, 2), faces (F, 3) int vertex indices.
    """
    xs = np.linspace(-size_x_m / 2, size_x_m / 2, nx)
    ys = np.linspace(-size_y_m / 2, size_y_m / 2, ny)
    gx, gy = np.meshgrid(xs, ys)
    verts = np.stack([gx.ravel(), gy.ravel(), np.zeros(nx * ny)], axis=1)
    gu, gv = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 1, ny))
    uvs = np.stack([gu.ravel(), gv.ravel()], axis=1)
    index = np.arange(nx * ny).reshape(ny, nx)
    right_index = index.copy()
    if slit_rows is not None:
        mid = nx // 2
        j0, j1 = slit_rows
        extra_v, extra_uv = [], []
        gap = 0.0008  # the copies must not coincide: pybullet welds coincident vertices of a soft-body mesh
        for j in range(j0 + 1, j1):  # interior rows of the slit get a second copy of the seam vertex
            right_index[j, mid] = len(verts) + len(extra_v)
            extra_v.append(verts[index[j, mid]] + np.array([gap / 2, 0.0, 0.0]))
            extra_uv.append(uvs[index[j, mid]])
            verts[index[j, mid], 0] -= gap / 2
        verts = np.concatenate([verts, np.array(extra_v).reshape(-1, 3)])
        uvs = np.concatenate([uvs, np.array(extra_uv).reshape(-1, 2)])
    faces = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            idx = right_index if (slit_rows is not None and i >= nx // 2) else index
            a, b, c, d = idx[j, i], idx[j, i + 1], idx[j + 1, i], idx[j + 1, i + 1]
            faces.append((a, b, d))
            faces.append((a, d, c))
    return verts, uvs, np.array(faces, dtype=np.int64)


def sheet_obj(nx: int, ny: int, size_x_m: float, size_y_m: float, *, slit_rows=None) -> Path:
    """Cached OBJ of :func:`grid_sheet`."""
    params = {"nx": nx, "ny": ny, "sx": size_x_m, "sy": size_y_m, "slit": slit_rows}
    path = cache_dir() / f"sheet_{_key('sheet', params)}.obj"
    if not path.exists():
        _write_obj(path, *grid_sheet(nx, ny, size_x_m, size_y_m, slit_rows=slit_rows))
    return path


def ellipsoid_obj(radii_m: tuple[float, float, float], *, n_lat: int = 12, n_lon: int = 20) -> Path:
    """Cached OBJ of an ellipsoid (UV sphere) with texture coordinates, centred at the origin."""
    params = {"r": list(radii_m), "lat": n_lat, "lon": n_lon}
    path = cache_dir() / f"ellipsoid_{_key('ellipsoid', params)}.obj"
    if path.exists():
        return path
    verts, uvs = [], []
    for i in range(n_lat + 1):
        th = np.pi * i / n_lat
        for k in range(n_lon + 1):
            ph = 2 * np.pi * k / n_lon
            verts.append(
                (radii_m[0] * np.sin(th) * np.cos(ph), radii_m[1] * np.sin(th) * np.sin(ph), radii_m[2] * np.cos(th))
            )
            uvs.append((k / n_lon, i / n_lat))
    faces = []
    for i in range(n_lat):
        for k in range(n_lon):
            a = i * (n_lon + 1) + k
            b, c, d = a + 1, a + n_lon + 1, a + n_lon + 2
            faces += [(a, c, d), (a, d, b)]
    return _write_obj(path, np.array(verts), np.array(uvs), np.array(faces))


def arc_points(radius_m: float, arc_rad: float, n: int) -> np.ndarray:
    """(n, 3) points on a circular arc in the z = 0 plane, centred at the origin, from angle 0 to ``arc_rad``.

    The arc parameter ``s = i / (n - 1)`` runs from the needle's tail (s = 0) to its tip (s = 1).
    """
    a = np.linspace(0.0, arc_rad, n)
    return np.stack([radius_m * np.cos(a), radius_m * np.sin(a), np.zeros(n)], axis=1)


def arc_tube_obj(radius_m: float, arc_rad: float, wire_radius_m: float, *, n_arc: int = 40, n_ring: int = 8) -> Path:
    """Cached OBJ of a tube swept along :func:`arc_points` (a suture needle), texture u along the arc."""
    params = {"r": radius_m, "a": arc_rad, "w": wire_radius_m, "na": n_arc, "nr": n_ring}
    path = cache_dir() / f"arc_{_key('arc', params)}.obj"
    if path.exists():
        return path
    verts, uvs = [], []
    for i in range(n_arc + 1):
        a = arc_rad * i / n_arc
        radial = np.array([np.cos(a), np.sin(a), 0.0])
        centre = radius_m * radial
        for k in range(n_ring + 1):
            ph = 2 * np.pi * k / n_ring
            # Taper the last 15 % of the arc to a point: the needle tip.
            taper = min(1.0, (1.0 - i / n_arc) / 0.15) if i > 0.85 * n_arc else 1.0
            w = wire_radius_m * max(taper, 0.15)
            verts.append(centre + w * (np.cos(ph) * radial + np.sin(ph) * np.array([0.0, 0.0, 1.0])))
            uvs.append((i / n_arc, k / n_ring))
    faces = []
    for i in range(n_arc):
        for k in range(n_ring):
            a = i * (n_ring + 1) + k
            b, c, d = a + 1, a + n_ring + 1, a + n_ring + 2
            faces += [(a, c, d), (a, d, b)]
    return _write_obj(path, np.array(verts), np.array(uvs), np.array(faces))
