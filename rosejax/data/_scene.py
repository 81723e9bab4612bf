"""The synthetic room, its movers, the camera path and the ray-casting renderer.

World frame: metres, z up, floor at z = 0; the room spans x in [-2.5, 2.5], y in [-2, 2],
z in [0, 2.6]. The camera stays near y = -1.5 at eye height and looks towards +y (into the room).

Rendering of frame i (all numpy, float32):

* colour: the pixel-centre ray, or at edge pixels 2x2 sub-pixel rays (offsets +-0.25 px), shaded as
  albedo(texture, bilinear) * (ambient + directional + soft point light), box-filtered;
* depth and masks: the single ray through the pixel centre: depth = camera z of its nearest hit
  (image rays have camera-space direction (x, y, 1), so the ray parameter IS the depth); the
  pixel is masked when that nearest hit belongs to a dynamic object.

Each primitive is only tested inside the screen rectangle of its projected bounding box.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field

import numpy as np

from rosejax.data import _textures as tx
from rosejax.data._geometry import (NEAR, Box, Capsule, Cylinder, Primitive, Room, Sphere,
                                    make_pose, rot_axis_angle, rot_z)

FPS: float = 30.0
#: first timestamp (seconds); TUM-like (Unix-time scale) so that stems look like TUM's
T0: float = 1_700_000_000.0
#: camera_path's pan when the moved chair is in the scene (it must stay in view)
CHAIR_PAN: float = 0.3
ROOM_MIN = np.array([-2.5, -2.0, 0.0])
ROOM_MAX = np.array([2.5, 2.0, 2.6])
#: directional light (unit, pointing towards the light) and point lamp (world), shading weights
LIGHT_DIR = np.array([0.35, -0.5, 0.8]) / np.linalg.norm([0.35, -0.5, 0.8])
LAMP_POS = np.array([0.3, 0.1, 2.45])
AMBIENT, DIFFUSE, LAMP = 0.5, 0.35, 0.4
#: spacing of the static point cloud samples on the analytic surfaces (metres)
CLOUD_SPACING: float = 0.015


def rng_for(seed: int, *keys) -> np.random.Generator:
    """Independent, order-free random stream per (seed, key...)."""
    words = [int(seed)] + [zlib.crc32(str(k).encode()) for k in keys]
    return np.random.default_rng(words)


# --- scene description ----------------------------------------------------------------------

@dataclass
class Part:
    """One primitive of an object: local pose (in the object frame) and one texture id per face."""

    name: str
    prim: Primitive
    local: np.ndarray  # (4, 4) part -> object
    tex: np.ndarray  # (n_faces,) int texture ids
    material: str = ""


@dataclass
class SceneObject:
    """A rigid group of parts. Static objects have one pose; dynamic ones one pose per frame."""

    name: str
    kind: str  # "room" | "furniture" | "walker" | "movable" | "ball"
    parts: list[Part]
    dynamic: bool
    poses: np.ndarray  # (T, 4, 4) object -> world (static: T = 1)
    info: dict = field(default_factory=dict)

    def pose(self, i: int) -> np.ndarray:
        return self.poses[i if self.dynamic else 0]


@dataclass
class PosedPart:
    prim: Primitive
    R: np.ndarray  # (3, 3) part -> world rotation
    c: np.ndarray  # (3,) part centre in world
    tex: np.ndarray
    owner: int  # -1 static, else dynamic object index
    cells: tuple | None = None  # static parts: (offset, n_a, inv_cell_a, inv_cell_b, n_b) per face


def _tex_for(atlas: tx.TextureAtlas, rng, prim: Primitive, materials, wrap_kinds=("sphere", "capsule")):
    """Make one texture per face of ``prim``; materials: one name for all faces or a per-face
    list (str or (name, kwargs))."""
    faces = prim.face_extents()
    if isinstance(materials, (str, tuple)):
        materials = [materials] * len(faces)
    ids = []
    for f, (ea, eb) in enumerate(faces):
        m = materials[f]
        name, kw = (m, {}) if isinstance(m, str) else m
        wrap = prim.kind in wrap_kinds or (prim.kind == "cylinder" and f == 0)
        cols = max(2, int(math.ceil(ea / tx.TEXEL_M)) + (0 if wrap else 1))
        rows = max(2, int(math.ceil(eb / tx.TEXEL_M)) + 1)
        texel = (eb / rows, ea / cols)
        img = tx.MATERIALS[name](rng, (rows, cols), texel, wrap, **kw)
        ids.append(atlas.add(img, ea, eb, wrap))
    return np.array(ids, np.int64)


def _room(atlas, seed) -> SceneObject:
    size = ROOM_MAX - ROOM_MIN
    prim = Room(size)
    rng = rng_for(seed, "room")
    faces = prim.face_extents()
    mats = ["plaster", "wallpaper", "plaster", "bricks", "tiles", "ceiling"]
    ids = []
    for f, (ea, eb) in enumerate(faces):
        cols = int(math.ceil(ea / tx.TEXEL_M)) + 1
        rows = int(math.ceil(eb / tx.TEXEL_M)) + 1
        texel = (eb / rows, ea / cols)
        img = tx.MATERIALS[mats[f]](rng, (rows, cols), texel)
        if f in (0, 2, 3):  # pictures on the left, back and far walls, one per slot
            n = 3 if f == 3 else 2
            slot = (ea - 0.4) / n
            for k in range(n):
                pw, ph = rng.uniform(0.35, min(0.8, slot - 0.1)), rng.uniform(0.3, 0.6)
                patch = tx.poster(rng, (int(ph / tx.TEXEL_M), int(pw / tx.TEXEL_M)),
                                  (tx.TEXEL_M, tx.TEXEL_M))
                tx.paste(img, patch, 0.2 + k * slot + rng.uniform(0.0, slot - pw),
                         rng.uniform(1.0, 2.3 - ph), texel)
        ids.append(atlas.add(img, ea, eb, False))
    part = Part("room", prim, np.eye(4), np.array(ids, np.int64), ",".join(mats))
    pose = make_pose(np.eye(3), (ROOM_MIN + ROOM_MAX) / 2)[None]
    return SceneObject("room", "room", [part], False, pose,
                       {"min": ROOM_MIN.tolist(), "max": ROOM_MAX.tolist(),
                        "faces": ["wall x-", "wall x+", "wall y- (behind the camera)",
                                  "wall y+ (far)", "floor", "ceiling"], "materials": mats})


def _static_object(atlas, seed, name, parts_spec, center, yaw) -> SceneObject:
    """parts_spec: list of (part name, prim, local centre, local yaw, materials)."""
    rng = rng_for(seed, "object", name)
    parts = []
    for pname, prim, pc, pyaw, mats in parts_spec:
        parts.append(Part(pname, prim, make_pose(rot_z(pyaw), pc), _tex_for(atlas, rng, prim, mats),
                          mats if isinstance(mats, str) else "mixed"))
    pose = make_pose(rot_z(yaw), center)[None]
    return SceneObject(name, "furniture", parts, False, pose)


def _furniture(atlas, seed) -> list[SceneObject]:
    objs = []
    # table: top (cloth on top, wood edges) + 4 legs + a book, a mug and a vase on it
    tw, td, th = 1.2, 0.7, 0.75
    legs = [(f"leg{i}", Box((0.05, 0.05, th - 0.05)), (sx * (tw / 2 - 0.07), sy * (td / 2 - 0.07),
             (th - 0.05) / 2), 0.0, "painted")
            for i, (sx, sy) in enumerate([(-1, -1), (1, -1), (-1, 1), (1, 1)])]
    objs.append(_static_object(atlas, seed, "table",
                               [("top", Box((tw, td, 0.05)), (0, 0, th - 0.025), 0.0,
                                 ["wood"] * 5 + ["fabric"]),
                                ("book", Box((0.26, 0.19, 0.05)), (-0.3, 0.08, th + 0.025), 0.4, "painted"),
                                ("mug", Cylinder(0.045, 0.1), (0.22, -0.12, th + 0.05), 0.0, "painted"),
                                ("vase", Cylinder(0.07, 0.26), (0.38, 0.15, th + 0.13), 0.0, "plaster")] + legs,
                               (0.35, -0.05, 0.0), 0.04))
    # bookshelf against the far wall, books on its front (-y face)
    objs.append(_static_object(atlas, seed, "bookshelf",
                               [("body", Box((1.0, 0.4, 1.9)), (0, 0, 0.95), 0.0,
                                 ["wood", "wood", "books", "wood", "wood", "wood"])],
                               (-1.2, 1.8, 0.0), 0.0))
    # sideboard with a box and a globe on top
    objs.append(_static_object(atlas, seed, "sideboard",
                               [("body", Box((1.2, 0.45, 0.85)), (0, 0, 0.425), 0.0,
                                 ["wood", "wood", "painted", "wood", "wood", "wood"]),
                                ("box", Box((0.35, 0.3, 0.3)), (-0.25, -0.02, 1.0), 0.3, "fabric"),
                                ("globe", Sphere(0.14), (0.3, 0.0, 0.99), 0.0, "ball")],
                               (1.3, 1.775, 0.0), 0.0))
    # sofa along the left wall
    objs.append(_static_object(atlas, seed, "sofa",
                               [("seat", Box((0.85, 1.7, 0.42)), (0, 0, 0.21), 0.0, "fabric"),
                                ("back", Box((0.22, 1.7, 0.45)), (-0.315, 0, 0.645), 0.0, "fabric")],
                               (-2.075, -0.45, 0.0), 0.0))
    # plant pot and a bin (cylinders), crates (boxes) near the right wall
    objs.append(_static_object(atlas, seed, "pot",
                               [("pot", Cylinder(0.18, 0.45), (0, 0, 0.225), 0.0, "painted")],
                               (-1.85, 0.9, 0.0), 0.0))
    objs.append(_static_object(atlas, seed, "bin",
                               [("bin", Cylinder(0.15, 0.5), (0, 0, 0.25), 0.0, "painted")],
                               (2.2, 0.6, 0.0), 0.0))
    objs.append(_static_object(atlas, seed, "crates",
                               [("low", Box((0.55, 0.45, 0.4)), (0, 0, 0.2), 0.0, "wood"),
                                ("high", Box((0.4, 0.35, 0.3)), (0.0, -0.02, 0.55), -0.55, "painted")],
                               (2.0, -0.7, 0.0), 0.35))
    return objs


# --- movers ---------------------------------------------------------------------------------

def _pingpong(x0: float, v: float, t: np.ndarray, lo: float, hi: float):
    """Walk from x0 at speed v (signed), turning at lo and hi -> (positions, unit directions)."""
    L = hi - lo
    w = (x0 - lo) + v * t if v >= 0 else (hi - x0) - v * t
    q = np.mod(w, 2 * L)
    pos = np.where(q <= L, q, 2 * L - q)
    direction = np.where(q <= L, 1.0, -1.0)
    if v >= 0:
        return lo + pos, direction
    return hi - pos, -direction


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _walker(atlas, seed, name, T, y, speed, x_range, height=1.8, width=0.45, depth=0.3,
            x_mid=0.0) -> SceneObject:
    rng = rng_for(seed, "walker", name)
    t = np.arange(T) / FPS
    dur = (T - 1) / FPS
    x0 = x_mid - speed * dur / 2.0  # may lie outside x_range: the walk folds it back
    x, direction = _pingpong(x0, speed, t, *x_range)
    step_hz = rng.uniform(1.7, 2.0)
    ph = rng.uniform(0, 2 * math.pi)
    bob = 0.02 * np.abs(np.sin(math.pi * step_hz * t + ph))
    sway = 0.015 * np.sin(math.pi * step_hz * t + ph)
    yaw = np.where(direction > 0, 0.0, math.pi) + 0.05 * np.sin(math.pi * step_hz * t + ph + 1.0)
    poses = np.stack([make_pose(rot_z(float(a)), (float(xx), y + float(s), float(b)))
                      for a, xx, s, b in zip(yaw, x, sway, bob)])
    body_h = height - 0.25
    body = Capsule(depth / 2, width / 2, body_h, rz=depth / 2)
    headp = Capsule(0.1, 0.085, 0.24, rz=0.085)
    parts = [Part("body", body, make_pose(np.eye(3), (0, 0, body_h / 2)),
                  np.array([atlas.add(tx.clothes(rng, *_wrap_shape(body), wrap=True, height=body_h),
                                      body.perimeter, body.H, True)]), "clothes"),
             Part("head", headp, make_pose(np.eye(3), (0, 0, height - 0.12)),
                  np.array([atlas.add(tx.head(rng, *_wrap_shape(headp), wrap=True),
                                      headp.perimeter, headp.H, True)]), "head")]
    info = {"size_m": [width, depth, height], "speed_mps": abs(speed), "path_y_m": y,
            "x_range_m": list(x_range), "heading": "+x" if speed > 0 else "-x",
            "shape": "elliptic capsule body + capsule head"}
    return SceneObject(name, "walker", parts, True, poses, info)


def _wrap_shape(prim):
    ea, eb = prim.face_extents()[0]
    cols = int(math.ceil(ea / tx.TEXEL_M))
    rows = int(math.ceil(eb / tx.TEXEL_M)) + 1
    return (rows, cols), (eb / rows, ea / cols)


def move_schedule(T: int) -> tuple[int, int]:
    """Frames (s, e) of the `moved` preset: the pose is constant on [0, s] and on [e, T-1] and
    changes at every frame s+1 .. e (about 1 s of motion, starting at 40 % of the sequence)."""
    s = int(round(0.4 * (T - 1)))
    e = min(T - 1, s + max(1, min(int(round(FPS)), int(round(0.3 * T)))))
    if e <= s:  # T == 2: move between the two frames
        s, e = 0, T - 1
    return s, e


def _chair(atlas, seed, T) -> SceneObject:
    rng = rng_for(seed, "chair")
    s, e = move_schedule(T)
    i = np.arange(T)
    alpha = _smoothstep((i - s) / float(e - s))
    p0, p1 = np.array([-0.5, 1.2]), np.array([0.3, 1.1])
    yaw0, yaw1 = -math.pi / 2 + 0.25, -math.pi / 2 - 0.2  # the seat faces the camera
    lift = 0.12 * np.sin(math.pi * alpha)
    poses = np.stack([make_pose(rot_z(yaw0 + a * (yaw1 - yaw0)),
                                (*(p0 + a * (p1 - p0)), float(z))) for a, z in zip(alpha, lift)])
    seat_h, leg = 0.45, 0.04
    legs = []
    for k, (sx, sy) in enumerate([(-1, -1), (1, -1), (-1, 1), (1, 1)]):
        prim = Box((leg, leg, seat_h - 0.025))
        legs.append(Part(f"leg{k}", prim, make_pose(np.eye(3), (sx * 0.19, sy * 0.19, (seat_h - 0.025) / 2)),
                         _tex_for(atlas, rng, prim, "painted"), "painted"))
    seat = Box((0.44, 0.44, 0.05))
    back = Box((0.04, 0.44, 0.45))
    parts = [Part("seat", seat, make_pose(np.eye(3), (0, 0, seat_h)), _tex_for(atlas, rng, seat, "wood"), "wood"),
             Part("back", back, make_pose(np.eye(3), (-0.2, 0, seat_h + 0.25)),
                  _tex_for(atlas, rng, back, "fabric"), "fabric")] + legs
    moving = [int(k) for k in range(1, T) if not np.allclose(poses[k], poses[k - 1], atol=0, rtol=0)]
    info = {"size_m": [0.44, 0.44, 0.95], "move": {
        "still_until_frame": s, "still_from_frame": e, "moving_frames": moving,
        "rule": "pose constant on frames [0, still_until_frame] and [still_from_frame, T-1]; "
                "it changes at every frame in moving_frames (= still_until_frame+1 .. still_from_frame)",
        "start_xy_m": p0.tolist(), "end_xy_m": p1.tolist(),
        "displacement_m": float(np.linalg.norm(p1 - p0)), "yaw_change_deg": math.degrees(yaw1 - yaw0),
        "lift_max_m": 0.12, "duration_s": (e - s) / FPS}}
    return SceneObject("chair", "movable", parts, True, poses, info)


def _ball(atlas, seed, name, T, y, speed, x_range, radius=0.18, x_mid=0.0) -> SceneObject:
    rng = rng_for(seed, "ball", name)
    t = np.arange(T) / FPS
    dur = (T - 1) / FPS
    x0 = float(np.clip(x_mid - speed * dur / 2.0, *x_range))
    x, _ = _pingpong(x0, speed, t, *x_range)
    poses = np.stack([make_pose(rot_axis_angle((0.0, (xx - x[0]) / radius, 0.0)), (xx, y, radius))
                      for xx in x])
    prim = Sphere(radius)
    part = Part("ball", prim, np.eye(4), _tex_for(atlas, rng, prim, "ball"), "ball")
    info = {"radius_m": radius, "speed_mps": abs(speed), "path_y_m": y, "x_range_m": list(x_range),
            "motion": "rolls without slipping along x"}
    return SceneObject(name, "ball", [part], True, poses, info)


# --- camera -----------------------------------------------------------------------------------

def camera_path(seed: int, T: int, pan: float = 1.0) -> np.ndarray:
    """(T, 4, 4) camera-to-world (OpenCV axes): a smooth hand-held sweep (~0.5-1.2 m over 2 s)
    around (0, -1.5, 1.4) looking into the room, with a little 3-9 Hz shake. pan scales the
    left-right sweep of the point looked at (1: +-0.8 m on the far wall)."""
    rng = rng_for(seed, "camera")
    t = np.arange(T) / FPS
    dur = (T - 1) / FPS
    base = np.array([0.0, -1.5, 1.4])
    amp = np.array([0.6, 0.2, 0.08]) * rng.uniform(0.85, 1.15, 3)
    om = 2 * math.pi / np.array([8.0, 11.0, 5.0]) * rng.uniform(0.9, 1.1, 3)
    # centre the sweep on the sequence's middle so short sequences move too
    ph = -om * dur / 2.0 + rng.uniform(-0.3, 0.3, 3) + np.array([0.0, math.pi / 2, 0.0])
    sgn = np.where(rng.uniform(size=3) < 0.5, -1.0, 1.0)
    pos = base + sgn * amp * np.sin(om * t[:, None] + ph)
    tgt_base = np.array([0.1, 1.6, 0.9])
    tamp = np.array([0.8 * pan, 0.0, 0.2]) * rng.uniform(0.8, 1.2, 3)
    tom = 2 * math.pi / np.array([9.0, 1.0, 6.0]) * rng.uniform(0.9, 1.1, 3)
    tph = -tom * dur / 2.0 + rng.uniform(-0.5, 0.5, 3)
    target = tgt_base + tamp * np.sin(tom * t[:, None] + tph)
    roll = math.radians(2.0) * np.sin(2 * math.pi / 7.0 * t + rng.uniform(0, 2 * math.pi))
    # shake: two sinusoids per axis, 3-9 Hz; ~1.5 mm and ~0.15 deg
    f = rng.uniform(3.0, 9.0, (2, 6))
    p = rng.uniform(0, 2 * math.pi, (2, 6))
    a = np.concatenate([np.full(3, 0.0015), np.full(3, math.radians(0.15))]) * rng.uniform(0.6, 1.0, (2, 6))
    shake = (a[:, None, :] * np.sin(2 * math.pi * f[:, None, :] * t[None, :, None] + p[:, None, :])).sum(0)
    up = np.array([0.0, 0.0, 1.0])
    out = np.empty((T, 4, 4))
    for i in range(T):
        fwd = target[i] - pos[i]
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, up)
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        R = np.stack([right, down, fwd], axis=1)
        R = R @ rot_axis_angle((0.0, 0.0, roll[i])) @ rot_axis_angle(shake[i, 3:])
        out[i] = make_pose(R, pos[i] + shake[i, :3])
    return out


def intrinsics(width: int, height: int) -> np.ndarray:
    f = 0.9 * width
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


# --- the scene --------------------------------------------------------------------------------

class Scene:
    """Static room + furniture, dynamic objects, camera path and textures for one sequence.

    movers: names out of walker, walker_a, walker_b, ball, chair (rosejax.data.synthetic.PRESETS
    says which preset has which). T frames of width x height pixels; everything random comes
    from ``seed`` through independent per-purpose streams (rng_for), so e.g. the static room
    and camera path of a seed are the same in every preset.
    """

    def __init__(self, movers: list[str], T: int, width: int, height: int, seed: int,
                 pan: float | None = None):
        self.T, self.W, self.H, self.seed = T, width, height, seed
        self.preset = "custom"
        self.K = intrinsics(width, height)
        # the moved chair must stay in view: a smaller pan when it is in the scene (pan given:
        # that one, e.g. a static twin on the chair's camera path)
        if pan is None:
            pan = CHAIR_PAN if "chair" in movers else 1.0
        self.c2w = camera_path(seed, T, pan=pan)
        self.timestamps = np.round(T0 + np.arange(T) / FPS, 6)  # = the values the files hold
        atlas = tx.TextureAtlas()
        self.static_objects = [_room(atlas, seed)] + _furniture(atlas, seed)
        dyn = []
        for m in movers:
            if m == "walker":
                dyn.append(_walker(atlas, seed, "walker", T, 0.62, 0.8, (-1.4, 1.8),
                                   x_mid=rng_for(seed, "walker_mid").uniform(-0.3, 0.3)))
            elif m == "walker_a":
                dyn.append(_walker(atlas, seed, "walker_a", T, 0.62, 0.8, (-1.4, 1.8), x_mid=-0.2))
            elif m == "walker_b":
                dyn.append(_walker(atlas, seed, "walker_b", T, 0.95, -0.65, (-1.3, 1.8), height=1.65,
                                   width=0.4, depth=0.27, x_mid=0.4))
            elif m == "ball":
                dyn.append(_ball(atlas, seed, "ball", T, 1.35, 0.6, (-1.5, 1.9), x_mid=-0.5))
            elif m == "chair":
                dyn.append(_chair(atlas, seed, T))
            else:
                raise ValueError(m)
        self.dynamic_objects = dyn
        # texture prefilter for low resolutions: blur to ~the 2x2 sample spacing at 2 m
        atlas.prefilter(0.6 * 2.0 / (2.0 * self.K[0, 0]))
        self.atlas = atlas.finalize()
        self._static_posed = []
        for obj in self.static_objects:
            self._static_posed += self._pose_parts(obj, obj.pose(0), -1)
        self.cloud = CloudGrid(self._static_posed, self.atlas)

    @staticmethod
    def _pose_parts(obj, T_obj, owner):
        out = []
        for part in obj.parts:
            Tw = T_obj @ part.local
            out.append(PosedPart(part.prim, Tw[:3, :3], Tw[:3, 3], part.tex, owner))
        return out

    def posed_parts(self, i: int, dynamic: bool = True, static: bool = True) -> list[PosedPart]:
        parts = list(self._static_posed) if static else []
        if dynamic:
            for k, obj in enumerate(self.dynamic_objects):
                parts += self._pose_parts(obj, obj.pose(i), k)
        return parts

    # --- casting ----------------------------------------------------------------------------

    def _screen_box(self, part: PosedPart, R_cam, o):
        """Pixel bounds (u0, u1, v0, v1) of ``part``'s projected bounding box, "all" when it
        reaches behind the near plane, None when it is entirely behind the camera."""
        if isinstance(part.prim, Room):
            return "all"
        h = part.prim.half_extents()
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
        pc = (corners @ part.R.T + part.c - o) @ R_cam  # camera coords
        z = pc[:, 2]
        if z.max() <= NEAR:
            return None
        if z.min() <= NEAR:
            return "all"
        K = self.K
        u = K[0, 0] * pc[:, 0] / z + K[0, 2]
        v = K[1, 1] * pc[:, 1] / z + K[1, 2]
        return u.min() - 1.0, u.max() + 1.0, v.min() - 1.0, v.max() + 1.0

    @staticmethod
    def _local_dirs(part, R_cam, x, y):
        """camera-plane coords (x, y, 1) -> the part's local ray directions (3 arrays)"""
        M = part.R.T @ R_cam
        return [float(M[k, 0]) * x + (float(M[k, 1]) * y + float(M[k, 2])) for k in range(3)]

    @staticmethod
    def _local_origin(part, o):
        ol = part.R.T @ (o - part.c)
        return [float(ol[0]), float(ol[1]), float(ol[2])]

    def _plane_coords(self, u, v):
        K = self.K
        return (((u - K[0, 2]) / K[0, 0]).astype(np.float32),
                ((v - K[1, 2]) / K[1, 1]).astype(np.float32))

    def cast_grid(self, parts, c2w, gu, gv):
        """Nearest hits of the rays through the pixel coords (u = gu[j], v = gv[i]) ->
        (t (H, W) float32 = camera z of the hit, index into ``parts`` (H, W) int16)."""
        R_cam, o = c2w[:3, :3], c2w[:3, 3]
        X, Y = self._plane_coords(gu, gv)
        t_best = np.full((gv.size, gu.size), np.inf, np.float32)
        id_best = np.full((gv.size, gu.size), -1, np.int16)
        for pid, part in enumerate(parts):
            box = self._screen_box(part, R_cam, o)
            if box is None:
                continue
            if box == "all":
                rs, cs = slice(0, gv.size), slice(0, gu.size)
            else:
                j0, j1 = np.searchsorted(gu, box[0]), np.searchsorted(gu, box[1], side="right")
                i0, i1 = np.searchsorted(gv, box[2]), np.searchsorted(gv, box[3], side="right")
                if j1 <= j0 or i1 <= i0:
                    continue
                rs, cs = slice(int(i0), int(i1)), slice(int(j0), int(j1))
            d = self._local_dirs(part, R_cam, X[cs][None, :], Y[rs][:, None])
            t = part.prim.intersect(self._local_origin(part, o), d)
            sub_t = t_best[rs, cs]
            better = t < sub_t
            np.copyto(sub_t, t, where=better)
            np.copyto(id_best[rs, cs], np.int16(pid), where=better)
        return t_best, id_best

    def cast_points(self, parts, c2w, u, v):
        """As cast_grid for rays through arbitrary pixel coords u, v (N,) -> (t, index) (N,)."""
        R_cam, o = c2w[:3, :3], c2w[:3, 3]
        X, Y = self._plane_coords(u, v)
        t_best = np.full(u.size, np.inf, np.float32)
        id_best = np.full(u.size, -1, np.int16)
        for pid, part in enumerate(parts):
            box = self._screen_box(part, R_cam, o)
            if box is None:
                continue
            if box == "all":
                sel = slice(None)
            else:
                sel = np.flatnonzero((u >= box[0]) & (u <= box[1]) & (v >= box[2]) & (v <= box[3]))
                if sel.size == 0:
                    continue
            d = self._local_dirs(part, R_cam, X[sel], Y[sel])
            t = part.prim.intersect(self._local_origin(part, o), d)
            cur = t_best[sel]
            better = t < cur
            if isinstance(sel, slice):
                np.copyto(t_best, t, where=better)
                np.copyto(id_best, np.int16(pid), where=better)
            else:
                t_best[sel] = np.where(better, t, cur)
                id_best[sel] = np.where(better, np.int16(pid), id_best[sel])
        return t_best, id_best

    def sdf(self, i: int, points: np.ndarray, dynamic: bool = True, static: bool = True):
        """Reference: (N, 3) world points at frame i -> (distance to the nearest surface (N,)
        (a lower bound near elliptic capsules), owner (N,): -1 static, k dynamic object k)."""
        points = np.asarray(points, np.float64)
        best = np.full(len(points), np.inf)
        owner = np.full(len(points), -2, np.int64)
        for part in self.posed_parts(i, dynamic=dynamic, static=static):
            d = part.prim.sdf((points - part.c) @ part.R)
            better = d < best
            best = np.where(better, d, best)
            owner = np.where(better, part.owner, owner)
        return best, owner

    def cast_rays(self, i: int, origins: np.ndarray, dirs: np.ndarray, dynamic: bool = True,
                  static: bool = True):
        """Arbitrary world rays at frame i -> (t (N,) in units of |dir|, +inf for no hit;
        owner (N,) int: -2 none, -1 static, k dynamic object k). No culling (slow path)."""
        origins = np.asarray(origins, np.float64)
        dirs = np.asarray(dirs, np.float64)
        parts = self.posed_parts(i, dynamic=dynamic, static=static)
        t_best = np.full(len(dirs), np.inf)
        owner = np.full(len(dirs), -2, np.int64)
        for part in parts:
            ol = (origins - part.c) @ part.R
            dl = dirs @ part.R
            t = part.prim.intersect([ol[:, 0], ol[:, 1], ol[:, 2]], [dl[:, 0], dl[:, 1], dl[:, 2]])
            better = t < t_best
            t_best = np.where(better, t, t_best)
            owner = np.where(better, part.owner, owner)
        return t_best, owner

    def shade(self, parts, c2w, u, v, t, ids, want_cells: bool = False):
        """Colour of nearest hits at pixel coords u, v (N,) -> (rgb (N, 3) float32,
        key (N,) int32 = part index * 8 + face: equal keys = same smooth surface patch,
        cells (N,) int32 index of the static cloud cell hit, -1 for dynamic hits; only when
        want_cells, else None)."""
        R_cam, o = c2w[:3, :3], c2w[:3, 3]
        X, Y = self._plane_coords(u, v)
        n = t.size
        rgb = np.empty((n, 3), np.float32)
        key = np.empty(n, np.int32)
        cells = np.full(n, -1, np.int32) if want_cells else None
        order = np.argsort(ids, kind="stable")
        counts = np.bincount(ids.astype(np.int64) + 1, minlength=len(parts) + 1)
        starts = np.cumsum(counts)  # group pid occupies order[starts[pid]: starts[pid + 1]]
        for pid, part in enumerate(parts):
            idx = order[starts[pid]: starts[pid + 1]]
            if idx.size == 0:
                continue
            tt = t[idx]
            ol = self._local_origin(part, o)
            d = self._local_dirs(part, R_cam, X[idx], Y[idx])
            pl = [ol[k] + tt * d[k] for k in range(3)]
            face, a, b, n0, n1, n2 = part.prim.surface(pl)
            R, c = part.R, part.c
            nw = [float(R[k, 0]) * n0 + float(R[k, 1]) * n1 + float(R[k, 2]) * n2 for k in range(3)]
            pw = [float(c[k]) + float(R[k, 0]) * pl[0] + float(R[k, 1]) * pl[1] + float(R[k, 2]) * pl[2]
                  for k in range(3)]
            tid = part.tex[face] if part.tex.size > 1 else np.full(idx.size, part.tex[0])
            rgb[idx] = self.atlas.sample(tid, a, b) * shading(nw, pw)[:, None]
            key[idx] = face.astype(np.int32) + pid * 8
            if want_cells and part.cells is not None:
                cells[idx] = _cell_index(part.cells, face, a, b)
        if counts[0]:  # rays that hit nothing (cannot happen inside the closed room)
            rgb[order[: counts[0]]] = 0.0
            key[order[: counts[0]]] = -1
        return rgb, key, cells

    def fine_factor(self) -> int:
        """Rays per pixel side that fine_cells casts so that one ray's footprint at 2 m stays
        below ~2/3 of a cloud cell (1 at 320x240 and above: no fine pass)."""
        return max(1, int(math.ceil((2.0 / self.K[0, 0]) / (self.cloud.spacing / 1.5))))

    def fine_cells(self, i: int) -> np.ndarray:
        """The cloud cells hit by a k x k-per-pixel ray grid of frame i (k = fine_factor)."""
        k = self.fine_factor()
        out = [np.zeros(0, np.int32)]
        if k <= 1:
            return out[0]
        parts = self.posed_parts(i)
        gu = (np.arange(self.W * k) + 0.5) / k - 0.5
        gv = (np.arange(self.H * k) + 0.5) / k - 0.5
        t, ids = self.cast_grid(parts, self.c2w[i], gu, gv)
        R_cam, o = self.c2w[i][:3, :3], self.c2w[i][:3, 3]
        X, Y = self._plane_coords(gu, gv)
        X = np.broadcast_to(X[None, :], t.shape).ravel()
        Y = np.broadcast_to(Y[:, None], t.shape).ravel()
        t, ids = t.ravel(), ids.ravel()
        for pid, part in enumerate(parts):
            if part.cells is None:
                continue
            idx = np.flatnonzero(ids == pid)
            if idx.size == 0:
                continue
            ol = self._local_origin(part, o)
            d = self._local_dirs(part, R_cam, X[idx], Y[idx])
            face, a, b, *_ = part.prim.surface([ol[q] + t[idx] * d[q] for q in range(3)])
            out.append(_cell_index(part.cells, face, a, b))
        return np.concatenate(out)

    def render(self, i: int):
        """Frame i -> (rgb (H, W, 3) uint8, depth (H, W) float32, instance (H, W) uint8 with 0 =
        static and k + 1 = dynamic object k, cells (H, W) int32: the static cloud cell each
        pixel-centre ray hits, -1 on dynamic objects).

        Depth and instance come from the ray through each pixel centre. Colour: that ray's
        shaded hit, except at pixels whose 3x3 neighbourhood sees more than one surface patch
        (geometric edges, box face edges): those average 2x2 sub-pixel rays (offsets +-0.25 px).
        Interior pixels need no supersampling because the textures are band-limited.
        """
        H, W = self.H, self.W
        c2w = self.c2w[i]
        parts = self.posed_parts(i)
        gu = np.arange(W, dtype=np.float64)
        gv = np.arange(H, dtype=np.float64)
        depth, ids = self.cast_grid(parts, c2w, gu, gv)
        uu = np.broadcast_to(gu[None, :], (H, W)).ravel()
        vv = np.broadcast_to(gv[:, None], (H, W)).ravel()
        col, key, cells = self.shade(parts, c2w, uu, vv, depth.ravel(), ids.ravel(), want_cells=True)
        col = col.reshape(H, W, 3)
        key = key.reshape(H, W)
        kp = np.pad(key, 1, mode="edge")
        edge = np.zeros((H, W), bool)
        for dv in range(3):
            for du in range(3):
                if dv != 1 or du != 1:
                    edge |= kp[dv: dv + H, du: du + W] != key
        ev, eu = np.nonzero(edge)
        if ev.size:
            su = (eu[:, None] + np.array([-0.25, 0.25, -0.25, 0.25])).ravel()
            sv = (ev[:, None] + np.array([-0.25, -0.25, 0.25, 0.25])).ravel()
            ts, ids_s = self.cast_points(parts, c2w, su, sv)
            cs, _, _ = self.shade(parts, c2w, su, sv, ts, ids_s)
            col[ev, eu] = cs.reshape(-1, 4, 3).mean(axis=1)
        rgb = np.clip(np.rint(col * 255.0), 0, 255).astype(np.uint8)
        owners = np.array([p.owner + 1 for p in parts], np.uint8)
        return rgb, depth, owners[ids], cells.reshape(H, W)


def _cell_index(cells, face, a, b) -> np.ndarray:
    """Cloud cell index of surface coords (a, b) on ``face`` of a static part."""
    off, n_a, inv_a, inv_b, n_b = cells
    fi = face.astype(np.intp)
    ia = np.clip((a * inv_a[fi]).astype(np.int32), 0, n_a[fi] - 1)
    ib = np.clip((b * inv_b[fi]).astype(np.int32), 0, n_b[fi] - 1)
    return off[fi] + ib * n_a[fi] + ia


def shading(n, p) -> np.ndarray:
    """View-independent Lambert shading: n, p (3, N) world normals and points -> (N,) factor."""
    dirl = float(LIGHT_DIR[0]) * n[0] + float(LIGHT_DIR[1]) * n[1] + float(LIGHT_DIR[2]) * n[2]
    lx, ly, lz = (float(LAMP_POS[k]) - p[k] for k in range(3))
    d2 = lx * lx + ly * ly + lz * lz
    lamp = (n[0] * lx + n[1] * ly + n[2] * lz) / np.sqrt(d2)
    return (AMBIENT + DIFFUSE * np.maximum(dirl, 0.0)
            + LAMP * np.maximum(lamp, 0.0) / (1.0 + d2 / 6.0)).astype(np.float32)


# --- static point cloud -------------------------------------------------------------------------

class CloudGrid:
    """Samples of every static surface on regular cells: each face of each static part is cut
    into cells of side <= spacing in its (a, b) surface coordinates (cylinder caps: half that,
    keeping the cells that overlap the disc); a cell's sample is the surface point at its centre
    (on caps, clipped into the disc), so every surface point lies within spacing / sqrt(2) of its
    cell's sample. A cell is *seen* when a pixel-centre ray of some frame hits it (or, at low
    resolutions, a ray of a finer grid: see Scene.fine_cells). Samples are only computed for the
    cells asked for (``samples``)."""

    def __init__(self, parts: list[PosedPart], atlas, spacing: float = CLOUD_SPACING):
        self.atlas = atlas
        self.spacing = spacing
        self.faces = []  # (offset, part, face, n_a, n_b, cell)
        total = 0
        for part in parts:
            prim = part.prim
            off, na, nb, ia, ib = [], [], [], [], []
            for f, ((ea, eb), cs) in enumerate(zip(prim.face_extents(), prim.cell_sizes(spacing))):
                n_a, n_b = max(1, int(math.ceil(ea / cs - 1e-9))), max(1, int(math.ceil(eb / cs - 1e-9)))
                cell = (ea / n_a, eb / n_b)
                self.faces.append((total, part, f, n_a, n_b, cell))
                off.append(total), na.append(n_a), nb.append(n_b), ia.append(1 / cell[0]), ib.append(1 / cell[1])
                total += n_a * n_b
            part.cells = (np.array(off, np.int32), np.array(na, np.int32), np.array(ia, np.float32),
                          np.array(ib, np.float32), np.array(nb, np.int32))
        self.size = total
        self._offsets = np.array([f[0] for f in self.faces] + [total], np.int64)

    def new_seen(self) -> np.ndarray:
        return np.zeros(self.size, bool)

    def samples(self, cells: np.ndarray):
        """Cell indices -> (points (M, 3) world, normals (M, 3), colours (M, 3) uint8) of the
        valid ones (cap cells that miss the disc are dropped)."""
        cells = np.unique(np.asarray(cells, np.int64))
        grp = np.searchsorted(self._offsets, cells, side="right") - 1
        pts, nrm, cols = [], [], []
        for g in np.unique(grp):
            off, part, f, n_a, n_b, cell = self.faces[g]
            local = cells[grp == g] - off
            aa = (local % n_a + 0.5) * cell[0]
            bb = (local // n_a + 0.5) * cell[1]
            p, n, ok = part.prim.surface_point(f, aa, bb, cell)
            p, n, aa, bb = p[ok], n[ok], aa[ok], bb[ok]
            pw = p @ part.R.T + part.c
            nw = n @ part.R.T
            alb = self.atlas.sample(np.full(aa.size, part.tex[f]), aa.astype(np.float32), bb.astype(np.float32))
            c = alb * shading(nw.T.astype(np.float32), pw.T.astype(np.float32))[:, None]
            pts.append(pw), nrm.append(nw), cols.append(np.clip(np.rint(c * 255), 0, 255).astype(np.uint8))
        if not pts:
            return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
        return np.concatenate(pts), np.concatenate(nrm), np.concatenate(cols)
