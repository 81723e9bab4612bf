"""Analytic primitives for the synthetic scenes: exact ray intersection (vectorised numpy),
surface parametrisation for texturing, surface sampling, and signed distance functions.

Every primitive lives in its own local frame (centre at the origin); the caller maps rays into
that frame (``o_local = R^T (o - c)``, ``d_local = R^T d``), which keeps the ray parameter t
unchanged, so t is the same in world and local coordinates.

``intersect(o, d)``: o = 3 local origin components (scalars or arrays), d = 3 local direction
component arrays -> t of the FIRST entry into the solid with t > NEAR, +inf where none. A ray
that starts inside a solid gets +inf (cameras never start inside furniture or people).

``surface(p)``: local hit point components -> (face (int8), a, b, n0, n1, n2): face index into
the primitive's texture list, surface coordinates (a, b) in metres and the outward unit normal.

``surface_point(face, a, b, cell)``: the inverse of ``surface``: surface coordinates of
``face`` -> (local points (N, 3), outward normals (N, 3), valid (N,)); with ``cell_sizes`` it
defines the regular surface sample cells of the static point cloud.

``sdf(p)``: signed distance (or a lower bound of it, for the elliptic capsule) -- the slow,
obvious reference used by the tests (sphere tracing), independent of ``intersect``.

The room is the inside of a box: ``Room.intersect`` returns the exit point, its normals point
inwards, and its sdf is the distance to the nearest wall (positive inside).
"""

from __future__ import annotations

import math

import numpy as np

#: rays hit nothing closer than this (metres, along t; t is camera z for the image rays)
NEAR: float = 0.05

_INF = np.float32(np.inf)


def _sqrt0(x):
    return np.sqrt(np.maximum(x, 0.0))


class Primitive:
    kind = "primitive"
    n_faces = 1

    def half_extents(self) -> np.ndarray:
        """(3,) half sizes of the local axis-aligned bounding box."""
        raise NotImplementedError

    def params(self) -> dict:
        raise NotImplementedError

    def cell_sizes(self, spacing: float) -> list[float]:
        """Side of the surface sample cells per face (see CellGrid)."""
        return [spacing] * self.n_faces


class Box(Primitive):
    """Axis-aligned box in its local frame, half extents h. Faces: 0/1 = -x/+x, 2/3 = -y/+y,
    4/5 = -z/+z; (a, b) = the two other local coordinates measured from the face corner, in
    axis order (y, z for x faces; x, z for y faces; x, y for z faces)."""

    kind = "box"
    n_faces = 6

    def __init__(self, size):
        self.h = np.asarray(size, np.float64) / 2.0
        self.hf = tuple(float(x) for x in self.h)  # python floats keep float32 arrays float32

    def half_extents(self):
        return self.h.copy()

    def params(self):
        return {"size": (2 * self.h).tolist()}

    def intersect(self, o, d):
        h = self.hf
        tn = tf = None
        for k in range(3):
            inv = 1.0 / d[k]
            t1 = (-h[k] - o[k]) * inv
            t2 = (h[k] - o[k]) * inv
            lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
            tn = lo if tn is None else np.maximum(tn, lo)
            tf = hi if tf is None else np.minimum(tf, hi)
        return np.where((tn <= tf) & (tn > NEAR), tn, _INF)

    def surface(self, p):
        h = self.hf
        r = [np.abs(p[k]) / h[k] for k in range(3)]
        axis = np.where(r[0] >= r[1], np.where(r[0] >= r[2], 0, 2), np.where(r[1] >= r[2], 1, 2))
        sign = np.where(np.choose(axis, p) >= 0, 1, 0)
        face = (2 * axis + sign).astype(np.int8)
        a = np.where(axis == 0, p[1] + h[1], p[0] + h[0])
        b = np.where(axis == 2, p[1] + h[1], p[2] + h[2])
        s = (2.0 * sign - 1.0).astype(p[0].dtype)
        z = np.zeros_like(p[0])
        n = [np.where(axis == k, s, z) for k in range(3)]
        return face, a, b, n[0], n[1], n[2]

    def face_extents(self):
        """per face (extent along a, extent along b) in metres"""
        x, y, z = 2 * self.h
        return [(y, z), (y, z), (x, z), (x, z), (x, y), (x, y)]

    def surface_point(self, face, a, b, cell):
        """Cell centres (a, b) of ``face`` -> (points (N, 3), normals (N, 3), valid (N,))."""
        axis, sign = divmod(face, 2)
        others = [k for k in range(3) if k != axis]
        p = np.zeros((a.size, 3))
        p[:, axis] = self.h[axis] if sign else -self.h[axis]
        p[:, others[0]] = a - self.h[others[0]]
        p[:, others[1]] = b - self.h[others[1]]
        n = np.zeros_like(p)
        n[:, axis] = 1.0 if sign else -1.0
        return p, n, np.ones(a.size, bool)

    def sdf(self, p):
        q = np.abs(p) - self.h
        return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)


class Room(Box):
    """The inside of a box (walls, floor, ceiling). Same faces as Box, normals point inwards."""

    kind = "room"

    def intersect(self, o, d):
        h = self.hf
        t = None
        for k in range(3):
            inv = 1.0 / d[k]
            hi = np.maximum((-h[k] - o[k]) * inv, (h[k] - o[k]) * inv)
            t = hi if t is None else np.minimum(t, hi)
        return t

    def surface(self, p):
        face, a, b, n0, n1, n2 = Box.surface(self, p)
        return face, a, b, -n0, -n1, -n2

    def surface_point(self, face, a, b, cell):
        p, n, ok = Box.surface_point(self, face, a, b, cell)
        return p, -n, ok

    def sdf(self, p):
        return np.min(self.h - np.abs(p), axis=-1)


class Sphere(Primitive):
    """Sphere of radius r. (a, b) = (r * longitude in [0, 2 pi), r * polar angle)."""

    kind = "sphere"

    def __init__(self, radius):
        self.r = float(radius)

    def half_extents(self):
        return np.full(3, self.r)

    def params(self):
        return {"radius": self.r}

    def intersect(self, o, d):
        a = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        b = o[0] * d[0] + o[1] * d[1] + o[2] * d[2]
        c = o[0] * o[0] + o[1] * o[1] + o[2] * o[2] - self.r * self.r
        disc = b * b - a * c
        t = (-b - _sqrt0(disc)) / a
        return np.where((disc > 0) & (t > NEAR), t, _INF)

    def face_extents(self):
        return [(2 * math.pi * self.r, math.pi * self.r)]

    def surface(self, p):
        r = self.r
        lon = np.arctan2(p[1], p[0]) + np.float32(math.pi)
        pol = np.arccos(np.clip(p[2] / r, -1.0, 1.0))
        return (np.zeros(p[0].shape, np.int8), lon * r, pol * r, p[0] / r, p[1] / r, p[2] / r)

    def surface_point(self, face, a, b, cell):
        lon = a / self.r - math.pi
        pol = b / self.r
        n = np.stack([np.sin(pol) * np.cos(lon), np.sin(pol) * np.sin(lon), np.cos(pol)], axis=1)
        return n * self.r, n, np.ones(a.size, bool)

    def sdf(self, p):
        return np.linalg.norm(p, axis=-1) - self.r


class Cylinder(Primitive):
    """Vertical (local z) cylinder, radius r, height 2 hz. Faces: 0 side (a = arc length,
    b = z + hz), 1 top, 2 bottom (a, b = x + r, y + r)."""

    kind = "cylinder"
    n_faces = 3

    def __init__(self, radius, height):
        self.r = float(radius)
        self.hz = float(height) / 2.0

    def half_extents(self):
        return np.array([self.r, self.r, self.hz])

    def params(self):
        return {"radius": self.r, "height": 2 * self.hz}

    def intersect(self, o, d):
        a = np.maximum(d[0] * d[0] + d[1] * d[1], 1e-12)
        b = o[0] * d[0] + o[1] * d[1]
        c = o[0] * o[0] + o[1] * o[1] - self.r * self.r
        disc = b * b - a * c
        sq = _sqrt0(disc)
        t0, t1 = (-b - sq) / a, (-b + sq) / a
        inv = 1.0 / d[2]
        z1, z2 = (-self.hz - o[2]) * inv, (self.hz - o[2]) * inv
        tn = np.maximum(t0, np.minimum(z1, z2))
        tf = np.minimum(t1, np.maximum(z1, z2))
        return np.where((disc > 0) & (tn <= tf) & (tn > NEAR), tn, _INF)

    def face_extents(self):
        return [(2 * math.pi * self.r, 2 * self.hz), (2 * self.r, 2 * self.r), (2 * self.r, 2 * self.r)]

    def surface(self, p):
        r, hz = self.r, self.hz
        rho = np.sqrt(p[0] * p[0] + p[1] * p[1])
        side = np.abs(rho - r) <= np.abs(np.abs(p[2]) - hz)
        face = np.where(side, 0, np.where(p[2] > 0, 1, 2)).astype(np.int8)
        arc = (np.arctan2(p[1], p[0]) + np.float32(math.pi)) * r
        a = np.where(side, arc, p[0] + r)
        b = np.where(side, p[2] + hz, p[1] + r)
        inv = 1.0 / np.maximum(rho, 1e-9)
        z = np.zeros_like(p[0])
        n0 = np.where(side, p[0] * inv, z)
        n1 = np.where(side, p[1] * inv, z)
        n2 = np.where(side, z, np.where(p[2] > 0, 1.0, -1.0).astype(z.dtype))
        return face, a, b, n0, n1, n2

    def cell_sizes(self, spacing):
        return [spacing, spacing / 2.0, spacing / 2.0]  # finer caps: their cells are clipped

    def surface_point(self, face, a, b, cell):
        r, hz = self.r, self.hz
        if face == 0:
            ang = a / r - math.pi
            n = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=1)
            p = n * r
            p[:, 2] = b - hz
            return p, n, np.ones(a.size, bool)
        x, y = a - r, b - r
        ca, cb = cell
        gap = np.hypot(np.maximum(np.abs(x) - ca / 2, 0.0), np.maximum(np.abs(y) - cb / 2, 0.0))
        valid = gap < r  # the cell overlaps the disc
        rho = np.hypot(x, y)
        shrink = np.where(rho > r, r * (1 - 1e-6) / np.maximum(rho, 1e-12), 1.0)
        zs = hz if face == 1 else -hz
        p = np.stack([x * shrink, y * shrink, np.full(a.size, zs)], axis=1)
        n = np.zeros_like(p)
        n[:, 2] = 1.0 if face == 1 else -1.0
        return p, n, valid

    def sdf(self, p):
        d = np.stack([np.hypot(p[..., 0], p[..., 1]) - self.r, np.abs(p[..., 2]) - self.hz], -1)
        return np.linalg.norm(np.maximum(d, 0.0), axis=-1) + np.minimum(d.max(axis=-1), 0.0)


class Capsule(Primitive):
    """Vertical capsule with an elliptic cross-section: semi-axes rx, ry, total height H, end
    caps are half-ellipsoids of z semi-axis rz. (a, b) = (arc length around, z + H / 2)."""

    kind = "capsule"

    def __init__(self, rx, ry, height, rz=None):
        self.s = np.array([rx, ry, rx if rz is None else rz], np.float64)
        self.sf = tuple(float(x) for x in self.s)
        self.H = float(height)
        # half length of the segment in scaled (unit-radius) space
        self.hs = float((self.H / 2.0 - self.s[2]) / self.s[2])
        assert self.hs >= 0
        # perimeter of the ellipse (Ramanujan)
        a, b = rx, ry
        hh = ((a - b) / (a + b)) ** 2
        self.perimeter = math.pi * (a + b) * (1 + 3 * hh / (10 + math.sqrt(4 - 3 * hh)))

    def half_extents(self):
        return np.array([self.s[0], self.s[1], self.H / 2.0])

    def params(self):
        return {"rx": self.s[0], "ry": self.s[1], "rz": self.s[2], "height": self.H}

    def intersect(self, o, d):
        s = self.sf
        ox, oy, oz = o[0] / s[0], o[1] / s[1], o[2] / s[2]
        dx, dy, dz = d[0] / s[0], d[1] / s[1], d[2] / s[2]
        hs = self.hs
        a = np.maximum(dx * dx + dy * dy, 1e-12)
        b = ox * dx + oy * dy
        c = ox * ox + oy * oy - 1.0
        disc = b * b - a * c
        t_side = (-b - _sqrt0(disc)) / a
        z_side = oz + t_side * dz
        ok = (disc > 0) & (np.abs(z_side) <= hs) & (t_side > NEAR)
        t = np.where(ok, t_side, _INF)
        a3 = a + dz * dz
        for zc in (hs, -hs):
            ocz = oz - zc
            b3 = b + ocz * dz
            c3 = c + ocz * ocz
            disc3 = b3 * b3 - a3 * c3
            tc = (-b3 - _sqrt0(disc3)) / a3
            zh = oz + tc * dz
            okc = (disc3 > 0) & (tc > NEAR) & ((zh >= hs) if zc > 0 else (zh <= -hs))
            t = np.where(okc & (tc < t), tc, t)
        return t

    def face_extents(self):
        return [(self.perimeter, self.H)]

    def surface(self, p):
        s = self.sf
        ps = [p[0] / s[0], p[1] / s[1], p[2] / s[2]]
        ang = np.arctan2(ps[1], ps[0])  # 0 = +x = the front
        a = np.mod(ang, 2 * math.pi).astype(p[0].dtype) * np.float32(self.perimeter / (2 * math.pi))
        b = p[2] + np.float32(self.H / 2.0)
        zc = np.clip(ps[2], -self.hs, self.hs)
        n = [ps[0] / s[0], ps[1] / s[1], (ps[2] - zc) / s[2]]
        inv = 1.0 / np.sqrt(n[0] ** 2 + n[1] ** 2 + n[2] ** 2)
        return np.zeros(p[0].shape, np.int8), a, b, n[0] * inv, n[1] * inv, n[2] * inv

    def sdf(self, p):
        q = p / self.s
        zc = np.clip(q[..., 2], -self.hs, self.hs)
        dist = np.sqrt(q[..., 0] ** 2 + q[..., 1] ** 2 + (q[..., 2] - zc) ** 2) - 1.0
        return dist * self.s.min()  # a lower bound of the true distance (safe for sphere tracing)


# --- rigid transforms ---------------------------------------------------------------------------

def rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_axis_angle(v) -> np.ndarray:
    """Rodrigues: rotation vector (3,) -> (3, 3)."""
    v = np.asarray(v, np.float64)
    th = float(np.linalg.norm(v))
    if th < 1e-15:
        return np.eye(3)
    k = v / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * kx + (1 - math.cos(th)) * kx @ kx


def make_pose(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T
