r"""Procedural deforming sequences with ground truth, for the dynamic-reconstruction benchmark.

``python -m fast.data.sequences OUT --shape arm --motion bend --frames 8 --seed 0`` writes a depth-frame
folder (the format `fast.data.frames` reads; README, "Depth-frame folders"):

    OUT/depth/000000.png   16-bit depth in millimetres (0 = no measurement)
    OUT/mask/000000.png    8-bit object mask (255 = object, 0 = background wall)
    OUT/flow/000000.npz    ``flow`` (H, W, 3) float32: ground-truth scene flow live -> canonical
    OUT/calib.txt          intrinsics in InfiniTAM's format (the KillingFusion Snoopy camera)
    OUT/gt_mesh.ply        the canonical (frame 0) surface, world coordinates in metres
    OUT/sequence.json      the generator's parameters

**Scene.** One watertight object, about 0.3 m long, 0.75-0.85 m in front of a static camera (the
Snoopy set-up: 640 x 480 pixels, fx = fy = 517, cx = 320, cy = 240), in front of a fronto-parallel
wall at 1.3 m that the mask excludes. Three shapes (trimesh primitives subdivided to 6 mm edges):
``arm`` (a capsule along x), ``bar`` (a box along y) and ``sheet`` (a thin plate), and three motions:

* ``bend``: the object bends in its x-y plane about its centre, curvature
  :math:`\kappa(t) = \theta(t) / L`, a point :math:`(x, y, z)` going to
  :math:`(\sin(\kappa x)(1/\kappa - y),\ 1/\kappa - \cos(\kappa x)(1/\kappa - y),\ z)`;
* ``twist``: a rotation about the object's y axis by :math:`\alpha(t)\, y / L`;
* ``wave``: a travelling wave through z, :math:`z + A(t) \sin(2\pi x / \lambda - \omega t)\, (x - x_0) / L`,
  growing from the left edge :math:`x_0` (a flag held at one side).

Each amplitude follows :math:`\sin(\pi t / (T - 1) \cdot \text{cycles})` scaled by an amplitude drawn
from the seed, so frame 0 is the rest shape; on top, the whole object turns about the vertical axis
and drifts (a rigid motion drawn from the seed, a few millimetres and tenths of a degree per frame),
which the pipeline's ICP must absorb. Everything is deterministic from ``seed``.

**Rendering** is exact ray casting: the ray through each pixel centre, :math:`K^{-1}(u, v, 1)^\top`
(OpenCV convention: x right, y down, z forward, so the ray parameter is the depth), is intersected
with the triangles whose projected bounding box contains that pixel (a screen-space binning that
only prunes candidates; the hit is Moller-Trumbore's, `fast.data.rays`) and the nearest hit wins. A
pixel's hit gives the triangle and barycentric coordinates of the surface point it sees, so its
canonical position is the same barycentric combination of the frame-0 vertices: the ground-truth
flow is exact, not matched.
The flow is stored relative to the back-projection of the *stored* (millimetre-rounded, optionally
noisy) depth, so that ``depth_to_points(depth) + flow`` is exactly the canonical surface point.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from .._checks import as_int, as_positive
from .._cli import USER_ERRORS, ArgumentParser, fail
from .._files import output_folder, write_atomic, write_npz
from .io import write_depth, write_mask  # the format's writers, beside its readers
from .rays import Triangles, intersect

WIDTH, HEIGHT = 640, 480
FX = FY = 517.0                 # the KillingFusion Snoopy camera (its release's snoopy_calib.txt)
CX, CY = 320.0, 240.0
WALL_DEPTH = 1.3                # metres; the static background the mask removes
EDGE = 0.006                    # mesh edge length (m) after subdivision: smooth under deformation
SHAPES = ("arm", "bar", "sheet")
MOTIONS = ("bend", "twist", "wave")


def intrinsics() -> np.ndarray:
    """The 3x3 pinhole matrix of the generated sequences (Snoopy's)."""
    return np.array([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------------------------
# Shapes and motions (object coordinates, metres, centred at the origin)


def rest_shape(shape: str) -> trimesh.Trimesh:
    """The undeformed mesh of `shape`, watertight, subdivided to edges of at most `EDGE`."""
    if shape == "arm":
        mesh = trimesh.creation.capsule(height=0.22, radius=0.045, count=[24, 24])
        mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))  # along x
    elif shape == "bar":
        mesh = trimesh.creation.box(extents=[0.09, 0.30, 0.06])
    elif shape == "sheet":
        mesh = trimesh.creation.box(extents=[0.30, 0.20, 0.025])
    else:
        raise ValueError(f"shape must be one of {SHAPES}, got {shape!r}")
    v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=EDGE, max_iter=20)
    return trimesh.Trimesh(v, f, process=True)


def deform(vertices: np.ndarray, motion: str, amount: float, phase: float) -> np.ndarray:
    """Vertices `(V, 3)` under `motion` with signed strength `amount` (radians, or metres for `wave`).

    `phase` (radians) moves the travelling wave; the other motions ignore it. `amount = 0` is the rest shape.
    """
    x, y, z = vertices[:, 0], vertices[:, 1], vertices[:, 2]
    if motion == "bend":
        length = np.ptp(x)
        kappa = amount / length
        if abs(kappa) < 1e-9:
            return vertices.copy()
        r = 1.0 / kappa
        return np.stack([np.sin(kappa * x) * (r - y), r - np.cos(kappa * x) * (r - y), z], axis=1)
    if motion == "twist":
        length = np.ptp(y)
        a = amount * y / length
        c, s = np.cos(a), np.sin(a)
        return np.stack([c * x + s * z, y, -s * x + c * z], axis=1)
    if motion == "wave":
        length = np.ptp(x)
        x0 = x.min()
        wavelength = 0.8 * length
        dz = amount * np.sin(2 * np.pi * (x - x0) / wavelength - phase) * (x - x0) / length
        return np.stack([x, y, z + dz], axis=1)
    raise ValueError(f"motion must be one of {MOTIONS}, got {motion!r}")


@dataclass
class SequenceSpec:
    """Everything a sequence depends on; `from_seed` draws the free parameters."""
    shape: str
    motion: str
    frames: int
    seed: int
    amplitude: float            # peak bend/twist angle (rad) or wave height (m)
    cycles: float               # half-periods of the deformation over the sequence
    depth: float                # object centre depth at frame 0 (m)
    yaw0: float                 # initial turn about the vertical axis (rad)
    yaw_rate: float             # rigid turn per frame (rad)
    drift: tuple                # rigid translation per frame (m, camera axes)
    noise_std: float            # Gaussian depth noise (m) before millimetre rounding

    @classmethod
    def from_seed(cls, shape: str, motion: str, frames: int, seed: int, noise_std: float = 0.0) -> SequenceSpec:
        if shape not in SHAPES:
            raise ValueError(f"shape must be one of {SHAPES}, got {shape!r}")
        if motion not in MOTIONS:
            raise ValueError(f"motion must be one of {MOTIONS}, got {motion!r}")
        frames = as_int(frames, "frames", low=2, high=1_000_000)
        seed = as_int(seed, "seed", low=0)
        noise_std = as_positive(noise_std, "noise_std", allow_zero=True)
        rng = np.random.default_rng([seed, SHAPES.index(shape), MOTIONS.index(motion)])
        amplitude = {"bend": rng.uniform(0.6, 0.9), "twist": rng.uniform(0.7, 1.1),
                     "wave": rng.uniform(0.02, 0.035)}[motion] * rng.choice([-1.0, 1.0])
        return cls(shape=shape, motion=motion, frames=frames, seed=seed, amplitude=float(amplitude),
                   cycles=float(rng.uniform(0.8, 1.0)), depth=float(rng.uniform(0.75, 0.85)),
                   yaw0=float(rng.uniform(-0.3, 0.3)), yaw_rate=float(rng.uniform(-0.01, 0.01)),
                   drift=tuple(float(d) for d in rng.uniform(-0.002, 0.002, 3)), noise_std=noise_std)

    def pose(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """Object-to-camera rotation (3, 3) and translation (3,) at frame `t`."""
        rot = Rotation.from_euler("y", self.yaw0 + self.yaw_rate * t).as_matrix()
        return rot, np.array([0.0, 0.0, self.depth]) + t * np.asarray(self.drift)

    def strength(self, t: int) -> float:
        return self.amplitude * float(np.sin(np.pi * self.cycles * t / max(self.frames - 1, 1)))

    def vertices(self, rest: np.ndarray, t: int) -> np.ndarray:
        """World (= camera) coordinates of the mesh vertices at frame `t`."""
        rot, trans = self.pose(t)
        return deform(rest, self.motion, self.strength(t), phase=0.6 * t) @ rot.T + trans


# ----------------------------------------------------------------------------------------------
# Ray casting


def cast_mesh(vertices: np.ndarray, faces: np.ndarray, K: np.ndarray, height: int, width: int) -> dict:
    """Nearest ray/triangle hit through every pixel centre, camera at the origin looking down +z.

    Returns ``depth`` (H, W) (inf: no hit), ``face`` (H, W) int64 (-1: no hit) and ``bary`` (H, W, 2),
    the barycentric coordinates (b1, b2) of the hit on its face (point = (1-b1-b2) v0 + b1 v1 + b2 v2).
    """
    tri = vertices[faces]                                             # (F, 3, 3)
    z = tri[..., 2]
    front = np.all(z > 1e-6, axis=1)                                  # triangles fully before the camera
    tri, fidx = tri[front], np.nonzero(front)[0]
    uv = tri[..., :2] / tri[..., 2:3] * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]  # (F, 3, 2) pixel coords
    lo = np.clip(np.ceil(uv.min(axis=1) - 1e-9), 0, [width, height]).astype(np.int64)      # (F, 2)
    hi = np.clip(np.floor(uv.max(axis=1) + 1e-9), -1, [width - 1, height - 1]).astype(np.int64)
    nu, nv = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0), np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
    count = nu * nv                                                   # candidate pixels per triangle
    pair_face = np.repeat(np.arange(len(tri)), count)                 # (P,)
    start = np.cumsum(count) - count
    local = np.arange(count.sum()) - np.repeat(start, count)          # index inside the triangle's box
    pu = lo[pair_face, 0] + local % np.repeat(nu, count)
    pv = lo[pair_face, 1] + local // np.repeat(nu, count)
    d = np.stack([(pu - K[0, 2]) / K[0, 0], (pv - K[1, 2]) / K[1, 1], np.ones(len(pu))], axis=1)  # (P, 3), z = 1
    t, b1, b2 = intersect(np.zeros(3), d, Triangles.from_corners(tri), pair_face, det_eps=1e-15, t_min=1e-6)
    ok = np.isfinite(t)
    pix = (pv * width + pu)[ok]
    t, b1, b2, face = t[ok], b1[ok], b2[ok], fidx[pair_face[ok]]
    order = np.lexsort((t, pix))                                      # by pixel, nearest first
    pix, t, b1, b2, face = pix[order], t[order], b1[order], b2[order], face[order]
    first = np.ones(len(pix), dtype=bool)
    first[1:] = pix[1:] != pix[:-1]
    depth = np.full(height * width, np.inf)
    face_map = np.full(height * width, -1, dtype=np.int64)
    bary = np.zeros((height * width, 2))
    depth[pix[first]], face_map[pix[first]] = t[first], face[first]
    bary[pix[first]] = np.stack([b1[first], b2[first]], axis=1)
    return {"depth": depth.reshape(height, width), "face": face_map.reshape(height, width),
            "bary": bary.reshape(height, width, 2)}


def render_frame(spec: SequenceSpec, rest: trimesh.Trimesh, t: int, rng: np.random.Generator) -> dict:
    """Depth (metres, rounded to millimetres), mask and live -> canonical flow of frame `t`."""
    K = intrinsics()
    live = spec.vertices(rest.vertices, t)
    canonical = spec.vertices(rest.vertices, 0)
    hit = cast_mesh(live, rest.faces, K, HEIGHT, WIDTH)
    mask = hit["face"] >= 0
    depth = np.where(mask, hit["depth"], WALL_DEPTH)
    if spec.noise_std > 0:
        depth = depth + rng.normal(0.0, spec.noise_std, depth.shape)
    depth = np.round(depth * 1000.0) / 1000.0                         # what a 16-bit PNG in mm holds
    f, b = hit["face"][mask], hit["bary"][mask]
    tri = canonical[rest.faces[f]]                                    # (M, 3, 3)
    target = (1 - b[:, :1] - b[:, 1:]) * tri[:, 0] + b[:, :1] * tri[:, 1] + b[:, 1:] * tri[:, 2]
    rows, cols = np.nonzero(mask)
    z = depth[rows, cols]
    seen = np.stack([(cols - CX) / FX * z, (rows - CY) / FY * z, z], axis=1)  # back-projected stored depth
    flow = np.zeros((HEIGHT, WIDTH, 3), dtype=np.float32)
    flow[rows, cols] = (target - seen).astype(np.float32)
    return {"depth": depth, "mask": mask, "flow": flow}


# ----------------------------------------------------------------------------------------------
# Files


def write_calib(path: Path, K: np.ndarray, width: int, height: int) -> None:
    """InfiniTAM's calibration format (the RGB block, then the depth block, then the extrinsics)."""
    block = f"{width} {height}\n{K[0, 0]:g} {K[1, 1]:g}\n{K[0, 2]:g} {K[1, 2]:g}\n\n"
    write_atomic(path, block + block + "1 0 0 0\n0 1 0 0\n0 0 1 0\n\n0 0\n")


def generate_sequence(out_dir, shape: str = "arm", motion: str = "bend", frames: int = 8, seed: int = 0,
                      noise_std: float = 0.0, overwrite: bool = False) -> Path:
    """Write one deforming sequence to `out_dir` (module docstring: the layout); returns the folder.

    `out_dir` is written whole (`fast._files.output_folder`): absent or empty, or `overwrite`, which
    replaces it once the new sequence is complete; frames of an earlier call never stay beside it."""

    spec = SequenceSpec.from_seed(shape, motion, frames, seed, noise_std)
    out = Path(out_dir)
    with output_folder(out, overwrite, "out") as tmp:
        for sub in ("depth", "mask", "flow"):
            (tmp / sub).mkdir()
        rest = rest_shape(shape)
        rng = np.random.default_rng([seed, 7])
        for t in range(spec.frames):
            frame = render_frame(spec, rest, t, rng)
            write_depth(tmp / "depth" / f"{t:06d}.png", frame["depth"])
            write_mask(tmp / "mask" / f"{t:06d}.png", frame["mask"])
            write_npz(tmp / "flow" / f"{t:06d}.npz", {"flow": frame["flow"]})
        write_calib(tmp / "calib.txt", intrinsics(), WIDTH, HEIGHT)
        gt = trimesh.Trimesh(spec.vertices(rest.vertices, 0), rest.faces, process=False)
        write_atomic(tmp / "gt_mesh.ply", gt.export(file_type="ply"))
        write_atomic(tmp / "sequence.json", json.dumps(asdict(spec), indent=2) + "\n")
    return out


def main(argv=None) -> int:
    p = ArgumentParser(prog="python -m fast.data.sequences", description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", help="output folder: absent or empty, or --overwrite")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty OUT (once the new sequence is complete)")
    p.add_argument("--shape", choices=SHAPES, default="arm", help="the deforming object (default arm)")
    p.add_argument("--motion", choices=MOTIONS, default="bend", help="how it deforms over the frames (default bend)")
    p.add_argument("--frames", type=int, default=8, help="number of frames (default 8)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the free parameters: the amplitude, the rigid drift, the depth noise (default 0)")
    p.add_argument("--noise", type=float, default=0.0, help="Gaussian depth noise in metres (default 0)")
    a = p.parse_args(argv)
    try:
        out = generate_sequence(a.out, a.shape, a.motion, a.frames, a.seed, a.noise, overwrite=a.overwrite)
    except USER_ERRORS as e:
        return fail(p.prog, e)
    print(f"wrote {a.frames} frames of {a.shape}/{a.motion} (seed {a.seed}) to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
