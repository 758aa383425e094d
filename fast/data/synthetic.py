"""A procedural scene-flow data set in FlowNet3D's FlyingThings3D `.npz` format, deterministic from a seed.

``python -m fast.data.synthetic OUT [--train N] [--test N] [--seed S]`` writes ``OUT/train/000000.npz ...`` and
``OUT/test/...``; `fast.data.FlyingThings3D` reads them like FlowNet3D's processed FlyingThings3D.

A scene is what FlyingThings3D is made of, in miniature: 4 to 9 rigid objects (trimesh primitives:
box, icosphere, cylinder, capsule, cone, torus; random sizes 0.4-3 m, poses, two-colour checker
textures) floating 2-14 m in front of a floor and a back wall 16-30 m away (checker-textured, the
wall tilted by up to 25 degrees). Between the two frames every object moves rigidly (a rotation of
up to about 12 degrees about its centre and a translation of 0.05-0.6 m) and so does the camera (up
to 2 degrees and 0.3 m); flows come out at 0.1-1 m, FlyingThings3D's range.

Each frame is what the camera *sees*: FlyingThings3D's camera (960 x 540 pixels, f = 1050 px,
principal point (479.5, 269.5)) casts a ray through the centre of each pixel; the first surface hit
is that pixel's point (exact ray/triangle intersection, vectorised: with all rays of a camera sharing
one origin, Moller-Trumbore reduces to three (rays x 3) @ (3 x faces) products per object,
`fast.data.rays`). As in FlowNet3D's FlyingThings3D preprocessing:

* each frame's points are 8192 pixels drawn uniformly without replacement from those with depth
  `z < 35 m`, frame 2 independently of frame 1, in random order;
* coordinates are each frame's own camera's: x right, y up, z forward (depth), metres, so
  ``points1 + flow`` and ``points2`` are both in frame 2's camera and the camera motion is part of the
  flow (the static background moves);
* ``flow`` is where the surface point of each frame-1 pixel is at frame 2 minus where it was (exact,
  from the object's and the camera's motion, not from matching);
* ``valid_mask1`` is True when that point is inside frame 2's image and not occluded there: a ray from
  camera 2 through the point's exact projection must not hit anything in front of it (a relative
  depth tolerance of 1e-6; FlowNet3D compares bilinearly interpolated depth with a 0.5 m slack);
* colours are in [0, 1]: the texture's albedo times Lambertian shading (ambient 0.35) under a light
  fixed in the world, so a surface's colour changes a little when it turns, as in rendered data.

Arrays are stored as float32 (points, colours, flow) and bool (mask) in an ``.npz`` written with
fixed zip timestamps, so the same seed gives byte-identical files and `fast.data`'s normals cache
(keyed by file content) survives regeneration. Pair `i` of a split depends only on (seed, split, i):
generating more pairs never changes the first ones. Cost on one core (CPU time): about 0.05 s a pair
at 1024 points a frame, 0.12 s at 8192 (so 64 FlowNet3D-sized pairs in about 8 s).
"""
from __future__ import annotations

import hashlib
import json
import os
import secrets
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from .._checks import as_int, as_positive
from .._cli import USER_ERRORS, ArgumentParser
from .._files import output_folder, remove_stale_temporaries, write_npz
from .rays import Triangles, cross_rows, intersect

WIDTH, HEIGHT = 960, 540        # FlyingThings3D's image size
FOCAL = 1050.0                  # its focal length in pixels
CX, CY = 479.5, 269.5           # principal point: the image centre, pixel centres at integers
MAX_DEPTH = 35.0                # FlowNet3D's depth cut (metres, strict <)
FORMAT_VERSION = 2              # bump when the generator's output changes (builtin_dataset's cache key)
SHAPES = ("box", "icosphere", "cylinder", "capsule", "cone", "torus")


# ----------------------------------------------------------------------------------------------
# Scene description


@dataclass
class Mesh:
    """A triangle mesh in its own (local) frame, with its pose at both frames and its texture."""

    vertices: np.ndarray      # (V, 3) local coordinates, centred on the bounding-box centre
    faces: np.ndarray         # (F, 3) int
    poses: tuple              # ((R1, t1), (R2, t2)): local -> world at frame 1 and 2
    colours: np.ndarray       # (2, 3) the checker's two albedos
    cell: float               # checker cell size in metres (local frame)

    def __post_init__(self):
        # Faces grouped by the octant of their centroid, each group with its own bounding sphere: a
        # two-level bounding-volume hierarchy, so a ray is tested only against faces it may hit.
        tri = self.vertices[self.faces]                            # (F, 3, 3)
        octant = ((tri.mean(axis=1) > 0) * np.array([1, 2, 4])).sum(axis=1)
        self.groups = []
        for g in np.unique(octant):
            faces = np.nonzero(octant == g)[0]
            pts = tri[faces].reshape(-1, 3)
            centre = pts.mean(axis=0)
            self.groups.append({
                "faces": faces, "centre": centre, "radius": float(np.linalg.norm(pts - centre, axis=1).max()),
                "triangles": Triangles.from_corners(tri[faces]),
            })
        n = cross_rows(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # (F, 3)
        self.normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        self.radius = float(np.linalg.norm(self.vertices, axis=1).max())   # about the local origin


@dataclass
class Plane:
    """A static background plane ``normal . x = offset`` (world frame) with a checker texture."""

    normal: np.ndarray
    offset: float
    colours: np.ndarray
    cell: float


@dataclass
class Scene:
    meshes: list
    planes: list
    camera2: tuple            # (R, t): frame-2 camera -> world (world = frame-1 camera)
    light: np.ndarray         # (3,) unit direction towards the light, world frame


def _primitive(kind: str, size: float, rng: np.random.Generator) -> trimesh.Trimesh:
    """A trimesh primitive of about `size` metres across, with random proportions."""
    r = size / 2
    if kind == "box":
        mesh = trimesh.creation.box(extents=size * rng.uniform(0.35, 1.0, 3))
    elif kind == "icosphere":
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=r)
    elif kind == "cylinder":
        mesh = trimesh.creation.cylinder(radius=r * rng.uniform(0.3, 0.8), height=size * rng.uniform(0.4, 1.0), sections=24)
    elif kind == "capsule":
        rad = r * rng.uniform(0.3, 0.6)
        mesh = trimesh.creation.capsule(height=max(size - 2 * rad, 0.1), radius=rad, count=[12, 12])
    elif kind == "cone":
        mesh = trimesh.creation.cone(radius=r * rng.uniform(0.4, 0.9), height=size * rng.uniform(0.6, 1.0), sections=24)
    elif kind == "torus":
        minor = r * rng.uniform(0.15, 0.35)
        mesh = trimesh.creation.torus(major_radius=r - minor, minor_radius=minor, major_sections=24, minor_sections=12)
    else:
        raise ValueError(f"kind must be one of {SHAPES}, got {kind!r}")
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    return mesh


def _small_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return Rotation.from_rotvec(axis * np.radians(rng.uniform(0, max_deg))).as_matrix()


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


MOTIONS = ("objects", "ego", "mixed")


def random_scene(rng: np.random.Generator, crop: float = 1.0, motion: str = "objects") -> Scene:
    """Draw one scene with its motion between the two frames (module docstring: the ranges).

    Objects are placed in front of the camera's view: the whole image, or with `crop` < 1 the
    central window (`crop_window`), so a narrower view is composed like the full one.
    `motion="objects"` (the default): every object moves, and the camera a little (up to 2 degrees
    and 0.3 m in any direction). `motion="ego"`, a driving camera's frame pair as in KITTI: the
    camera moves forward 0.1-1.5 m (with up to 0.1 m sideways and vertical, up to 3 degrees of yaw
    and 0.5 of pitch and roll) and each object moves with probability 1/2, so most of a scene is
    static and its flow is the camera's. `motion="mixed"`: one of the two, drawn with equal odds.
    """
    if motion not in MOTIONS:
        raise ValueError(f"motion must be one of {MOTIONS}, got {motion!r}")
    if motion == "mixed":
        motion = "ego" if rng.uniform() < 0.5 else "objects"
    u0, v0, width, height = crop_window(crop)
    meshes = []
    for _ in range(int(rng.integers(4, 10))):
        kind = SHAPES[int(rng.integers(len(SHAPES)))]
        size = float(rng.uniform(0.4, 3.0))
        mesh = _primitive(kind, size, rng)
        radius = float(np.linalg.norm(mesh.vertices, axis=1).max())
        z = rng.uniform(2.0 + radius, 14.0)                              # centre depth
        u, v = u0 + rng.uniform(-0.1 * width, 1.1 * width), v0 + rng.uniform(-0.1 * height, 1.1 * height)
        t1 = np.array([(u - CX) * z / FOCAL, -(v - CY) * z / FOCAL, z])  # y up
        r1 = Rotation.random(random_state=rng).as_matrix()
        r2 = _small_rotation(rng, 12.0) @ r1                             # rotation about the centre
        t2 = t1 + _unit(rng) * rng.uniform(0.05, 0.6)
        if motion == "ego" and rng.uniform() < 0.5:                      # a static object
            r2, t2 = r1, t1
        meshes.append(Mesh(
            vertices=np.asarray(mesh.vertices, dtype=np.float64), faces=np.asarray(mesh.faces),
            poses=((r1, t1), (r2, t2)), colours=rng.uniform(0.05, 1.0, (2, 3)),
            cell=float(rng.uniform(0.08, 0.5)),
        ))
    floor = Plane(np.array([0.0, 1.0, 0.0]), -float(rng.uniform(1.0, 3.0)), rng.uniform(0.05, 1.0, (2, 3)),
                   float(rng.uniform(0.5, 2.0)))
    yaw = np.radians(rng.uniform(-25, 25))
    wall_n = np.array([np.sin(yaw), 0.0, -np.cos(yaw)])                   # faces the camera
    wall = Plane(wall_n, -float(rng.uniform(16.0, 30.0)), rng.uniform(0.05, 1.0, (2, 3)),
                  float(rng.uniform(0.5, 2.0)))
    if motion == "ego":
        ypr = np.radians([rng.uniform(-3, 3), rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5)])
        camera2 = (Rotation.from_euler("yxz", ypr).as_matrix(),
                   np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.1, 1.5)]))
    else:
        camera2 = (_small_rotation(rng, 2.0), _unit(rng) * rng.uniform(0.0, 0.3))
    light = _unit(rng) * np.array([1.0, 1.0, -1.0]) - np.array([0.0, 0.0, 0.5])  # from the camera side
    return Scene(meshes, [floor, wall], camera2, light / np.linalg.norm(light))


# ----------------------------------------------------------------------------------------------
# Ray casting


def _camera(scene: Scene, frame: int) -> tuple[np.ndarray, np.ndarray]:
    return (np.eye(3), np.zeros(3)) if frame == 1 else scene.camera2


def _sphere_candidates(o: np.ndarray, d: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """Indices of the rays ``o + t d`` (t > 0) that meet the sphere (a conservative cull)."""
    oc = o - centre
    b = d @ oc                                                       # (M,)
    a = np.einsum("ij,ij->i", d, d)
    disc = b * b - a * (oc @ oc - radius * radius)
    return np.nonzero((disc >= 0) & (np.sqrt(np.maximum(disc, 0)) > b))[0]


def cast(scene: Scene, frame: int, dirs_cam: np.ndarray) -> dict:
    """First hit of rays from the camera of `frame` (1 or 2) along `dirs_cam` (M, 3), camera coordinates.

    Each direction is scaled so that its z is 1: the hit parameter `t` is then the depth. Returns
    ``t`` (M,) (inf: no hit), ``surface`` (M,) (mesh index, or -1 - plane index), ``face`` (M,) and the
    hit's texture coordinates ``local`` (M, 3) and world normal ``normal`` (M, 3).
    """
    rot, origin = _camera(scene, frame)
    d_w = dirs_cam @ rot.T                                           # (M, 3) world directions
    m = d_w.shape[0]
    best = np.full(m, np.inf)
    surface = np.zeros(m, dtype=np.int64)
    face = np.full(m, -1, dtype=np.int64)
    for j, plane in enumerate(scene.planes):
        denom = d_w @ plane.normal                                   # (M,)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (plane.offset - origin @ plane.normal) / denom
        hit = (t > 1e-9) & (t < best) & np.isfinite(t)
        best[hit], surface[hit] = t[hit], -1 - j
    for j, mesh in enumerate(scene.meshes):
        r, tr = mesh.poses[frame - 1]
        o = (origin - tr) @ r                                        # (3,) camera centre, local frame
        d = d_w @ r                                                  # (M, 3) local directions
        near = _sphere_candidates(o, d, np.zeros(3), mesh.radius)      # rays that may hit the mesh
        if near.size == 0:
            continue
        for g in mesh.groups:
            cand = near[_sphere_candidates(o, d[near], g["centre"], g["radius"])]
            # Back-face culling: the camera is outside every (closed, outward-wound) primitive, so a
            # first hit is always on a face whose front the camera sees.
            front = g["triangles"].facing(o)
            if cand.size == 0 or front.size == 0:
                continue
            t_all, _, _ = intersect(o, d[cand], g["triangles"].subset(front))  # (C, F)
            f = np.argmin(t_all, axis=1)                             # each ray's nearest face
            t = t_all[np.arange(cand.size), f]
            closer = t < best[cand]
            rows = cand[closer]
            best[rows], surface[rows], face[rows] = t[closer], j, g["faces"][front[f[closer]]]
    # Texture coordinates and normals of the hits.
    local = origin + best[:, None] * d_w                             # world, for the planes
    normal = np.zeros((m, 3))
    for j, plane in enumerate(scene.planes):
        normal[surface == -1 - j] = plane.normal
    for j, mesh in enumerate(scene.meshes):
        rows = np.nonzero(surface == j)[0]
        if rows.size:
            r, tr = mesh.poses[frame - 1]
            local[rows] = (local[rows] - tr) @ r
            normal[rows] = mesh.normals[face[rows]] @ r.T
    return {"t": best, "surface": surface, "face": face, "local": local, "normal": normal}


def _albedo_and_shade(scene: Scene, hits: dict) -> np.ndarray:
    """Checker-texture colour times Lambertian shading, in [0, 1], (M, 3)."""
    colour = np.zeros((hits["t"].shape[0], 3))
    surfaces = [(-1 - j, p.colours, p.cell) for j, p in enumerate(scene.planes)]
    surfaces += [(j, s.colours, s.cell) for j, s in enumerate(scene.meshes)]
    for sid, colours, cell in surfaces:
        rows = hits["surface"] == sid
        parity = np.floor(hits["local"][rows] / cell).astype(np.int64).sum(axis=1) & 1
        colour[rows] = colours[parity]
    shade = 0.35 + 0.65 * np.abs(hits["normal"] @ scene.light)
    return np.clip(colour * shade[:, None], 0.0, 1.0)


def _pixel_rays(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Ray directions (z = 1) through pixel centres (u right, v down), camera coordinates with y up."""
    return np.stack([(u - CX) / FOCAL, -(v - CY) / FOCAL, np.ones_like(u, dtype=np.float64)], axis=1)


def crop_window(crop: float) -> tuple[int, int, int, int]:
    """The centred pixel window `(u0, v0, width, height)` that keeps the fraction `crop` of each image side.

    `crop = 1` is FlyingThings3D's whole 960 x 540 image. A smaller `crop` keeps the same camera
    (focal length, principal point) but only the central window: a narrower field of view (the
    scene is composed for it, `random_scene`), so the same number of points samples a smaller part
    of it, `1 / crop^2` times more densely.
    """
    crop = as_positive(crop, "crop")
    if crop > 1:
        raise ValueError(f"crop must be a number in (0, 1], got {crop!r}")
    w, h = max(1, round(WIDTH * crop)), max(1, round(HEIGHT * crop))
    return (WIDTH - w) // 2, (HEIGHT - h) // 2, w, h


def _render(scene: Scene, frame: int, n: int, rng: np.random.Generator,
            crop: float = 1.0) -> tuple[dict, np.ndarray]:
    """`n` of the visible pixels of the crop window with depth < MAX_DEPTH, uniformly without replacement, in random order."""
    u0, v0, width, height = crop_window(crop)
    total = width * height
    # A uniform random subset a quarter larger than needed (Floyd's algorithm, cheap), and only if too
    # few of its pixels are closer than MAX_DEPTH, every pixel in random order: either way the first
    # `n` valid pixels are a uniform sample of the valid ones.
    first = min(total, n + n // 4 + 64)
    chunks, found = [], 0
    for pix in (rng.choice(total, first, replace=False), None):
        if pix is None:
            if first == total:
                break
            chunks, pix = [], rng.permutation(total)
        dirs = _pixel_rays((u0 + pix % width).astype(np.float64), (v0 + pix // width).astype(np.float64))
        hits = cast(scene, frame, dirs)
        keep = hits["t"] < MAX_DEPTH
        hits = {k: a[keep] for k, a in hits.items()}
        hits["points"] = hits["t"][:, None] * dirs[keep]             # camera coordinates
        chunks.append(hits)
        found = int(keep.sum())
        if found >= n:
            break
    if found < n:
        raise ValueError(f"npoints: only {found} pixels of the scene are closer than {MAX_DEPTH} m, fewer than {n}")
    hits = {k: np.concatenate([c[k] for c in chunks])[:n] for k in chunks[0]}
    return hits, _albedo_and_shade(scene, hits)


def make_pair(rng: np.random.Generator, npoints: int = 8192, scene: Scene | None = None, crop: float = 1.0,
              motion: str = "objects") -> dict:
    """One frame pair in FlyingThings3D's processed format (float64 arrays, see the module docstring).

    `scene` defaults to ``random_scene(rng)``; `rng` then also draws the pixels of both frames.
    `crop` < 1 keeps only the central window of both images (`crop_window`), with the objects
    placed in that window's view: "inside frame 2's image" in the validity mask then means inside
    that window.
    """
    u0, v0, width, height = crop_window(crop)
    npoints = as_int(npoints, "npoints", low=1, high=width * height)
    scene = random_scene(rng, crop, motion) if scene is None else scene
    hits1, color1 = _render(scene, 1, npoints, rng, crop)
    hits2, color2 = _render(scene, 2, npoints, rng, crop)
    # Where each frame-1 surface point is at frame 2, in camera 2's coordinates.
    world2 = hits1["local"].copy()                                   # planes: world = local, static
    for j, mesh in enumerate(scene.meshes):
        rows = hits1["surface"] == j
        r2, t2 = mesh.poses[1]
        world2[rows] = hits1["local"][rows] @ r2.T + t2
    rc, tc = scene.camera2
    moved = (world2 - tc) @ rc                                       # (N, 3) camera-2 coordinates
    flow = moved - hits1["points"]
    # Visible in frame 2: in front of camera 2, inside its image, nothing closer along the ray.
    z = moved[:, 2]
    valid = z > 1e-6
    zs = np.where(valid, z, 1.0)
    u, v = CX + FOCAL * moved[:, 0] / zs, CY - FOCAL * moved[:, 1] / zs
    valid &= (u >= u0 - 0.5) & (u < u0 + width - 0.5) & (v >= v0 - 0.5) & (v < v0 + height - 0.5)
    rows = np.nonzero(valid)[0]
    hit = cast(scene, 2, moved[rows] / zs[rows, None])["t"]
    valid[rows] = hit >= z[rows] * (1 - 1e-6) - 1e-9
    return {"points1": hits1["points"], "points2": hits2["points"], "color1": color1, "color2": color2,
            "flow": flow, "valid_mask1": valid}


# ----------------------------------------------------------------------------------------------
# Files


def _pair_rng(seed: int, split: str, index: int) -> np.random.Generator:
    return np.random.default_rng((seed, {"train": 0, "test": 1}[split], index))


def generate(out_dir, n_train: int, n_test: int, seed: int = 0, npoints: int = 8192, progress: bool = False,
             crop: float = 1.0, overwrite: bool = False, motion: str = "objects") -> Path:
    """Write `n_train` pairs to ``out_dir/train/`` and `n_test` to ``out_dir/test/`` (``000000.npz`` ...).

    Deterministic: pair `i` of a split is drawn from ``default_rng((seed, split, i))``; the files
    are byte-identical for the same arguments. Points, colours and flow are stored as float32.
    `crop` < 1 renders only the central window of the image (`crop_window`). `out_dir` is written
    whole (`fast._files.output_folder`): it must be absent or empty unless `overwrite`, which replaces
    it once the new pairs are complete, so pairs of an earlier call never stay beside the new ones.
    Returns `out_dir` as a Path.
    """
    n_train = as_int(n_train, "n_train", low=0)
    n_test = as_int(n_test, "n_test", low=0)
    seed = as_int(seed, "seed", low=0)
    _, _, width, height = crop_window(crop)
    npoints = as_int(npoints, "npoints", low=1, high=width * height)
    out = Path(out_dir)
    bar = None
    with output_folder(out, overwrite, "out") as tmp:
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=n_train + n_test, desc="synthetic pairs", unit="pair")
        try:
            for split, count in (("train", n_train), ("test", n_test)):
                (tmp / split).mkdir()
                for i in range(count):
                    pair = make_pair(_pair_rng(seed, split, i), npoints, crop=crop, motion=motion)
                    arrays = {k: (a if a.dtype == bool else a.astype(np.float32)) for k, a in pair.items()}
                    write_npz(tmp / split / f"{i:06d}.npz", arrays)
                    if bar is not None:
                        bar.update()
        finally:
            if bar is not None:
                bar.close()
    return out


def builtin_dataset(cache_dir=None, n_train: int = 256, n_test: int = 64, seed: int = 0, npoints: int = 8192,
                    progress: bool = True, crop: float = 1.0, motion: str = "objects") -> Path:
    """The default data set of ``python -m fast.train``: generated once, then reused.

    It lives in ``<cache_dir>/synthetic-<hash>`` (cache_dir defaults to ``~/.cache/flownet3dpp``,
    ``$XDG_CACHE_HOME`` respected), the hash taken over the arguments and the generator's format
    version, so other sizes or seeds get their own folder. Generation writes to a temporary folder
    renamed into place when complete, so an interrupted run never leaves a partial data set behind
    (the temporary folder of a killed process is deleted by the next call).
    `crop` < 1: the central window of the image only (`crop_window`; part of the hash).
    Returns the folder (holding ``train/``, ``test/`` and ``params.json``).
    """
    from .datasets import default_cache_dir

    _, _, width, height = crop_window(crop)
    params = {"version": FORMAT_VERSION, "n_train": as_int(n_train, "n_train", low=0),
              "n_test": as_int(n_test, "n_test", low=0), "seed": as_int(seed, "seed", low=0),
              "npoints": as_int(npoints, "npoints", low=1, high=width * height)}
    if crop != 1.0:  # the whole image keeps its earlier hash (and cached folders)
        params["crop"] = float(crop)
    if motion != "objects":  # likewise the default motion
        if motion not in MOTIONS:
            raise ValueError(f"motion must be one of {MOTIONS}, got {motion!r}")
        params["motion"] = motion
    key = hashlib.sha1(json.dumps(params, sort_keys=True).encode()).hexdigest()[:12]
    base = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    final = base / f"synthetic-{key}"
    if (final / "params.json").exists():
        return final
    base.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(base)  # what a killed generation left
    tmp = base / f".synthetic-{key}.tmp-{os.getpid()}-{secrets.token_hex(4)}"
    tmp.mkdir()
    try:
        generate(tmp, params["n_train"], params["n_test"], params["seed"], params["npoints"], progress=progress,
                 crop=crop, motion=motion)
        (tmp / "params.json").write_text(json.dumps(params, indent=2, sort_keys=True) + "\n")
        try:
            os.replace(tmp, final)
        except OSError:  # another process finished first: keep its copy
            if not (final / "params.json").exists():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return final


def main(argv=None) -> int:
    parser = ArgumentParser(
        prog="python -m fast.data.synthetic",
        description="Write the procedural scene-flow data set (FlowNet3D's FlyingThings3D .npz format).")
    parser.add_argument("out", type=Path, help="output folder (gets train/ and test/): absent or empty, or --overwrite")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace a non-empty OUT (once the new data set is complete)")
    parser.add_argument("--train", type=int, default=256, help="training pairs (default 256)")
    parser.add_argument("--test", type=int, default=64, help="test pairs (default 64)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--npoints", type=int, default=8192, help="points per frame (default 8192, as FlowNet3D)")
    parser.add_argument("--crop", type=float, default=1.0,
                        help="keep this fraction of each image side, centred: a narrower field of view, "
                             "denser points (default 1: FlyingThings3D's whole image)")
    parser.add_argument("--motion", choices=MOTIONS, default="objects",
                        help="objects: every object moves, the camera a little (default); ego: a driving camera "
                             "moving forward 0.1-1.5 m, half the objects static (KITTI's kind of flow); mixed: "
                             "either, with equal odds")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    try:
        generate(args.out, args.train, args.test, args.seed, args.npoints, progress=not args.no_progress, crop=args.crop,
                 overwrite=args.overwrite, motion=args.motion)
    except USER_ERRORS as exc:
        parser.error(str(exc))
    n = args.train + args.test
    elapsed = time.perf_counter() - start
    print(f"wrote {n} pairs to {args.out} in {elapsed:.1f} s ({elapsed / max(n, 1):.3f} s per pair)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
