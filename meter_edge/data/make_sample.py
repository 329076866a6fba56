"""Render the bundled sample image ``sample_room.png``: a synthetic room, made by us (CC0).

A pinhole camera (the NYU Kinect's focal length, 640x480) looks into a box-shaped room with a
plank floor, a window and a picture on the walls, and a few boxes and a low table standing on
the floor; each surface is lit by one ceiling light (Lambert, distance falloff) plus ambient
light. Pure numpy ray casting, deterministic, so the PNG can be rebuilt and checked:

    python -m meter_edge.data.make_sample            # rewrites meter_edge/data/sample_room.png

``render_room()`` also returns the true z-depth in metres of every pixel. Torch-free, Python 3.8.
"""
from typing import List, Tuple

import numpy as np

W, H = 640, 480
FX = FY = 518.86
CX, CY = 319.5, 239.5
ROOM = {"x": (-2.2, 2.2), "y": (-1.3, 1.4), "z": (0.0, 5.6)}  # y points down: floor at y = +1.4
LIGHT = np.array([0.3, -0.7, 2.4])

# Axis-aligned boxes standing on the floor: (x0, x1), (y0, y1), (z0, z1), RGB in [0, 1].
BOXES = [
    ((-1.9, -1.0), (0.6, 1.4), (2.4, 3.3), (0.70, 0.42, 0.25)),   # wooden crate, left
    ((-1.75, -1.15), (0.05, 0.6), (2.6, 3.1), (0.78, 0.70, 0.55)),  # carton on the crate
    ((0.9, 2.2), (0.3, 1.4), (3.8, 4.6), (0.25, 0.35, 0.55)),     # blue cabinet, right back
    ((-0.45, 0.55), (0.9, 1.0), (1.9, 2.5), (0.55, 0.33, 0.20)),  # table top
    ((-0.42, -0.34), (1.0, 1.4), (1.95, 2.03), (0.35, 0.22, 0.14)),  # table legs
    ((0.44, 0.52), (1.0, 1.4), (1.95, 2.03), (0.35, 0.22, 0.14)),
    ((-0.42, -0.34), (1.0, 1.4), (2.37, 2.45), (0.35, 0.22, 0.14)),
    ((0.44, 0.52), (1.0, 1.4), (2.37, 2.45), (0.35, 0.22, 0.14)),
    ((-0.1, 0.25), (0.62, 0.9), (2.05, 2.35), (0.80, 0.20, 0.18)),  # red box on the table
]


def _rays() -> Tuple[np.ndarray, np.ndarray]:
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    return (u - CX) / FX, (v - CY) / FY  # ray (dx, dy, 1): the hit's z is its parameter t


def _room_surfaces(dx: np.ndarray, dy: np.ndarray) -> List[Tuple[np.ndarray, np.ndarray, str]]:
    """(z, normal, name) of the six room planes seen from inside."""
    out = []
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis, d in (("x", dx), ("y", dy)):
            lo, hi = ROOM[axis]
            for bound, normal_sign, name in ((lo, 1.0, axis + "lo"), (hi, -1.0, axis + "hi")):
                z = np.where(d * bound > 0, bound / d, np.inf)
                n = np.zeros(dx.shape + (3,))
                n[..., "xy".index(axis)] = normal_sign
                out.append((z, n, name))
    n = np.zeros(dx.shape + (3,))
    n[..., 2] = -1.0
    out.append((np.full(dx.shape, ROOM["z"][1]), n, "back"))
    return out


def _box_hit(dx: np.ndarray, dy: np.ndarray, box) -> Tuple[np.ndarray, np.ndarray]:
    """Slab test of the ray with an axis-aligned box: entry z (inf on a miss) and the normal."""
    (x0, x1), (y0, y1), (z0, z1), _ = box
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.stack([x0 / dx, x1 / dx])
        ty = np.stack([y0 / dy, y1 / dy])
    tz = np.stack([np.full(dx.shape, z0), np.full(dx.shape, z1)])
    lo = np.stack([np.nanmin(tx, 0), np.nanmin(ty, 0), tz.min(0)])
    hi = np.stack([np.nanmax(tx, 0), np.nanmax(ty, 0), tz.max(0)])
    t_in, t_out = lo.max(0), hi.min(0)
    hit = (t_in <= t_out) & (t_in > 0)
    face = lo.argmax(0)  # the slab entered last is the face hit
    d = np.stack([dx, dy, np.ones_like(dx)], -1)
    n = np.zeros(dx.shape + (3,))
    for k in range(3):
        sel = face == k
        n[sel, k] = -np.sign(d[sel, k])
    return np.where(hit, t_in, np.inf), n


def _albedo(name: str, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    shape = x.shape + (3,)
    if name == "yhi":  # floor: oak planks along z, a dark seam every 0.25 m
        plank = np.floor(x / 0.25)
        tone = 0.85 + 0.15 * np.sin(plank * 12.9898) ** 2
        seam = (np.abs((x / 0.25) - np.round(x / 0.25)) < 0.03) | (np.abs(((z + plank * 0.7) % 1.5) - 0.75) < 0.01)
        base = np.array([0.62, 0.45, 0.28]) * tone[..., None]
        return np.where(seam[..., None], base * 0.55, base)
    if name == "ylo":  # ceiling
        return np.broadcast_to(np.array([0.92, 0.92, 0.90]), shape).copy()
    if name == "back":  # back wall with a window (sky) and a skirting board
        col = np.broadcast_to(np.array([0.80, 0.76, 0.66]), shape).copy()
        win = (np.abs(x - 0.2) < 0.75) & (y > -0.85) & (y < 0.15)
        frame = (np.abs(x - 0.2) < 0.82) & (y > -0.92) & (y < 0.22) & ~win
        col[win] = np.array([0.65, 0.80, 0.95])
        col[frame] = np.array([0.95, 0.95, 0.95])
        col[y > 1.3] = np.array([0.40, 0.36, 0.32])
        return col
    if name in ("xlo", "xhi"):  # side walls; a picture on the left one
        col = np.broadcast_to(np.array([0.70, 0.78, 0.72]), shape).copy()
        if name == "xlo":
            pic = (np.abs(z - 4.2) < 0.5) & (np.abs(y + 0.35) < 0.35)
            col[pic] = np.array([0.20, 0.30, 0.55])
            col[pic & (y > -0.35)] = np.array([0.30, 0.55, 0.25])
        col[y > 1.3] = np.array([0.40, 0.36, 0.32])
        return col
    return np.broadcast_to(np.array([0.5, 0.5, 0.5]), shape).copy()


def render_room() -> Tuple[np.ndarray, np.ndarray]:
    """The sample scene: (H, W, 3) uint8 RGB and (H, W) float32 true z-depth in metres."""
    dx, dy = _rays()
    depth = np.full(dx.shape, np.inf)
    normal = np.zeros(dx.shape + (3,))
    albedo = np.zeros(dx.shape + (3,))
    for z, n, name in _room_surfaces(dx, dy):
        z = np.where(z > 0, z, np.inf)
        closer = z < depth
        depth = np.where(closer, z, depth)
        normal[closer] = n[closer]
        zz = np.where(np.isfinite(z), z, 0.0)
        alb = _albedo(name, dx * zz, dy * zz, zz)
        albedo[closer] = alb[closer]
    for box in BOXES:
        z, n = _box_hit(dx, dy, box)
        closer = z < depth
        depth = np.where(closer, z, depth)
        normal[closer] = n[closer]
        albedo[closer] = np.array(box[3])
        # A little per-face variation so the faces of a box read apart.
        albedo[closer] *= (0.92 + 0.08 * n[closer][:, [1]])
    p = np.stack([dx * depth, dy * depth, depth], -1)
    to_light = LIGHT - p
    dist = np.linalg.norm(to_light, axis=-1, keepdims=True)
    lambert = np.clip((normal * to_light / dist).sum(-1, keepdims=True), 0, 1)
    light = 0.28 + 0.95 * lambert * (2.2 / (1.0 + 0.25 * dist ** 2))
    rgb = np.clip(albedo * light, 0, 1) ** (1 / 2.2)
    # Fixed-seed sensor noise, as a camera would add (keeps smooth walls from being flat colour).
    rng = np.random.RandomState(0)
    rgb = np.clip(rgb + rng.normal(0, 0.012, rgb.shape), 0, 1)
    return np.round(rgb * 255).astype(np.uint8), depth.astype(np.float32)


def main() -> None:
    from ..runtime.io import sample_image_path, write_image

    rgb, _ = render_room()
    path = write_image(sample_image_path(), rgb)
    print("wrote %s (%dx%d)" % (path, rgb.shape[1], rgb.shape[0]))


if __name__ == "__main__":
    main()
