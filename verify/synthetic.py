"""Synthetic capsid artifacts with known answers, for the self-tests.

Stage one: an icosphere of radius R whose rho is a sum of Gaussian bumps at
known (jittered Fibonacci) points; the expected coordinations come from a
brute-force convex-hull facet search, independent of the scipy code under test.
Stage two: isosurface-like meshes that blend a sphere towards an icosahedron
with 12 known defect directions.

Files are written the way the Rust side is meant to write them: VTK XML
UnstructuredGrid, ASCII, triangle cells (type 5), floats at full precision.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
from dataclasses import dataclass
from itertools import combinations
from pathlib import Path

import numpy as np
import trimesh

import capsid_checks as cc


def write_vtu(path: Path, points: np.ndarray, tris: np.ndarray, point_data: dict[str, np.ndarray]) -> None:
    def floats(a: np.ndarray) -> str:
        return " ".join(repr(float(x)) for x in np.ravel(a))

    n, m = len(points), len(tris)
    arrays = "".join(
        f'<DataArray type="Float64" Name="{k}" NumberOfComponents="1" format="ascii">\n{floats(v)}\n</DataArray>\n'
        for k, v in point_data.items()
    )
    text = (
        '<?xml version="1.0"?>\n'
        '<VTKFile type="UnstructuredGrid" version="0.1" byte_order="LittleEndian">\n'
        f'<UnstructuredGrid>\n<Piece NumberOfPoints="{n}" NumberOfCells="{m}">\n'
        f'<PointData Scalars="{next(iter(point_data), "")}">\n{arrays}</PointData>\n'
        '<Points>\n<DataArray type="Float64" NumberOfComponents="3" format="ascii">\n'
        f"{floats(points)}\n</DataArray>\n</Points>\n"
        "<Cells>\n"
        f'<DataArray type="Int64" Name="connectivity" format="ascii">\n{" ".join(map(str, np.ravel(tris)))}\n</DataArray>\n'
        f'<DataArray type="Int64" Name="offsets" format="ascii">\n{" ".join(str(3 * (i + 1)) for i in range(m))}\n</DataArray>\n'
        f'<DataArray type="UInt8" Name="types" format="ascii">\n{" ".join(["5"] * m)}\n</DataArray>\n'
        "</Cells>\n</Piece>\n</UnstructuredGrid>\n</VTKFile>\n"
    )
    Path(path).write_text(text)


def random_rotation(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def brute_force_hull(points: np.ndarray) -> tuple[np.ndarray, set[tuple[int, int]]]:
    """Degrees and edges of the convex hull by testing every triple for a supporting plane."""
    n = len(points)
    edges: set[tuple[int, int]] = set()
    for i, j, k in combinations(range(n), 3):
        nrm = np.cross(points[j] - points[i], points[k] - points[i])
        s = (points - points[i]) @ nrm
        s[[i, j, k]] = 0
        if np.all(s <= 1e-12) or np.all(s >= -1e-12):
            edges |= {(i, j), (i, k), (j, k)}
    deg = np.zeros(n, dtype=int)
    for i, j in edges:
        deg[i] += 1
        deg[j] += 1
    return deg, edges


def t3_points() -> np.ndarray:
    """12 icosahedron vertices + 20 face centres on the unit sphere: the T=3 lattice (12 fives, 20 sixes)."""
    V, F = cc.icosahedron()
    C = V[F].mean(axis=1)
    return np.vstack([V, C / np.linalg.norm(C, axis=1, keepdims=True)])


def fibonacci_sphere(n: int, jitter: float, seed: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = math.pi * (1 + math.sqrt(5)) * i
    p = np.column_stack([np.sqrt(1 - z**2) * np.cos(phi), np.sqrt(1 - z**2) * np.sin(phi), z])
    p += jitter * np.random.default_rng(seed).normal(size=p.shape)
    return p / np.linalg.norm(p, axis=1, keepdims=True)


@dataclass
class Stage1Fixture:
    points: np.ndarray
    tris: np.ndarray
    rho: np.ndarray
    laplace_rho: np.ndarray
    data: dict

    def copy(self) -> "Stage1Fixture":
        return Stage1Fixture(self.points.copy(), self.tris.copy(), self.rho.copy(), self.laplace_rho.copy(),
                             copy.deepcopy(self.data))

    def write(self, run_dir: Path, fix_sha: bool = True) -> Path:
        """Write mesh.vtu and defects.json; fix_sha=False keeps whatever sha256 the JSON holds."""
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        mesh_path = run_dir / self.data["mesh"]["file"]
        write_vtu(mesh_path, self.points, self.tris, {"rho": self.rho, "laplace_rho": self.laplace_rho})
        if fix_sha:
            self.data["mesh"]["sha256"] = hashlib.sha256(mesh_path.read_bytes()).hexdigest()
        (run_dir / "defects.json").write_text(json.dumps(self.data, indent=1))
        return run_dir


def make_stage1(R: float = 10.0, n_particles: int = 72, subdivisions: int = 5, seed: int = 0) -> Stage1Fixture:
    ico = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    points = ico.vertices / np.linalg.norm(ico.vertices, axis=1, keepdims=True) * R
    tris = np.asarray(ico.faces, dtype=np.int64)

    centres = fibonacci_sphere(n_particles, jitter=0.03, seed=seed) * R
    deg, edges = brute_force_hull(centres)
    a = float(np.mean([np.linalg.norm(centres[i] - centres[j]) for i, j in edges]))
    sigma = 0.22 * a
    d2 = ((points[:, None, :] - centres[None, :, :]) ** 2).sum(-1)
    rho = np.exp(-d2 / (2 * sigma**2)).sum(axis=1)

    # Umbrella Laplacian: only its presence is checked, any smooth stand-in will do.
    e = np.unique(np.sort(cc.half_edges(tris), axis=1), axis=0)
    lap = np.zeros(len(points))
    cnt = np.zeros(len(points))
    for u, v in ((e[:, 0], e[:, 1]), (e[:, 1], e[:, 0])):
        np.add.at(lap, u, rho[v] - rho[u])
        np.add.at(cnt, u, 1)
    edge_len = np.linalg.norm(points[e[:, 0]] - points[e[:, 1]], axis=1)
    lap /= cnt * edge_len.mean() ** 2

    dist = np.linalg.norm(centres[:, None, :] - centres[None, :, :], axis=-1)
    euclid = ((dist < 1.5 * a).sum(axis=1) - 1).astype(int)
    # The maximum sits at the highest vertex near the centre (neighbouring tails shift it off the nearest one).
    near = np.sqrt(((points[None, :, :] - centres[:, None, :]) ** 2).sum(-1)) <= 2 * edge_len.max()
    nearest_vertex = np.argmax(np.where(near, rho[None, :], -np.inf), axis=1)

    particles = [
        {"position": centres[i].tolist(), "coordination": int(deg[i]), "coordination_euclid": int(euclid[i]),
         "defect": bool(deg[i] != 6), "rho": float(rho[nearest_vertex[i]]), "energy_density": -0.1,
         "g": 0.0, "vertex": int(nearest_vertex[i])}
        for i in range(n_particles)
    ]

    def group(mask: np.ndarray) -> dict:
        return {"count": int(mask.sum()), "mean_energy_density": -0.1 if mask.any() else None,
                "mean_g": 0.0 if mask.any() else None}

    counts = lambda arr: {str(k): int(v) for k, v in zip(*np.unique(arr, return_counts=True))}  # noqa: E731
    data = {
        "schema": "capsid-defects",
        "schema_version": 1,
        "scene": {"name": "synthetic", "radius": R},
        "resolved": {"radius": R, "radius_rule": "given", "lattice_spacing": a, "threshold": 0.5,
                     "defect_rule": "delaunay", "seed": seed, "scheme": "stabilized", "tau": 0.1},
        "mesh": {"file": "mesh.vtu", "sha256": "0" * 64, "vertices": len(points), "triangles": len(tris),
                 "frequency": 2**subdivisions, "edge_length_mean": float(edge_len.mean()),
                 "edge_length_max": float(edge_len.max())},
        "run": {"steps": 10, "simulated_time": 1.0, "wall_time_s": 0.1, "final_energy": -1.0, "converged": True,
                "stop_reason": "synthetic", "mass_initial": 1.0, "mass_final": 1.0,
                "energy_history": [[0.0, 0.0], [1.0, -1.0]]},
        "particles": particles,
        "summary": {"n_particles": n_particles, "coordination_counts": counts(deg),
                    "coordination_counts_euclid": counts(euclid), "topological_charge": int((6 - deg).sum()),
                    "n_defects": int((deg != 6).sum()), "pentamers": group(deg == 5), "hexamers": group(deg == 6)},
    }
    return Stage1Fixture(points, tris, rho, lap, data)


# ---------------------------------------------------------------------------
# Stage two
# ---------------------------------------------------------------------------


def ico_radial(units: np.ndarray, rot: np.ndarray, R: float) -> np.ndarray:
    """Radius, along unit directions, of the icosahedron with the area of the sphere of radius R."""
    V, F = cc.icosahedron()
    normals = V[F].mean(axis=1)
    inradius_unit = float(np.linalg.norm(normals[0]))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    edge_unit = np.linalg.norm(V[F[0, 0]] - V[F[0, 1]])
    scale = math.sqrt(4 * math.pi * R**2 / (5 * math.sqrt(3) * edge_unit**2))
    return inradius_unit * scale / (units @ (normals @ rot.T).T).max(axis=1)


def blended_surface(R: float, s: float, rot: np.ndarray, subdivisions: int = 4, dual: bool = False,
                    noise: float = 0.0, seed: int = 0, centre=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Sphere blended a fraction s towards the equal-area icosahedron (or, dual=True, its mirror image)."""
    ico = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    u = ico.vertices / np.linalg.norm(ico.vertices, axis=1, keepdims=True)
    r_ico = ico_radial(u, rot, R)
    target = 2 * R - r_ico if dual else r_ico
    r = (1 - s) * R + s * target
    r *= 1 + noise * np.random.default_rng(seed).uniform(-1, 1, len(r))
    return u * r[:, None] + np.asarray(centre), np.asarray(ico.faces, dtype=np.int64)


def area_volume(points: np.ndarray, tris: np.ndarray) -> tuple[float, float]:
    a, b, c = points[tris[:, 0]], points[tris[:, 1]], points[tris[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum()
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6
    return float(area), float(volume)


def asphericity_reference(points: np.ndarray, tris: np.ndarray) -> float:
    """The stated definition, written out again independently of capsid_checks."""
    tot = 0.0
    acc = np.zeros(3)
    rows = []
    for t in tris:
        a, b, c = points[t]
        w = 0.5 * np.linalg.norm(np.cross(b - a, c - a))
        g = (a + b + c) / 3
        rows.append((w, g))
        tot += w
        acc += w * g
    rc = acc / tot
    rbar = sum(w * np.linalg.norm(g - rc) for w, g in rows) / tot
    return float(sum(w * (np.linalg.norm(g - rc) - rbar) ** 2 for w, g in rows) / tot / rbar**2)


def make_stage2(run_dir: Path, R: float = 10.0, blends=(0.0, 0.3, 0.6), times=(0.0, 1.0, 2.0),
                subdivisions: int = 4, seed: int = 3, h: float = 0.25, area_penalty: bool = False,
                dual: bool = False, noise: float = 0.002, defect_rot: np.ndarray | None = None,
                scene_name: str = "synthetic-ddl", shape_scale: dict | None = None,
                with_defects: bool = True) -> Path:
    """A stage-two run: surfaces at the given times, time series sampled at and between them."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    rot = random_rotation(seed)
    surfaces, samples = [], []
    area0 = None
    for k, (s, t) in enumerate(zip(blends, times)):
        pts, tris = blended_surface(R, s, rot, subdivisions, dual=dual and s > 0, noise=noise if s > 0 else 0.0,
                                    seed=seed + k)
        area, _ = area_volume(pts, tris)
        area0 = area if area0 is None else area0
        if area_penalty:  # the penalty holds the area: rescale to the initial area
            pts = pts * math.sqrt(area0 / area)
        if shape_scale and k in shape_scale:
            pts = pts * shape_scale[k]
        name = f"surface_{k:04d}.vtu"
        n = len(pts)
        write_vtu(run_dir / name, pts, tris, {"kappa_n": np.full(n, 1.0 / R), "rho": np.full(n, 0.5)})
        area, volume = area_volume(pts, tris)
        surfaces.append({"file": name, "time": t})
        samples.append((t, area, volume, asphericity_reference(pts, tris)))

    # Sample also half-way between surfaces, as a solver writing every step would.
    rows = []
    for (t0, *v0), (t1, *v1) in zip(samples, samples[1:]):
        rows += [(t0, *v0), (0.5 * (t0 + t1), *[(x + y) / 2 for x, y in zip(v0, v1)])]
    rows.append(samples[-1])
    ts = {key: [r[i] for r in rows] for i, key in enumerate(["time", "area", "volume", "asphericity"])}
    ts["energy"] = [0.0] * len(rows)

    V, _ = cc.icosahedron()
    summary = {"scene_name": scene_name, "surfaces": surfaces, "asphericity": samples[-1][3],
               "area_penalty": area_penalty, "grid_spacing": h}
    if with_defects:
        summary["defect_directions"] = (V @ (rot if defect_rot is None else defect_rot).T).tolist()
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    (run_dir / "timeseries.json").write_text(json.dumps(ts, indent=1))
    return run_dir


def edit_json(path: Path, fn) -> None:
    data = json.loads(Path(path).read_text())
    fn(data)
    Path(path).write_text(json.dumps(data, indent=1))
