"""Independent re-checks of capsid run artifacts.

Every check recomputes its quantity from the mesh / particle positions with
numpy, scipy, meshio and trimesh and compares it with what the Rust code wrote.
The Rust answer is never taken as truth, only as the thing being tested.

Each check returns a CheckResult (name, measured, bound, ok, detail) so that a
failure explains itself.  ok is None for a check that does not apply to a run.
The same functions back the pytest suite (test_artifacts.py) and report.py.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, Callable

import jsonschema
import meshio
import numpy as np
import trimesh
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull, cKDTree

SCHEMA_PATH = Path(__file__).resolve().parent.parent / "schema" / "defects.schema.json"

# ---------------------------------------------------------------------------
# Tolerances.  Each is a bound a correct run must meet; the README says why.
# ---------------------------------------------------------------------------

# Stage-one mesh vertices are projected onto |x| = R in f64; 1e-9 R leaves
# room only for decimal formatting (needs >= 11 significant digits in the VTU).
SPHERE_REL_TOL = 1e-9
# Particle positions are fitted between vertices and then projected; tighter
# than this would test float formatting, not physics.
PARTICLE_SPHERE_REL_TOL = 1e-6
# Reported mesh.edge_length_max vs the recomputed chord length.  Loose enough
# for chord-vs-arc (relative difference theta^2/24 ~ 1e-4 on usual meshes).
EDGE_LENGTH_REL_TOL = 1e-3
# coordination_euclid counts neighbours closer than this many lattice spacings.
EUCLID_FACTOR = 1.5
# Sum of (6 - coordination) over a triangulated sphere = 6 * Euler characteristic.
TOPOLOGICAL_CHARGE = 12

# Stage two.  The time series is computed by the solver, possibly from the
# phase field rather than from the written isosurface; marching-cubes-type
# isosurfaces carry an O(h^2) area/volume error, (h/R)^2 ~ 1% at ten cells per
# radius, so 2% is the agreement a correct run must reach.
AREA_VOLUME_REL_TOL = 0.02
# With the area penalty on, the area may drift at most this fraction from the
# initial area (a penalty, not a hard constraint, so some drift is expected).
AREA_PENALTY_MAX_DRIFT = 0.05
# Asphericity is recomputed on the very mesh the solver wrote, with the stated
# definition, so only formatting and summation order separate the two values.
ASPHERICITY_REL_TOL = 1e-3
ASPHERICITY_ABS_TOL = 1e-7
# A defect direction must point at one of the 12 radial peaks within this angle.
ICOSAHEDRAL_MAX_ANGLE_DEG = 10.0
# Radial peaks closer than this are one apex (marching-cubes ripples give many
# local maxima per apex); half the icosahedron's 63.43 deg vertex separation.
PEAK_MIN_SEPARATION_DEG = 30.0
# Final shapes on grids h and 2h must agree to within this many coarse cells.
GRID_CONVERGENCE_H_MULTIPLE = 1.0
# Random surface samples (besides all vertices and centroids) per side of a Hausdorff estimate.
HAUSDORFF_SAMPLES = 50000
# A surface time matches a time-series sample if equal to this relative tolerance.
TIME_MATCH_REL_TOL = 1e-9


# ---------------------------------------------------------------------------
# Result type
# ---------------------------------------------------------------------------


@dataclass
class CheckResult:
    name: str
    measured: Any
    bound: str
    ok: bool | None  # None: not applicable to this run
    detail: str = ""

    def __post_init__(self) -> None:
        # numpy bools would slip past `ok is False`; keep plain True/False/None.
        if self.ok is not None:
            self.ok = bool(self.ok)

    @property
    def status(self) -> str:
        return {True: "pass", False: "FAIL", None: "skip"}[self.ok]


def fmt(x: Any) -> str:
    if isinstance(x, (bool, np.bool_)):
        return str(bool(x))
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if isinstance(x, (float, np.floating)):
        x = float(x)
        if x == 0 or math.isinf(x) or math.isnan(x):
            return str(x)
        return f"{x:.4g}" if 1e-3 <= abs(x) < 1e5 else f"{x:.3e}"
    return str(x)


def guarded(name: str, fn: Callable[..., Any], *args: Any) -> list[CheckResult]:
    """Run a check group; a crash (missing key, unreadable mesh) is a failure, not an abort."""
    try:
        out = fn(*args)
        return out if isinstance(out, list) else [out]
    except Exception as exc:  # noqa: BLE001 - every error is reported as a failed check
        return [CheckResult(name, "error", "runs without error", False, f"{type(exc).__name__}: {exc}")]


def format_table(rows: list[tuple[str, CheckResult]], details: bool = True) -> str:
    header = ("run", "check", "measured", "bound", "result")
    body = [(run, r.name, fmt(r.measured), r.bound, r.status) for run, r in rows]
    widths = [max(len(h), *(len(b[i]) for b in body)) if body else len(h) for i, h in enumerate(header)]
    widths = [min(w, 60) for w in widths]
    line = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths)).rstrip()  # noqa: E731
    out = [line(header), line(["-" * w for w in widths])] + [line(b) for b in body]
    if details:
        notes = [f"  [{run}] {r.name}: {r.detail}" for run, r in rows if r.ok is False and r.detail]
        if notes:
            out += ["", "details of failures:"] + notes
    return "\n".join(out)


# ---------------------------------------------------------------------------
# Triangle meshes
# ---------------------------------------------------------------------------


@dataclass
class TriMesh:
    points: np.ndarray  # (n, 3) float64
    triangles: np.ndarray  # (m, 3) int64
    point_data: dict[str, np.ndarray]
    other_cells: dict[str, int]  # non-triangle cell types found, with counts

    @cached_property
    def trimesh(self) -> trimesh.Trimesh:
        # process=False: no merging or reordering, we test the mesh as written.
        return trimesh.Trimesh(self.points, self.triangles, process=False)

    @cached_property
    def edges(self) -> np.ndarray:
        """Unique undirected edges (sorted pairs)."""
        return np.unique(np.sort(half_edges(self.triangles), axis=1), axis=0)

    @cached_property
    def used(self) -> np.ndarray:
        return np.unique(self.triangles)


def read_mesh(path: str | Path) -> TriMesh:
    m = meshio.read(path)
    tris = [np.asarray(c.data, dtype=np.int64) for c in m.cells if c.type == "triangle"]
    other: dict[str, int] = {}
    for c in m.cells:
        if c.type != "triangle":
            other[c.type] = other.get(c.type, 0) + len(c.data)
    triangles = np.concatenate(tris) if tris else np.zeros((0, 3), dtype=np.int64)
    # A scalar array written with NumberOfComponents="1" may come back as (n, 1).
    point_data = {k: (np.asarray(v)[:, 0] if np.ndim(v) == 2 and np.shape(v)[1] == 1 else np.asarray(v))
                  for k, v in m.point_data.items()}
    return TriMesh(np.asarray(m.points, dtype=np.float64), triangles, point_data, other)


def half_edges(tris: np.ndarray) -> np.ndarray:
    return tris[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)


def triangle_areas_centroids(points: np.ndarray, tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = points[tris]
    areas = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    return areas, v.mean(axis=1)


def check_triangles_only(mesh: TriMesh, name: str = "triangle_cells") -> CheckResult:
    n_other = sum(mesh.other_cells.values())
    ok = n_other == 0 and len(mesh.triangles) > 0
    return CheckResult(name, n_other, "== 0 non-triangle cells, >= 1 triangle", ok,
                       f"{len(mesh.triangles)} triangles; other cells: {mesh.other_cells or 'none'}")


def check_closed(mesh: TriMesh, name: str = "closed") -> CheckResult:
    t = mesh.triangles
    if len(t) == 0:
        return CheckResult(name, "no triangles", "every edge in exactly 2 triangles", False)
    _, counts = np.unique(np.sort(half_edges(t), axis=1), axis=0, return_counts=True)
    boundary = int((counts == 1).sum())
    nonmanifold = int((counts > 2).sum())
    degenerate = int(((t[:, 0] == t[:, 1]) | (t[:, 1] == t[:, 2]) | (t[:, 2] == t[:, 0])).sum())
    bad = boundary + nonmanifold + degenerate
    return CheckResult(name, bad, "== 0 edges not in exactly 2 triangles", bad == 0,
                       f"{boundary} boundary edges, {nonmanifold} non-manifold edges, "
                       f"{degenerate} degenerate triangles, of {len(counts)} edges")


def check_oriented(mesh: TriMesh, name: str = "oriented") -> CheckResult:
    # On a closed mesh "each directed edge once" means every edge is walked
    # once in each direction, i.e. neighbouring triangles agree on orientation.
    if len(mesh.triangles) == 0:
        return CheckResult(name, "no triangles", "== 0 repeated directed edges", False)
    _, counts = np.unique(half_edges(mesh.triangles), axis=0, return_counts=True)
    dup = int((counts > 1).sum())
    return CheckResult(name, dup, "== 0 repeated directed edges", dup == 0,
                       f"{dup} directed edges used by more than one triangle")


def check_outward(mesh: TriMesh, name: str = "outward") -> CheckResult:
    vol = float(mesh.trimesh.volume)  # signed: positive iff normals point outward
    return CheckResult(name, vol, "signed volume > 0", bool(vol > 0), f"trimesh signed volume {vol:.6g}")


def check_one_component(mesh: TriMesh, name: str = "one_component") -> CheckResult:
    n = len(mesh.points)
    e = mesh.edges
    adj = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    ncomp, _ = connected_components(adj, directed=False)
    unused = n - len(mesh.used)
    return CheckResult(name, int(ncomp), "== 1 connected component", ncomp == 1,
                       f"{ncomp} components over {n} points ({unused} points in no triangle count as their own)")


def check_point_data(mesh: TriMesh, names: list[str], name: str = "point_data") -> CheckResult:
    problems = []
    for key in names:
        arr = mesh.point_data.get(key)
        if arr is None:
            problems.append(f"'{key}' missing")
        elif arr.shape[0] != len(mesh.points):
            problems.append(f"'{key}' has {arr.shape[0]} values for {len(mesh.points)} points")
        elif not np.all(np.isfinite(arr)):
            problems.append(f"'{key}' has {int((~np.isfinite(arr)).sum())} non-finite values")
    return CheckResult(name, len(problems), f"== 0 problems with {', '.join(names)}", not problems,
                       "; ".join(problems) or f"arrays present: {sorted(mesh.point_data)}")


def topology_checks(mesh: TriMesh) -> list[CheckResult]:
    return [check_triangles_only(mesh), check_closed(mesh), check_oriented(mesh),
            check_outward(mesh), check_one_component(mesh)]


# ---------------------------------------------------------------------------
# Stage one
# ---------------------------------------------------------------------------


def load_schema(path: Path = SCHEMA_PATH) -> dict:
    return json.loads(Path(path).read_text())


def vertex_maxima(mesh: TriMesh, values: np.ndarray, threshold: float) -> np.ndarray:
    """Indices of vertices above threshold strictly greater than every 1-ring neighbour."""
    values = np.asarray(values, dtype=np.float64)
    is_max = values > threshold
    has_edge = np.zeros(len(values), dtype=bool)
    i, j = mesh.edges.T
    has_edge[i] = has_edge[j] = True
    np.logical_and.at(is_max, i, values[i] > values[j])
    np.logical_and.at(is_max, j, values[j] > values[i])
    return np.flatnonzero(is_max & has_edge)


def hull_coordination(positions: np.ndarray) -> np.ndarray:
    """Vertex degree of each point in the convex hull (= spherical Delaunay) triangulation."""
    hull = ConvexHull(positions)
    e = np.unique(np.sort(half_edges(hull.simplices), axis=1), axis=0)
    return np.bincount(e.ravel(), minlength=len(positions))


def euclid_coordination(positions: np.ndarray, cutoff: float) -> tuple[np.ndarray, int]:
    """#{j != i : |p_i - p_j| < cutoff}, and how many pairs sit within 1e-9 of the cutoff."""
    tree = cKDTree(positions)
    pairs = tree.query_pairs(cutoff * (1 + 1e-9), output_type="ndarray")
    d = np.linalg.norm(positions[pairs[:, 0]] - positions[pairs[:, 1]], axis=1) if len(pairs) else np.zeros(0)
    near_tie = int((np.abs(d - cutoff) <= 1e-9 * cutoff).sum())
    keep = pairs[d < cutoff]
    return np.bincount(keep.ravel(), minlength=len(positions)), near_tie


def _counts(arr: np.ndarray) -> dict[str, int]:
    k, c = np.unique(np.asarray(arr, dtype=int), return_counts=True)
    return {str(int(a)): int(b) for a, b in zip(k, c)}


def _nonzero(d: dict) -> dict[str, int]:
    return {str(k): int(v) for k, v in d.items() if int(v) != 0}


class Stage1Run:
    def __init__(self, run_dir: str | Path):
        self.dir = Path(run_dir)
        self.json_path = self.dir / "defects.json"
        self.data = json.loads(self.json_path.read_text())

    @property
    def name(self) -> str:
        return self.dir.name

    @cached_property
    def mesh_path(self) -> Path:
        return self.dir / self.data["mesh"]["file"]

    @cached_property
    def mesh(self) -> TriMesh:
        return read_mesh(self.mesh_path)

    @property
    def R(self) -> float:
        return float(self.data["resolved"]["radius"])

    @property
    def a(self) -> float:
        return float(self.data["resolved"]["lattice_spacing"])

    @property
    def threshold(self) -> float:
        return float(self.data["resolved"]["threshold"])

    @cached_property
    def positions(self) -> np.ndarray:
        return np.array([p["position"] for p in self.data["particles"]], dtype=np.float64).reshape(-1, 3)

    @cached_property
    def edge_length_max(self) -> float:
        """Recomputed longest chord; the particle tolerance uses this, not the reported value."""
        e = self.mesh.edges
        return float(np.linalg.norm(self.mesh.points[e[:, 0]] - self.mesh.points[e[:, 1]], axis=1).max())

    @cached_property
    def maxima(self) -> np.ndarray:
        return vertex_maxima(self.mesh, self.mesh.point_data["rho"], self.threshold)

    @cached_property
    def delaunay(self) -> np.ndarray:
        return hull_coordination(self.positions)

    @cached_property
    def euclid(self) -> tuple[np.ndarray, int]:
        return euclid_coordination(self.positions, EUCLID_FACTOR * self.a)


def stage1_schema(run: Stage1Run) -> CheckResult:
    schema = load_schema()
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    errors = sorted(cls(schema).iter_errors(run.data), key=lambda e: list(map(str, e.absolute_path)))
    msgs = [f"/{'/'.join(map(str, e.absolute_path))}: {e.message[:160]}" for e in errors[:5]]
    return CheckResult("schema", len(errors), f"== 0 errors against {SCHEMA_PATH.name}", not errors,
                       "; ".join(msgs) + (f" (+{len(errors) - 5} more)" if len(errors) > 5 else ""))


def stage1_checksum(run: Stage1Run) -> CheckResult:
    actual = hashlib.sha256(run.mesh_path.read_bytes()).hexdigest()
    recorded = str(run.data["mesh"]["sha256"])
    return CheckResult("mesh_sha256", actual[:12] + "..", f"== defects.json {recorded[:12]}..",
                       actual == recorded, f"sha256({run.mesh_path.name}) = {actual}, recorded {recorded}")


def stage1_mesh(run: Stage1Run) -> list[CheckResult]:
    m, R, info = run.mesh, run.R, run.data["mesh"]
    out = topology_checks(m)
    dev = float(np.abs(np.linalg.norm(m.points, axis=1) - R).max() / R)
    out.append(CheckResult("on_sphere", dev, f"max | |x| - R | / R <= {SPHERE_REL_TOL:g}", dev <= SPHERE_REL_TOL,
                           f"R = {R}, {len(m.points)} points"))
    out.append(check_point_data(m, ["rho", "laplace_rho"]))
    bad = []
    if info["vertices"] != len(m.points):
        bad.append(f"vertices: json {info['vertices']}, file {len(m.points)}")
    if info["triangles"] != len(m.triangles):
        bad.append(f"triangles: json {info['triangles']}, file {len(m.triangles)}")
    out.append(CheckResult("mesh_counts", len(bad), "== 0 disagreements with defects.json", not bad,
                           "; ".join(bad)))
    rel = abs(float(info["edge_length_max"]) - run.edge_length_max) / run.edge_length_max
    out.append(CheckResult("edge_length_max", rel, f"relative difference <= {EDGE_LENGTH_REL_TOL:g}",
                           rel <= EDGE_LENGTH_REL_TOL,
                           f"recomputed {run.edge_length_max:.9g}, reported {info['edge_length_max']}"))
    return out


def stage1_particles(run: Stage1Run) -> list[CheckResult]:
    P, R, h = run.positions, run.R, run.edge_length_max
    maxima = run.maxima
    X = run.mesh.points[maxima]
    out = []

    dev = float(np.abs(np.linalg.norm(P, axis=1) - R).max() / R) if len(P) else 0.0
    out.append(CheckResult("particles_on_sphere", dev, f"max | |p| - R | / R <= {PARTICLE_SPHERE_REL_TOL:g}",
                           dev <= PARTICLE_SPHERE_REL_TOL, f"{len(P)} particles"))

    out.append(CheckResult("particle_count", len(P), f"== {len(maxima)} vertex maxima with rho > threshold",
                           len(P) == len(maxima), f"threshold {run.threshold}"))

    def far(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray]:
        if len(src) == 0:
            return 0.0, np.zeros(0)
        if len(dst) == 0:
            return math.inf, np.full(len(src), math.inf)
        d, _ = cKDTree(dst).query(src)
        return float(d.max()), d

    worst, d = far(P, X)
    lost = np.flatnonzero(d > h)
    out.append(CheckResult("particles_at_maxima", worst, f"max distance to a maximum <= edge_length_max {h:.4g}",
                           worst <= h, f"{len(lost)} particles with no maximum within an edge"
                           + (f": indices {lost[:10].tolist()}" if len(lost) else "")))
    worst, d = far(X, P)
    lost = maxima[d > h]
    out.append(CheckResult("maxima_have_particles", worst, f"max distance to a particle <= edge_length_max {h:.4g}",
                           worst <= h, f"{len(lost)} maxima with no particle within an edge"
                           + (f": vertices {lost[:10].tolist()}" if len(lost) else "")))

    # particles[i].vertex must name that particle's own maximum, one each.
    vidx = np.array([p["vertex"] for p in run.data["particles"]], dtype=np.int64)
    n_pts = len(run.mesh.points)
    valid = (vidx >= 0) & (vidx < n_pts)
    is_max = np.zeros(n_pts, dtype=bool)
    is_max[maxima] = True
    bad = ~valid
    bad[valid] |= ~is_max[vidx[valid]]
    bad[valid] |= np.linalg.norm(run.mesh.points[vidx[valid]] - P[valid], axis=1) > h
    _, cnt = np.unique(vidx, return_counts=True)
    dups = int((cnt > 1).sum())
    nbad = int(bad.sum()) + dups
    out.append(CheckResult("particle_vertex", nbad, "== 0 particles whose 'vertex' is not their own maximum",
                           nbad == 0, f"{int((~valid).sum())} out of range, {int(bad.sum())} not a maximum within an edge, "
                           f"{dups} vertices claimed twice" + (f"; first bad: {np.flatnonzero(bad)[:10].tolist()}" if bad.any() else "")))
    return out


def stage1_coordination(run: Stage1Run) -> list[CheckResult]:
    parts, summary = run.data["particles"], run.data["summary"]
    hull = run.delaunay
    euclid, near_tie = run.euclid
    rep = np.array([p["coordination"] for p in parts], dtype=int)
    rep_e = np.array([p["coordination_euclid"] for p in parts], dtype=int)
    out = []

    def mismatch(name: str, computed: np.ndarray, reported: np.ndarray, bound: str, extra: str = "") -> CheckResult:
        bad = np.flatnonzero(computed != reported)
        sample = ", ".join(f"#{i}: json {reported[i]} vs {computed[i]}" for i in bad[:8])
        return CheckResult(name, len(bad), bound, len(bad) == 0,
                           f"{len(bad)} of {len(reported)} differ{': ' + sample if len(bad) else ''}{extra}")

    out.append(mismatch("delaunay_coordination", hull, rep, "== 0 particles differing from ConvexHull degree"))
    charge = int((6 - hull).sum())
    out.append(CheckResult("charge_recomputed", charge, f"sum(6 - n_hull) == {TOPOLOGICAL_CHARGE}",
                           charge == TOPOLOGICAL_CHARGE, f"{len(hull)} particles"))
    rep_charge = int((6 - rep).sum())
    summ_charge = summary["topological_charge"]
    out.append(CheckResult("charge_reported", rep_charge, f"sum(6 - coordination) == summary == {TOPOLOGICAL_CHARGE}",
                           rep_charge == TOPOLOGICAL_CHARGE and summ_charge == TOPOLOGICAL_CHARGE,
                           f"from particles {rep_charge}, summary.topological_charge {summ_charge}"))
    out.append(mismatch("euclid_coordination", euclid, rep_e,
                        f"== 0 particles differing from #(|p_i-p_j| < {EUCLID_FACTOR}a)",
                        f"; {near_tie} pairs within 1e-9 of the cutoff" if near_tie else ""))

    # Summary and defect flags recomputed from the recomputed coordinations;
    # defects follow resolved.defect_rule; pentamers/hexamers are the Delaunay 5- and 6-fold
    # particles whatever the rule (schema/defects.schema.json, src/artifact.rs).
    rule = run.data["resolved"]["defect_rule"]
    n_rule = hull if rule == "delaunay" else euclid
    bad = []
    expect = {
        "n_particles": len(parts),
        "n_defects": int((n_rule != 6).sum()),
        "pentamers.count": int((hull == 5).sum()),
        "hexamers.count": int((hull == 6).sum()),
    }
    got = {
        "n_particles": summary["n_particles"],
        "n_defects": summary["n_defects"],
        "pentamers.count": summary["pentamers"]["count"],
        "hexamers.count": summary["hexamers"]["count"],
    }
    bad += [f"{k}: json {got[k]} vs {v}" for k, v in expect.items() if got[k] != v]
    for key, arr in (("coordination_counts", hull), ("coordination_counts_euclid", euclid)):
        if _nonzero(summary[key]) != _counts(arr):
            bad.append(f"{key}: json {_nonzero(summary[key])} vs {_counts(arr)}")
    out.append(CheckResult("summary_counts", len(bad), "== 0 summary fields differing from recomputation",
                           not bad, "; ".join(bad) + f" (defect rule: {rule})"))
    flags = np.array([bool(p["defect"]) for p in parts])
    out.append(mismatch("defect_flags", (n_rule != 6), flags, f"== 0 particles with defect != (n_{rule} != 6)"))
    return out


STAGE1_GROUPS: dict[str, Callable[[Stage1Run], Any]] = {
    "schema": stage1_schema,
    "checksum": stage1_checksum,
    "mesh": stage1_mesh,
    "particles": stage1_particles,
    "coordination": stage1_coordination,
}


def run_stage1(run_dir: str | Path, groups: list[str] | None = None) -> list[CheckResult]:
    try:
        run = Stage1Run(run_dir)
    except Exception as exc:  # noqa: BLE001
        return [CheckResult("load", "error", "defects.json readable", False, f"{type(exc).__name__}: {exc}")]
    out: list[CheckResult] = []
    for g in groups or list(STAGE1_GROUPS):
        out += guarded(g, STAGE1_GROUPS[g], run)
    return out


# ---------------------------------------------------------------------------
# Geometry helpers for stage two
# ---------------------------------------------------------------------------


def asphericity(mesh: TriMesh) -> tuple[float, np.ndarray, float]:
    """<(|r - r_c| - Rbar)^2> / Rbar^2, area-weighted over triangle centroids; returns (value, r_c, Rbar)."""
    areas, cents = triangle_areas_centroids(mesh.points, mesh.triangles)
    w = areas / areas.sum()
    rc = w @ cents
    d = np.linalg.norm(cents - rc, axis=1)
    rbar = float(w @ d)
    return float(w @ (d - rbar) ** 2) / rbar**2, rc, rbar


def radial_peaks(mesh: TriMesh, k: int = 12, min_sep_deg: float = PEAK_MIN_SEPARATION_DEG) -> np.ndarray:
    """Unit directions (from the area centroid) of the k largest radial local maxima.

    A vertex is a peak if its radius is >= that of every 1-ring neighbour;
    peaks are then taken largest first, skipping any within min_sep_deg of one
    already taken, so grid-scale ripples near an apex count once.
    """
    _, rc, _ = asphericity(mesh)
    rel = mesh.points - rc
    r = np.linalg.norm(rel, axis=1)
    nb = np.full(len(r), -np.inf)
    i, j = mesh.edges.T
    np.maximum.at(nb, i, r[j])
    np.maximum.at(nb, j, r[i])
    cand = np.flatnonzero((r >= nb) & np.isfinite(nb))
    cand = cand[np.argsort(-r[cand], kind="stable")]
    cos_sep = math.cos(math.radians(min_sep_deg))
    taken: list[np.ndarray] = []
    for v in cand:
        u = rel[v] / r[v]
        if all(u @ t < cos_sep for t in taken):
            taken.append(u)
            if len(taken) == k:
                break
    return np.array(taken).reshape(-1, 3)


def icosahedron() -> tuple[np.ndarray, np.ndarray]:
    """Unit-circumradius regular icosahedron: vertices (12, 3) and outward faces (20, 3)."""
    phi = (1 + math.sqrt(5)) / 2
    v = []
    for s1 in (-1, 1):
        for s2 in (-1, 1):
            v += [(0, s1, s2 * phi), (s1, s2 * phi, 0), (s2 * phi, 0, s1)]
    V = np.array(v, dtype=np.float64)
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    F = ConvexHull(V).simplices.copy()
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    flip = np.einsum("ij,ij->i", n, V[F].mean(axis=1)) < 0
    F[flip] = F[flip][:, ::-1]
    return V, F


def _kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Proper rotation R minimising sum |R src_i - dst_i|^2."""
    u, _, vt = np.linalg.svd(src.T @ dst)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    return vt.T @ np.diag([1.0, 1.0, d]) @ u.T


def _frame(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    e1 = a / np.linalg.norm(a)
    e2 = b - (b @ e1) * e1
    e2 /= np.linalg.norm(e2)
    return np.column_stack([e1, e2, np.cross(e1, e2)])


def align_icosahedron(dirs: np.ndarray) -> tuple[np.ndarray, float]:
    """Best rotation of the unit icosahedron's vertices onto 12 unit directions.

    The vertex correspondence is unknown, so each pair of directions seeds a
    rotation (icosahedron vertex 0 and a neighbour onto them), which is refined
    by alternating optimal assignment and Kabsch; the lowest RMS wins.
    Returns (rotation, RMS angle in degrees).
    """
    V, _ = icosahedron()
    D = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    nb = int(np.argsort(-(V[1:] @ V[0]))[0]) + 1  # a neighbour of vertex 0
    best_rot, best_rms = np.eye(3), math.inf
    for i in range(len(D)):
        for k in range(len(D)):
            if k == i or abs(D[i] @ D[k]) > 0.999:
                continue
            rot = _frame(D[i], D[k]) @ _frame(V[0], V[nb]).T
            for _ in range(4):
                rows, cols = linear_sum_assignment(-(D @ (V @ rot.T).T))
                rot = _kabsch(V[cols], D[rows])
            ang = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", V[cols] @ rot.T, D[rows]), -1, 1)))
            rms = float(np.sqrt((ang**2).mean()))
            if rms < best_rms:
                best_rot, best_rms = rot, rms
    return best_rot, best_rms


def icosahedron_mesh(rotation: np.ndarray, area: float, center: np.ndarray) -> TriMesh:
    V, F = icosahedron()
    edge_unit = np.linalg.norm(V[F[0, 0]] - V[F[0, 1]])
    scale = math.sqrt(area / (5 * math.sqrt(3) * edge_unit**2))  # area of a regular icosahedron: 5 sqrt(3) e^2
    return TriMesh(V @ rotation.T * scale + center, F, {}, {})


def sample_surface(mesh: TriMesh, n: int, seed: int = 0) -> np.ndarray:
    """All used vertices and triangle centroids plus n area-uniform random points (fixed seed).

    Vertices and centroids tie the sampling to the mesh resolution, however
    large the mesh; the random points fill in between on coarse meshes.
    """
    rng = np.random.default_rng(seed)
    areas, cents = triangle_areas_centroids(mesh.points, mesh.triangles)
    f = rng.choice(len(areas), size=n, p=areas / areas.sum())
    u, v = rng.random(n), rng.random(n)
    s = np.sqrt(u)
    a, b, c = (mesh.points[mesh.triangles[f, k]] for k in range(3))
    pts = (1 - s)[:, None] * a + (s * (1 - v))[:, None] * b + (s * v)[:, None] * c
    return np.vstack([mesh.points[mesh.used], cents, pts])


def closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest point to p on triangle (a, b, c), row-wise (Ericson, Real-Time Collision Detection 5.1.5)."""
    ab, ac, ap = b - a, c - a, p - a
    dot = lambda x, y: np.einsum("ij,ij->i", x, y)  # noqa: E731
    d1, d2 = dot(ab, ap), dot(ac, ap)
    bp = p - b
    d3, d4 = dot(ab, bp), dot(ac, bp)
    cp = p - c
    d5, d6 = dot(ab, cp), dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        out = a + ab * (vb / denom)[:, None] + ac * (vc / denom)[:, None]  # interior
        ab_t = d1 / (d1 - d3)
        ac_t = d2 / (d2 - d6)
        bc_t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        # Voronoi regions, lowest priority first: later ones overwrite, so
        # ties resolve in Ericson's order A, B, AB, C, AC, BC, interior.
        regions = [
            ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), b + (c - b) * bc_t[:, None]),
            ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + ac * ac_t[:, None]),
            ((d6 >= 0) & (d5 <= d6), c),
            ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + ab * ab_t[:, None]),
            ((d3 >= 0) & (d4 <= d3), b),
            ((d1 <= 0) & (d2 <= 0), a),
        ]
    for mask, val in regions:
        out[mask] = val[mask]
    return out


def distance_to_mesh(points: np.ndarray, mesh: TriMesh, k: int = 16, chunk: int = 20000) -> np.ndarray:
    """Distance from each point to the triangle mesh, exact.

    Exact against the k triangles with nearest centroids; a triangle outside them has its
    centroid at least d_k (the k-th centroid distance) away, so none of its points is nearer
    than d_k - R, R the largest centroid-to-vertex distance of the mesh. Points whose answer is
    above that bound are done again with 4k candidates, until it is or all triangles are
    candidates (the slivers of marching-tetrahedra surfaces need more than 16: with k = 16
    alone an isosurface of Fig 7.1 was 0.025 from itself).
    """
    tris = mesh.triangles
    _, cents = triangle_areas_centroids(mesh.points, tris)
    reach = np.linalg.norm(mesh.points[tris] - cents[:, None, :], axis=2).max()
    tree = cKDTree(cents)
    out = np.empty(len(points))
    todo = np.arange(len(points))
    k = min(k, len(tris))
    while len(todo):
        done = []
        step = max(1, chunk * 16 // k)  # rows of one pass: step · k, as for k = 16
        for s in range(0, len(todo), step):
            ids = todo[s:s + step]
            p = points[ids]
            if k == len(tris):
                idx = np.broadcast_to(np.arange(k), (len(p), k))
                dk = np.full(len(p), np.inf)
            else:
                dist, idx = tree.query(p, k=k)
                dist, idx = dist.reshape(len(p), k), idx.reshape(len(p), k)
                dk = dist[:, -1]
            pr = np.repeat(p, k, axis=0)
            t = tris[idx.ravel()]
            q = closest_on_triangles(pr, mesh.points[t[:, 0]], mesh.points[t[:, 1]], mesh.points[t[:, 2]])
            d = np.linalg.norm(pr - q, axis=1).reshape(len(p), k)
            d = np.where(np.isnan(d), np.inf, d).min(axis=1)  # degenerate triangles give NaN
            out[ids] = d
            done.append(ids[d <= dk - reach])
        finished = np.concatenate(done) if done else np.array([], dtype=int)
        todo = np.setdiff1d(todo, finished, assume_unique=True)
        k = min(4 * k, len(tris))
    return out


def hausdorff(a: TriMesh, b: TriMesh, n: int = HAUSDORFF_SAMPLES) -> tuple[float, float]:
    """Symmetric Hausdorff distance estimated from samples; returns (distance, sampling spacing).

    Sampled points see the other surface exactly, so the estimate can only
    miss the true maximum by about the sampling spacing sqrt(area / #samples).
    """
    sa, sb = sample_surface(a, n, seed=1), sample_surface(b, n, seed=2)
    d_ab = distance_to_mesh(sa, b).max()
    d_ba = distance_to_mesh(sb, a).max()
    spacing = max(math.sqrt(a.trimesh.area / len(sa)), math.sqrt(b.trimesh.area / len(sb)))
    return float(max(d_ab, d_ba)), spacing


# ---------------------------------------------------------------------------
# Stage two
# ---------------------------------------------------------------------------


class Stage2Run:
    def __init__(self, run_dir: str | Path):
        self.dir = Path(run_dir)
        self.summary = json.loads((self.dir / "summary.json").read_text())
        self.timeseries = json.loads((self.dir / "timeseries.json").read_text())
        surf = sorted(self.summary["surfaces"], key=lambda s: float(s["time"]))
        self.surfaces = [(self.dir / s["file"], float(s["time"])) for s in surf]
        self._meshes: dict[int, TriMesh] = {}

    @property
    def name(self) -> str:
        return self.dir.name

    def mesh(self, i: int) -> TriMesh:
        i %= len(self.surfaces)
        if i not in self._meshes:
            self._meshes[i] = read_mesh(self.surfaces[i][0])
        return self._meshes[i]

    @property
    def h(self) -> float:
        return float(self.summary["grid_spacing"])

    def series_at(self, key: str, t: float) -> float:
        times = np.asarray(self.timeseries["time"], dtype=np.float64)
        i = int(np.argmin(np.abs(times - t)))
        tol = TIME_MATCH_REL_TOL * max(1.0, float(np.abs(times).max()))
        if abs(times[i] - t) > tol:
            raise KeyError(f"timeseries has no sample at t = {t} (nearest {times[i]})")
        return float(self.timeseries[key][i])


def _aggregate(name: str, per: list[tuple[str, CheckResult]], worst: Callable = max) -> CheckResult:
    """One line per check over all surfaces: the worst measured value, failing files named."""
    if not per:
        return CheckResult(name, "no surfaces", "-", False, "summary.json lists no surfaces")
    failing = [f for f, r in per if not r.ok]
    numeric = [r.measured for _, r in per if isinstance(r.measured, (int, float, np.number))]
    measured = worst(numeric) if len(numeric) == len(per) else per[-1][1].measured
    first_bad = next((f"{f}: {r.detail}" for f, r in per if not r.ok), "")
    return CheckResult(name, measured, per[0][1].bound, not failing,
                       f"{len(per)} surfaces" + (f"; failing {failing[:5]}; {first_bad}" if failing else ""))


def stage2_surfaces(run: Stage2Run) -> list[CheckResult]:
    per: dict[str, list[tuple[str, CheckResult]]] = {}
    for i, (path, _) in enumerate(run.surfaces):
        m = run.mesh(i)
        for r in topology_checks(m) + [check_point_data(m, ["kappa_n", "rho"])]:
            per.setdefault(r.name, []).append((path.name, r))
    if not per:
        return [CheckResult("surfaces", 0, ">= 1 surface", False, "summary.json lists no surfaces")]
    return [_aggregate(k, v, worst=min if k == "outward" else max) for k, v in per.items()]


def stage2_timeseries(run: Stage2Run) -> list[CheckResult]:
    ts = run.timeseries
    out = []
    keys = ["time", "area", "volume", "asphericity"]
    missing = [k for k in keys if k not in ts]
    lengths = {k: len(v) for k, v in ts.items() if isinstance(v, list)}
    uneven = {k: n for k, n in lengths.items() if n != lengths.get("time")}
    bad = len(missing) + len(uneven)
    out.append(CheckResult("timeseries_shape", bad, "== 0 missing keys or uneven arrays", bad == 0,
                           f"missing {missing}, lengths differing from 'time': {uneven}" if bad else f"{lengths}"))
    area_err, vol_err, notes = [], [], []
    for i, (path, t) in enumerate(run.surfaces):
        tm = run.mesh(i).trimesh
        a_ts, v_ts = run.series_at("area", t), run.series_at("volume", t)
        area_err.append(abs(tm.area - a_ts) / abs(a_ts))
        vol_err.append(abs(tm.volume - v_ts) / abs(v_ts))
        notes.append(f"{path.name}@t={t:g}: area {tm.area:.6g} vs {a_ts:.6g}, volume {tm.volume:.6g} vs {v_ts:.6g}")
    for name, err in (("area_vs_timeseries", area_err), ("volume_vs_timeseries", vol_err)):
        worst = max(err) if err else math.nan
        i = int(np.argmax(err)) if err else 0
        out.append(CheckResult(name, worst, f"max relative difference <= {AREA_VOLUME_REL_TOL:g}",
                               bool(err) and worst <= AREA_VOLUME_REL_TOL, notes[i] if notes else "no surfaces"))
    return out


def stage2_area_penalty(run: Stage2Run) -> list[CheckResult]:
    if not run.summary.get("area_penalty", False):
        return [CheckResult("area_penalty", "-", "only with area_penalty", None, "area_penalty is off")]
    areas = np.array([run.mesh(i).trimesh.area for i in range(len(run.surfaces))])
    drift = float(np.abs(areas / areas[0] - 1).max())
    ts = np.asarray(run.timeseries["area"], dtype=np.float64)
    drift_ts = float(np.abs(ts / ts[0] - 1).max())
    bound = f"max |A/A0 - 1| <= {AREA_PENALTY_MAX_DRIFT:g}"
    return [
        CheckResult("area_penalty_surfaces", drift, bound, drift <= AREA_PENALTY_MAX_DRIFT,
                    f"meshed areas {areas.min():.6g}..{areas.max():.6g}, A0 = {areas[0]:.6g} at t = {run.surfaces[0][1]:g}"),
        CheckResult("area_penalty_timeseries", drift_ts, bound, drift_ts <= AREA_PENALTY_MAX_DRIFT,
                    f"timeseries areas {ts.min():.6g}..{ts.max():.6g}, A0 = {ts[0]:.6g}"),
    ]


def _close(x: float, ref: float) -> bool:
    return abs(x - ref) <= ASPHERICITY_ABS_TOL + ASPHERICITY_REL_TOL * abs(ref)


def stage2_asphericity(run: Stage2Run) -> list[CheckResult]:
    bound = f"|diff| <= {ASPHERICITY_ABS_TOL:g} + {ASPHERICITY_REL_TOL:g}*|value|"
    final, _, rbar = asphericity(run.mesh(-1))
    rep = float(run.summary["asphericity"])
    out = [CheckResult("asphericity_final", final, bound.replace("value", "summary"), _close(final, rep),
                       f"recomputed {final:.9g} on {run.surfaces[-1][0].name} (Rbar {rbar:.6g}), summary {rep:.9g}")]
    diffs, notes = [], []
    for i, (path, t) in enumerate(run.surfaces):
        mine, ts = asphericity(run.mesh(i))[0], run.series_at("asphericity", t)
        diffs.append((not _close(mine, ts), abs(mine - ts)))
        notes.append(f"{path.name}@t={t:g}: {mine:.9g} vs {ts:.9g}")
    worst = max(range(len(diffs)), key=lambda i: diffs[i])
    out.append(CheckResult("asphericity_timeseries", diffs[worst][1], bound.replace("value", "timeseries"),
                           not any(b for b, _ in diffs), notes[worst]))
    return out


def stage2_icosahedral(run: Stage2Run) -> list[CheckResult]:
    # The icosahedral faceting is the claim of the DDL scenes (Fig 7.1); VBS shapes are not
    # expected to be icosahedral, so the check applies to DDL runs with 12 defects only.
    scene = run.summary.get("scene")
    kind = scene.get("stiffness", {}).get("kind") if isinstance(scene, dict) else None
    if kind is not None and kind != "ddl":
        return [CheckResult("icosahedral", "-", "only for DDL scenes", None,
                            f"stiffness kind {kind!r}: not a DDL scene")]
    dirs = run.summary.get("defect_directions")
    if not dirs or len(dirs) != 12:
        n = 0 if not dirs else len(dirs)
        return [CheckResult("icosahedral", "-", "only with 12 defect_directions", None,
                            f"{n} defect directions: not an icosahedral DDL scene")]
    D = np.asarray(dirs, dtype=np.float64)
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    final = run.mesh(-1)
    peaks = radial_peaks(final)
    out = []
    if len(peaks) < 12:
        out.append(CheckResult("defects_at_apexes", len(peaks), "12 radial peaks found", False,
                               f"only {len(peaks)} radial peaks separated by >= {PEAK_MIN_SEPARATION_DEG} deg"))
    else:
        ang = np.degrees(np.arccos(np.clip(D @ peaks.T, -1, 1)))
        rows, cols = linear_sum_assignment(ang)  # one peak per defect
        worst = float(ang[rows, cols].max())
        out.append(CheckResult("defects_at_apexes", worst, f"max angle defect-peak <= {ICOSAHEDRAL_MAX_ANGLE_DEG:g} deg",
                               worst <= ICOSAHEDRAL_MAX_ANGLE_DEG,
                               f"angles {np.round(np.sort(ang[rows, cols]), 1).tolist()}"))

    rot, rms = align_icosahedron(D)

    def to_ico(m: TriMesh) -> float:
        # Relative to the equal-area sphere radius so shapes of different area compare fairly.
        area = m.trimesh.area
        _, rc, _ = asphericity(m)
        d, _ = hausdorff(m, icosahedron_mesh(rot, area, rc))
        return d / math.sqrt(area / (4 * math.pi))

    d_final, d_init = to_ico(final), to_ico(run.mesh(0))
    out.append(CheckResult("closer_to_icosahedron", d_final, f"< initial shape's {d_init:.4g}", d_final < d_init,
                           f"Hausdorff / R_A to the equal-area icosahedron oriented by the defects "
                           f"(fit RMS {rms:.2f} deg): final {d_final:.4g}, initial {d_init:.4g}"))
    return out


STAGE2_GROUPS: dict[str, Callable[[Stage2Run], Any]] = {
    "surfaces": stage2_surfaces,
    "timeseries": stage2_timeseries,
    "area_penalty": stage2_area_penalty,
    "asphericity": stage2_asphericity,
    "icosahedral": stage2_icosahedral,
}


def run_stage2(run_dir: str | Path, groups: list[str] | None = None) -> list[CheckResult]:
    try:
        run = Stage2Run(run_dir)
    except Exception as exc:  # noqa: BLE001
        return [CheckResult("load", "error", "summary.json, timeseries.json readable", False,
                            f"{type(exc).__name__}: {exc}")]
    out: list[CheckResult] = []
    for g in groups or list(STAGE2_GROUPS):
        out += guarded(g, STAGE2_GROUPS[g], run)
    return out


def grid_convergence(fine_dir: str | Path, coarse_dir: str | Path) -> CheckResult:
    fine, coarse = Stage2Run(fine_dir), Stage2Run(coarse_dir)
    d, spacing = hausdorff(fine.mesh(-1), coarse.mesh(-1))
    bound = GRID_CONVERGENCE_H_MULTIPLE * coarse.h
    return CheckResult("grid_convergence", d, f"Hausdorff <= {GRID_CONVERGENCE_H_MULTIPLE:g} * h_coarse = {bound:.4g}",
                       d <= bound, f"final shapes h = {fine.h:g} vs {coarse.h:g} (sampling spacing {spacing:.3g})")


def scene_key(summary: dict) -> str | None:
    """Which runs are 'one scene' (provisional): summary 'scene_name', or 'scene' as a name or {'name': ...}."""
    s = summary.get("scene_name", summary.get("scene"))
    if isinstance(s, dict):
        s = s.get("name")
    return s if isinstance(s, str) else None


def grid_pairs(run_dirs: list[Path]) -> list[tuple[Path, Path]]:
    """(fine, coarse) pairs of stage-two runs of one scene whose grid spacings differ by 2x (+-1%)."""
    info = []
    for d in run_dirs:
        try:
            s = json.loads((Path(d) / "summary.json").read_text())
            info.append((Path(d), scene_key(s), float(s["grid_spacing"])))
        except Exception:  # noqa: BLE001 - an unreadable run fails its own checks
            continue
    return [(f, c) for f, kf, hf in info for c, kc, hc in info
            if kf is not None and kf == kc and abs(hc / hf - 2) <= 0.02]


# ---------------------------------------------------------------------------
# Finding run directories
# ---------------------------------------------------------------------------


def run_kinds(d: Path) -> set[str]:
    """A dir may be both kinds (a stage-two run next to the stage-one result it started from)."""
    return {k for k, marker in (("stage1", "defects.json"), ("stage2", "summary.json")) if (d / marker).is_file()}


def find_runs(root: str | Path, kind: str | None = None, recursive: bool = False) -> list[Path]:
    """Run dirs at root, else among its subfolders (one level, or all levels if recursive)."""
    root = Path(root)
    wanted = (lambda d: kind in run_kinds(d)) if kind else (lambda d: bool(run_kinds(d)))
    if wanted(root):
        return [root]
    subs = sorted(p for p in (root.rglob("*") if recursive else root.glob("*")) if p.is_dir())
    return [p for p in subs if wanted(p)]
