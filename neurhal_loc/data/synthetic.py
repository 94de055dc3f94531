"""Procedural RGB-D indoor scenes, rendered by ray casting, written in the 7-Scenes layout.

A scene is a room (an axis-aligned box seen from inside: walls, floor, ceiling) with box-shaped
occluders standing on the floor. Every surface carries a texture (procedural, or crops of real
images passed in) lit by Lambertian shading, so colour does not depend on the viewpoint. A camera
loops around the room while its heading swings in and out, so the frames give pairs over the
whole overlap range, with keypoints occluded by the boxes (inpainted) and out of view (outpainted).

World frame: z up, metres. Cameras follow OpenCV (x right, y down, z forward).
Everything is deterministic from the seed.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from ..covisibility import Label
from ..errors import DatasetError, StoreWriteError
from ..geometry import Size, in_image, intrinsics_matrix, invert_pose, make_pose, project, transform_points
from ..options import setting

TEXELS_PER_M = 110  # texture resolution: about one texel per pixel at 3 m for a 320-px, 60-degree camera
SCENE_FILE = "scene.json"
# In-plane (u, v) world axes of a face whose normal is along x, y or z.
_IN_PLANE = np.array([[1, 2], [0, 2], [0, 1]])


@dataclass(frozen=True)
class SceneConfig:
    """Sizes and ranges of a synthetic scene; every range is sampled from the seed."""

    frames: int = 50
    width: int = 320
    height: int = 240
    horizontal_fov_deg: float = 60.0
    room_size_m: tuple[tuple[float, float], ...] = ((4.0, 8.0), (4.0, 7.0), (2.5, 3.2))
    boxes: tuple[int, int] = (5, 9)
    loops: float = 1.0  # how many times the camera goes around the room
    heading_swing_deg: float = 70.0  # amplitude of the heading's swing away from the path tangent
    supersample: int = 2  # colour rays per pixel side (anti-aliasing)


@dataclass(frozen=True)
class SynthOptions:
    """What ``dataset synth`` asks for; the rest of the scene comes from SceneConfig and the seed."""

    seed: int = setting(0, "Scene seed: room, occluders, textures and camera path.")
    frames: int = setting(SceneConfig.frames, "Frames along the camera path.", low=2)
    size: Size = setting((SceneConfig.width, SceneConfig.height), "Image resolution.", kind="size")

    def scene_config(self) -> SceneConfig:
        return SceneConfig(frames=self.frames, width=self.size[0], height=self.size[1])


@dataclass
class SyntheticScene:
    room: np.ndarray  # (3,) room extent; the room spans [0, room]
    boxes: np.ndarray  # (B, 2, 3) min and max corners
    K: np.ndarray
    size: Size
    poses: np.ndarray  # (F, 4, 4) cam_from_world
    lights: np.ndarray  # (L, 3) point lights
    textures: "SurfaceTextures | None" = None
    supersample: int = 2
    seed: int = 0
    config: dict = field(default_factory=dict)

    # ---------------------------------------------------------------- generation

    @classmethod
    def generate(
        cls, seed: int = 0, config: SceneConfig | None = None, texture_images: Sequence[np.ndarray] | None = None
    ) -> "SyntheticScene":
        """A random room, occluders, lights, textures and camera loop from ``seed``.

        ``texture_images`` (RGB uint8, any size): real images to crop surface textures from; half
        the surfaces use them when given, the others stay procedural.
        """
        config = config or SceneConfig()
        rng = np.random.default_rng(seed)
        room = np.array([rng.uniform(lo, hi) for lo, hi in config.room_size_m])
        path = _camera_path(rng, room, config)
        boxes = _place_boxes(rng, room, path[:, :2], rng.integers(config.boxes[0], config.boxes[1] + 1))
        fx = config.width / 2 / np.tan(np.radians(config.horizontal_fov_deg) / 2)
        K = intrinsics_matrix(fx, fx, (config.width - 1) / 2, (config.height - 1) / 2)
        poses = np.stack([_look_pose(p) for p in path])
        lights = np.array(
            [[rng.uniform(0.2, 0.8) * room[0], rng.uniform(0.2, 0.8) * room[1], room[2] - 0.05] for _ in range(3)]
        )
        rects = _face_rects(room, boxes)
        images = [_texture(rng, i, rect[2:], texture_images) for i, rect in enumerate(rects)]
        textures = SurfaceTextures.pack(images, rects[:, :2])
        return cls(
            room=room,
            boxes=boxes,
            K=K,
            size=(config.width, config.height),
            poses=poses,
            lights=lights,
            textures=textures,
            supersample=config.supersample,
            seed=seed,
            config=asdict(config),
        )

    # ---------------------------------------------------------------- ray casting

    def cast(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """First hit of rays origin + t d from one origin inside the room.

        Returns t (N,), surface id (N,) and the hit face's axis (N,) (0: x, 1: y, 2: z).
        Surfaces: room faces 0..5 (x=0, x=X, y=0, y=Y, floor, ceiling), then 6 faces per box.
        Per-axis arrays rather than (N, 3) reductions: this is the renderer's hot loop.
        """
        d = [np.ascontiguousarray(dirs[:, a]) for a in range(3)]
        with np.errstate(divide="ignore"):
            inv = [1.0 / d[a] for a in range(3)]
        # The room seen from inside: the ray leaves through the nearest face ahead of it.
        t_axes = []
        for a in range(3):
            ta = (np.where(d[a] > 0, self.room[a], 0.0) - origin[a]) * inv[a]
            ta[~np.isfinite(ta) | (ta < 0)] = np.inf
            t_axes.append(ta)
        t = np.minimum(np.minimum(t_axes[0], t_axes[1]), t_axes[2])
        axis = np.where(t == t_axes[0], 0, np.where(t == t_axes[1], 1, 2))
        positive = np.choose(axis, d) > 0
        surface = 2 * axis + positive
        for b, (lo, hi) in enumerate(self.boxes):
            near, far = [], []
            with np.errstate(invalid="ignore"):
                for a in range(3):
                    t1 = (lo[a] - origin[a]) * inv[a]
                    t2 = (hi[a] - origin[a]) * inv[a]
                    near.append(np.fmin(t1, t2))
                    far.append(np.fmax(t1, t2))
            t_near = np.maximum(np.maximum(near[0], near[1]), near[2])
            t_far = np.minimum(np.minimum(far[0], far[1]), far[2])
            hit = (t_near <= t_far) & (t_near > 1e-6) & (t_near < t)
            if not hit.any():
                continue
            tn = t_near[hit]
            hit_axis = np.where(tn == near[0][hit], 0, np.where(tn == near[1][hit], 1, 2))
            through_high_face = np.choose(hit_axis, [d[0][hit], d[1][hit], d[2][hit]]) < 0
            t[hit] = tn
            axis[hit] = hit_axis
            surface[hit] = 6 + 6 * b + 2 * hit_axis + through_high_face
        return t, surface, axis

    def _rays(self, cam_from_world: np.ndarray, scale: int) -> tuple[np.ndarray, np.ndarray]:
        """World-space origin and directions (with unit camera z) of pixel rays at ``scale`` x resolution."""
        w, h = self.size[0] * scale, self.size[1] * scale
        xs = (np.arange(w) + 0.5) / scale - 0.5
        ys = (np.arange(h) + 0.5) / scale - 0.5
        gx, gy = np.meshgrid(xs, ys)
        rays_cam = np.stack(
            [(gx - self.K[0, 2]) / self.K[0, 0], (gy - self.K[1, 2]) / self.K[1, 1], np.ones_like(gx)], -1
        ).reshape(-1, 3)
        world_from_cam = invert_pose(cam_from_world)
        return world_from_cam[:3, 3], rays_cam @ world_from_cam[:3, :3].T

    def render_depth(self, cam_from_world: np.ndarray) -> np.ndarray:
        """Exact depth (z in the camera, metres) at the pixel centres, float32 (H, W)."""
        origin, dirs = self._rays(cam_from_world, 1)
        t, _, _ = self.cast(origin, dirs)
        return t.reshape(self.size[1], self.size[0]).astype(np.float32)  # unit camera-z rays: t is depth

    def render_color(self, cam_from_world: np.ndarray) -> np.ndarray:
        """Textured, shaded RGB uint8 (H, W, 3), supersampled for anti-aliasing."""
        if self.textures is None:
            raise ValueError("this scene was loaded without textures; regenerate it from its seed to render colour")
        s = self.supersample
        origin, dirs = self._rays(cam_from_world, s)
        t, surface, axis = self.cast(origin, dirs)
        points = origin + dirs * t[:, None]
        rgb = self._albedo(points, surface, axis) * self._shading(points, surface, axis)[:, None]
        rgb = rgb.reshape(self.size[1] * s, self.size[0] * s, 3).astype(np.float32)
        if s > 1:
            rgb = cv2.resize(rgb, self.size, interpolation=cv2.INTER_AREA)
        return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)

    def _albedo(self, points: np.ndarray, surface: np.ndarray, axis: np.ndarray) -> np.ndarray:
        """Bilinear lookup in each face's own texture, which spans the whole face (no tiling)."""
        tex = self.textures
        atlas, offsets, widths, heights, origins = tex.atlas, tex.offsets, tex.widths, tex.heights, tex.origins
        idx = np.arange(len(points))
        u_axis, v_axis = _IN_PLANE[axis, 0], _IN_PLANE[axis, 1]
        u = (points[idx, u_axis] - origins[surface, 0]) * TEXELS_PER_M
        v = (points[idx, v_axis] - origins[surface, 1]) * TEXELS_PER_M
        w, h = widths[surface], heights[surface]
        u = np.clip(u, 0, w - 1.001)
        v = np.clip(v, 0, h - 1.001)
        u0, v0 = u.astype(np.intp), v.astype(np.intp)
        fu, fv = (u - u0)[:, None], (v - v0)[:, None]
        base = offsets[surface] + v0 * w + u0
        return (
            atlas[base] * (1 - fu) * (1 - fv)
            + atlas[base + 1] * fu * (1 - fv)
            + atlas[base + w] * (1 - fu) * fv
            + atlas[base + w + 1] * fu * fv
        )

    def _shading(self, points: np.ndarray, surface: np.ndarray, axis: np.ndarray) -> np.ndarray:
        """Ambient plus Lambertian point lights with distance falloff (no shadows)."""
        normal_sign = _normal_sign(surface)
        shade = np.full(len(points), 0.45)
        idx = np.arange(len(points))
        for light in self.lights:
            to_light = light - points
            dist = np.sqrt(np.einsum("ij,ij->i", to_light, to_light))
            cos = np.maximum(0.0, to_light[idx, axis] * normal_sign / np.maximum(dist, 1e-9))
            shade += 0.9 * cos / (1.0 + 0.15 * dist**2)
        return shade / 1.4

    # ---------------------------------------------------------------- ground truth

    def visibility_labels(self, points_world: np.ndarray, cam_from_world: np.ndarray, tol: float = 0.01) -> np.ndarray:
        """Ground-truth label of world points in a camera, from the geometry rather than depth maps:
        outside the image or behind the camera -> outpainted; another surface nearer along the
        ray (by more than ``tol`` relatively) -> inpainted; else identified."""
        uv, z = project(transform_points(cam_from_world, points_world), self.K)
        labels = np.full(len(points_world), Label.OUTPAINTED, dtype=np.int8)
        inside = in_image(uv, self.size) & (z > 1e-6)
        centre = invert_pose(cam_from_world)[:3, 3]
        dirs = points_world[inside] - centre
        t, _, _ = self.cast(centre, dirs)  # t = 1 at the point itself
        labels[inside] = np.where(t >= 1.0 - tol, Label.IDENTIFIED, Label.INPAINTED)
        return labels

    # ---------------------------------------------------------------- files

    def describe(self) -> str:
        return f"{len(self.poses)} frames ({len(self.boxes)} occluders, room {' x '.join(f'{v:.1f}' for v in self.room)} m)"

    def write(self, out_dir: str | Path) -> Path:
        """Render every frame into ``out_dir`` in the 7-Scenes layout, plus scene.json (geometry, written last: a
        scene without it is incomplete). A file that cannot be written is a StoreWriteError naming it."""
        out_dir = Path(out_dir)
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
            np.savetxt(out_dir / "camera-intrinsics.txt", self.K, fmt="%.10f")
            for i, pose in enumerate(self.poses):
                stem = out_dir / f"frame-{i:06d}"
                _write_png(Path(f"{stem}.color.png"), cv2.cvtColor(self.render_color(pose), cv2.COLOR_RGB2BGR))
                depth_mm = np.clip(np.rint(self.render_depth(pose) * 1000.0), 0, 65534).astype(np.uint16)
                _write_png(Path(f"{stem}.depth.png"), depth_mm)
                np.savetxt(f"{stem}.pose.txt", invert_pose(pose), fmt="%.12f")
            (out_dir / SCENE_FILE).write_text(json.dumps(self.geometry_json(), indent=1))
        except OSError as exc:  # a read-only folder, a full disk, a file where the folder goes
            raise StoreWriteError(Path(exc.filename or out_dir), f"cannot be written ({exc.strerror or exc})") from None
        return out_dir

    def geometry_json(self) -> dict:
        return {
            "seed": self.seed,
            "config": self.config,
            "room": self.room.tolist(),
            "boxes": self.boxes.tolist(),
            "K": self.K.tolist(),
            "size": list(self.size),
            "lights": self.lights.tolist(),
            "cam_from_world": self.poses.tolist(),
        }

    @classmethod
    def load_geometry(cls, folder: str | Path) -> "SyntheticScene":
        """The scene (without textures) that ``write`` put in ``folder``, for ground-truth queries."""
        doc = json.loads((Path(folder) / SCENE_FILE).read_text())
        return cls(
            room=np.array(doc["room"]),
            boxes=np.array(doc["boxes"]).reshape(-1, 2, 3),
            K=np.array(doc["K"]),
            size=tuple(doc["size"]),
            poses=np.array(doc["cam_from_world"]),
            lights=np.array(doc["lights"]),
            seed=doc["seed"],
            config=doc["config"],
        )


def _write_png(path: Path, image: np.ndarray) -> None:
    """Encoded here and written by Python: cv2.imwrite returns False on a failed write, where this raises OSError."""
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise OSError(f"OpenCV could not encode {path.name}")
    path.write_bytes(data.tobytes())


def new_scene_folder(out_dir: str | Path) -> Path:
    """The folder ``dataset synth`` renders into, made if missing, before any rendering. A folder that holds anything
    is refused (a scene written over another leaves the other's frames beside its own), as are a file in the way
    and a folder this user cannot write: one line each, not a traceback."""
    out_dir = Path(out_dir)
    blocker = next((p for p in (out_dir, *out_dir.parents) if p.exists() and not p.is_dir()), None)
    if blocker is not None:
        where = "" if blocker == out_dir else f", so no folder {out_dir} can be made under it"
        raise DatasetError(blocker, f"is a file{where}; dataset synth writes a scene into a new or empty folder")
    try:
        entries = sorted(e.name for e in out_dir.iterdir()) if out_dir.is_dir() else []
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DatasetError(out_dir, f"cannot be made or read ({exc.strerror or exc})") from None
    if entries:
        raise DatasetError(out_dir, f"is not empty (it holds {entries[0]}{', ...' if len(entries) > 1 else ''}): dataset "
                           "synth writes a scene into a new or empty folder, so that no frame of another scene is left "
                           "beside its own; give another folder or remove this one")
    if not os.access(out_dir, os.W_OK | os.X_OK):
        raise DatasetError(out_dir, "is not writable by this user")
    return out_dir


def render_scene(out_dir: str | Path, seed: int = 0, config: SceneConfig | None = None) -> Path:
    """Generate and write a synthetic scene; returns the dataset folder."""
    return SyntheticScene.generate(seed, config).write(out_dir)


# ---------------------------------------------------------------------------------------------
# Scene construction helpers


@dataclass
class SurfaceTextures:
    """All faces' textures in one flat texel array, so one gather serves every pixel."""

    atlas: np.ndarray  # (M, 3) float32 texels
    offsets: np.ndarray  # (S,) start of each face's texture in the atlas
    widths: np.ndarray  # (S,)
    heights: np.ndarray  # (S,)
    origins: np.ndarray  # (S, 2) world (u, v) of each texture's first texel

    @classmethod
    def pack(cls, images: Sequence[np.ndarray], origins: np.ndarray) -> "SurfaceTextures":
        heights = np.array([im.shape[0] for im in images])
        widths = np.array([im.shape[1] for im in images])
        offsets = np.concatenate([[0], np.cumsum(heights * widths)[:-1]])
        atlas = np.concatenate([im.reshape(-1, 3) for im in images]).astype(np.float32)
        return cls(atlas, offsets, widths, heights, np.asarray(origins, dtype=np.float64))


def _face_rects(room: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(S, 4): u0, v0, u extent, v extent (metres) of every surface, in surface-id order."""
    rects = []
    for lo, hi in [(np.zeros(3), room)] + [(b[0], b[1]) for b in boxes]:
        for a in range(3):
            u, v = _IN_PLANE[a]
            rects += [[lo[u], lo[v], hi[u] - lo[u], hi[v] - lo[v]]] * 2  # the two faces along axis a
    return np.array(rects)


def _normal_sign(surface: np.ndarray) -> np.ndarray:
    """Sign of each surface's normal along its axis: room faces point inwards, box faces outwards."""
    high_face = (surface % 2) == 1
    return np.where(surface < 6, np.where(high_face, -1.0, 1.0), np.where(high_face, 1.0, -1.0))


def _camera_path(rng: np.random.Generator, room: np.ndarray, config: SceneConfig) -> np.ndarray:
    """(F, 6): position x, y, z and heading, pitch, roll (radians) along a loop around the room."""
    F = config.frames
    s = np.linspace(0, 2 * np.pi * config.loops, F, endpoint=False) + rng.uniform(0, 2 * np.pi)
    ax, ay = rng.uniform(0.22, 0.32) * room[0], rng.uniform(0.22, 0.32) * room[1]
    wobble = rng.uniform(0.05, 0.12)
    x = room[0] / 2 + ax * np.cos(s) * (1 + wobble * np.sin(3 * s))
    y = room[1] / 2 + ay * np.sin(s) * (1 + wobble * np.cos(2 * s))
    z = rng.uniform(1.3, 1.6) + 0.15 * np.sin(2 * s + rng.uniform(0, 6))
    tangent = np.arctan2(np.gradient(y), np.gradient(x))
    swing = np.radians(config.heading_swing_deg)
    phase = rng.uniform(0, 2 * np.pi)
    heading = tangent + swing * np.sin(2.5 * s + phase) + rng.uniform(-0.1, 0.1, F)
    pitch = np.radians(-8 + 8 * np.sin(1.5 * s + phase)) + rng.uniform(-0.03, 0.03, F)
    roll = rng.uniform(-0.04, 0.04, F)
    return np.stack([x, y, z, heading, pitch, roll], -1)


def _look_pose(p: np.ndarray) -> np.ndarray:
    """cam_from_world of a camera at p[:3] with heading (about world z), pitch and roll."""
    heading, pitch, roll = p[3:]
    forward = np.array([np.cos(pitch) * np.cos(heading), np.cos(pitch) * np.sin(heading), np.sin(pitch)])
    right = np.array([np.sin(heading), -np.cos(heading), 0.0])
    down = np.cross(forward, right)
    # roll about the optical axis
    c, s = np.cos(roll), np.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    world_from_cam_R = np.stack([right, down, forward], axis=1)
    return make_pose(world_from_cam_R.T, -world_from_cam_R.T @ p[:3])


def _place_boxes(rng: np.random.Generator, room: np.ndarray, path_xy: np.ndarray, n: int) -> np.ndarray:
    """Boxes on the floor that keep clear of the camera path (0.35 m) and of each other.

    A third of them stand inside the camera loop, tall, so that views across the room are occluded.
    """
    boxes = []
    n_central = max(1, n // 3)
    for attempt in range(600):
        if len(boxes) == n:
            break
        central = len(boxes) < n_central and attempt < 300
        if central:
            size = np.array([rng.uniform(0.3, 0.8), rng.uniform(0.3, 0.8), rng.uniform(1.0, min(2.2, room[2] - 0.3))])
            centre = room[:2] / 2 + rng.uniform(-0.15, 0.15, 2) * room[:2]
            lo_xy = np.clip(centre - size[:2] / 2, 0.05, room[:2] - size[:2] - 0.05)
        else:
            size = np.array([rng.uniform(0.3, 1.3), rng.uniform(0.3, 1.3), rng.uniform(0.4, min(2.2, room[2] - 0.3))])
            lo_xy = rng.uniform([0.05, 0.05], room[:2] - size[:2] - 0.05)
        lo = np.array([lo_xy[0], lo_xy[1], 0.0])
        hi = lo + size
        margin = 0.35
        near_path = np.all((path_xy > lo[:2] - margin) & (path_xy < hi[:2] + margin), axis=1).any()
        overlaps = any(np.all(lo[:2] < b[1][:2]) and np.all(hi[:2] > b[0][:2]) for b in boxes)
        if not near_path and not overlaps:
            boxes.append((lo, hi))
    return np.array(boxes).reshape(-1, 2, 3)


def _value_noise(rng: np.random.Generator, size: int, octaves: int = 5) -> np.ndarray:
    """Fractal value noise in [0, 1], (size, size)."""
    out = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = 2 ** (o + 2)
        grid = rng.random((cells, cells)).astype(np.float32)
        out += amp * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.55
    out /= total
    return (out - out.min()) / max(out.max() - out.min(), 1e-6)


def _muted_color(rng: np.random.Generator) -> np.ndarray:
    """An RGB colour of indoor-like saturation and brightness."""
    hsv = np.uint8([[[rng.integers(0, 180), rng.integers(15, 150), rng.integers(60, 240)]]])
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float64)


def _texture(
    rng: np.random.Generator, surface: int, extent_m: np.ndarray, images: Sequence[np.ndarray] | None
) -> np.ndarray:
    """RGB uint8 texture spanning a face of ``extent_m`` (u, v) metres: a crop of a real image, or
    fractal noise with shapes drawn over it."""
    w = max(2, int(np.ceil(extent_m[0] * TEXELS_PER_M)) + 1)
    h = max(2, int(np.ceil(extent_m[1] * TEXELS_PER_M)) + 1)
    if images and rng.random() < 0.5:
        img = images[rng.integers(len(images))]
        scale = rng.uniform(0.4, 1.0)
        cw = max(8, int(img.shape[1] * scale))
        ch = max(8, min(img.shape[0], int(cw * h / w)))
        y0 = rng.integers(0, img.shape[0] - ch + 1)
        x0 = rng.integers(0, img.shape[1] - cw + 1)
        crop = np.ascontiguousarray(img[y0 : y0 + ch, x0 : x0 + cw])
        return cv2.resize(crop, (w, h), interpolation=cv2.INTER_AREA)
    base, tint = _muted_color(rng), rng.uniform(-50, 50, 3)
    noise = cv2.resize(_value_noise(rng, 128), (w, h), interpolation=cv2.INTER_LINEAR)
    tex = np.ascontiguousarray(np.clip(base + tint * (noise[..., None] - 0.5) * 2, 0, 255).astype(np.uint8))
    area = extent_m[0] * extent_m[1]
    density = 8.0 if surface != 5 else 1.0  # shapes per square metre; the ceiling is plainer
    for _ in range(int(rng.poisson(density * area)) + 2):
        color = tuple(int(c) for c in _muted_color(rng))
        size = int(rng.uniform(0.03, 0.45) * TEXELS_PER_M)
        p = np.array([rng.integers(0, w), rng.integers(0, h)])
        q = tuple(int(v) for v in p + rng.integers(-size, size + 1, 2))
        p = tuple(int(v) for v in p)
        kind = rng.integers(4)
        if kind == 0:
            cv2.rectangle(tex, p, q, color, -1 if rng.random() < 0.6 else int(rng.integers(2, 6)))
        elif kind == 1:
            cv2.circle(tex, p, max(3, size // 2), color, -1 if rng.random() < 0.6 else 3)
        elif kind == 2:
            cv2.line(tex, p, q, color, int(rng.integers(2, 7)))
        else:
            pts = (np.array(p) + rng.integers(-size, size + 1, (int(rng.integers(3, 7)), 2))).astype(np.int32)
            cv2.fillPoly(tex, [pts], color)
    grain = rng.normal(0, 5, tex.shape)
    return np.clip(tex + grain, 0, 255).astype(np.uint8)

