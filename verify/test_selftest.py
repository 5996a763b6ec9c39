"""Self-tests: every check passes on a correct synthetic run and fails on a broken one.

A check that cannot fail proves nothing, so each broken fixture below must be
caught by the check(s) named with it.  These run without any real artifact.
"""

import json
import math
import subprocess
import sys
from pathlib import Path

import meshio
import numpy as np
import pytest

import capsid_checks as cc
import synthetic as sy

HERE = Path(__file__).resolve().parent


def failed(results):
    return {r.name for r in results if r.ok is False}


def rotate_about(p, axis, angle):
    axis = axis / np.linalg.norm(axis)
    return (p * math.cos(angle) + np.cross(axis, p) * math.sin(angle)
            + axis * (axis @ p) * (1 - math.cos(angle)))


# ---------------------------------------------------------------------------
# Building blocks against independent references
# ---------------------------------------------------------------------------


def test_hull_coordination_t3_lattice():
    counts = np.bincount(cc.hull_coordination(sy.t3_points()))
    assert counts[5] == 12 and counts[6] == 20 and counts.sum() == 32


def test_hull_coordination_matches_brute_force():
    p = sy.fibonacci_sphere(50, jitter=0.05, seed=7) * 3.0
    deg, _ = sy.brute_force_hull(p)
    assert np.array_equal(cc.hull_coordination(p), deg)
    assert (6 - deg).sum() == 12


def test_euclid_coordination_matches_pairwise_count():
    p = sy.fibonacci_sphere(80, jitter=0.02, seed=1) * 5.0
    cut = 1.2
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    n, _ = cc.euclid_coordination(p, cut)
    assert np.array_equal(n, (d < cut).sum(axis=1) - 1)


def test_vertex_maxima_strict():
    mesh = cc.TriMesh(np.zeros((4, 3)), np.array([[0, 1, 2], [0, 2, 3]]), {}, {})
    assert cc.vertex_maxima(mesh, np.array([3.0, 1.0, 2.0, 1.0]), 0.0).tolist() == [0]
    assert cc.vertex_maxima(mesh, np.array([3.0, 1.0, 2.0, 1.0]), 3.0).tolist() == []  # threshold is strict
    assert cc.vertex_maxima(mesh, np.array([2.0, 1.0, 2.0, 1.0]), 0.0).tolist() == []  # a tie is no maximum


def test_distance_to_mesh_is_exact():
    pts, tris = sy.blended_surface(2.0, 0.5, sy.random_rotation(0), subdivisions=1)
    mesh = cc.TriMesh(pts, tris, {}, {})
    q = np.random.default_rng(0).normal(size=(200, 3)) * 2.5
    # Reference: dense barycentric sampling of every triangle (upper bound, off by < spacing).
    g = np.linspace(0, 1, 41)
    u, v = np.meshgrid(g, g)
    keep = u + v <= 1
    u, v = u[keep], v[keep]
    a, b, c = (pts[tris[:, k]] for k in range(3))
    dense = (a[:, None] + (b - a)[:, None] * u[None, :, None] + (c - a)[:, None] * v[None, :, None]).reshape(-1, 3)
    ref = np.min(np.linalg.norm(q[:, None] - dense[None], axis=-1), axis=1)
    got = cc.distance_to_mesh(q, mesh, k=len(tris))
    spacing = np.linalg.norm(b - a, axis=1).max() / 40
    assert np.all(got <= ref + 1e-12) and np.all(got >= ref - spacing)
    assert np.allclose(cc.distance_to_mesh(q, mesh), got)  # k nearest centroids suffice here


def test_distance_to_a_mesh_with_slivers_is_exact():
    # A UV sphere's pole fans are long slivers: the 16 triangles with the nearest centroids miss
    # the one a point lies on (the distance of the mesh to itself read 1.5e-3 with them alone).
    import trimesh
    m = trimesh.creation.uv_sphere(radius=5.0, count=[64, 64])
    mesh = cc.TriMesh(np.asarray(m.vertices), np.asarray(m.faces, dtype=np.int64), {}, {})
    pts = cc.sample_surface(mesh, 20000)
    assert cc.distance_to_mesh(pts, mesh).max() < 1e-9
    d, _ = cc.hausdorff(mesh, mesh)
    assert d < 1e-9


def test_hausdorff_of_concentric_spheres():
    a, t = sy.blended_surface(10.0, 0.0, np.eye(3), subdivisions=4)
    inner = cc.TriMesh(a, t, {}, {})
    outer = cc.TriMesh(a * 1.05, t, {}, {})
    d, _ = cc.hausdorff(inner, outer)
    assert d == pytest.approx(0.5, rel=2e-3)


def test_asphericity_definition():
    pts, tris = sy.blended_surface(10.0, 0.0, np.eye(3), subdivisions=4)
    assert cc.asphericity(cc.TriMesh(pts, tris, {}, {}))[0] < 1e-5  # a sphere, up to faceting
    pts, tris = sy.blended_surface(10.0, 0.5, sy.random_rotation(2), subdivisions=2, noise=0.01)
    pts = pts + np.array([1.0, -2.0, 0.5])  # r_c must follow the shape
    assert cc.asphericity(cc.TriMesh(pts, tris, {}, {}))[0] == pytest.approx(
        sy.asphericity_reference(pts, tris), rel=1e-10)


def test_align_icosahedron_recovers_rotation():
    V, _ = cc.icosahedron()
    rot = sy.random_rotation(5)
    D = (V @ rot.T)[np.random.default_rng(0).permutation(12)]
    found, rms = cc.align_icosahedron(D)
    assert rms < 1e-6
    assert np.allclose(np.sort((V @ found.T) @ D.T, axis=1)[:, -1], 1.0)


# ---------------------------------------------------------------------------
# Stage one
# ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def stage1_fixture():
    return sy.make_stage1()


def test_stage1_good_passes(stage1_fixture, tmp_path):
    results = cc.run_stage1(stage1_fixture.copy().write(tmp_path / "good"))
    assert not failed(results), cc.format_table([("good", r) for r in results])
    assert len(results) >= 20 and all(r.ok is True for r in results)


def _moved_particle(f):
    p = np.array(f.data["particles"][0]["position"])
    shift = 3 * f.data["mesh"]["edge_length_max"] / f.data["resolved"]["radius"]
    f.data["particles"][0]["position"] = rotate_about(p, np.cross(p, [0.3, 0.5, 0.8]), shift).tolist()


def _wrong_coordination(f):
    f.data["particles"][3]["coordination"] += 1


def _wrong_euclid(f):
    f.data["particles"][3]["coordination_euclid"] -= 1


def _wrong_summary(f):
    f.data["summary"]["coordination_counts"]["6"] += 1


def _wrong_defect_flag(f):
    f.data["particles"][0]["defect"] = not f.data["particles"][0]["defect"]


def _flipped_triangle(f):
    f.tris[10] = f.tris[10][::-1]


def _hole(f):
    f.tris = f.tris[1:]
    f.data["mesh"]["triangles"] -= 1


def _inverted(f):
    f.tris = f.tris[:, ::-1].copy()


def _two_components(f):
    n = len(f.points)
    f.tris = np.vstack([f.tris, f.tris + n])
    f.points = np.vstack([f.points, f.points])
    f.rho = np.concatenate([f.rho, f.rho])
    f.laplace_rho = np.concatenate([f.laplace_rho, f.laplace_rho])
    f.data["mesh"].update(vertices=2 * n, triangles=len(f.tris))


def _off_sphere(f):
    f.points[7] *= 1 + 1e-7


def _missing_maximum(f):
    # Remove particle 5's bump from rho but keep the particle in the JSON.
    c = np.array(f.data["particles"][5]["position"])
    sigma = 0.22 * f.data["resolved"]["lattice_spacing"]
    f.rho = f.rho - np.exp(-((f.points - c) ** 2).sum(axis=1) / (2 * sigma**2))


def _missing_particle(f):
    del f.data["particles"][5]
    f.data["summary"]["n_particles"] -= 1


def _wrong_vertex(f):
    f.data["particles"][2]["vertex"] = f.data["particles"][3]["vertex"]


def _schema_violation(f):
    del f.data["run"]["steps"]
    f.data["particles"][0]["coordination"] = "six"


BROKEN_STAGE1 = {
    "moved_particle": (_moved_particle, {"particles_at_maxima", "maxima_have_particles", "particle_vertex"}),
    "wrong_coordination": (_wrong_coordination, {"delaunay_coordination", "charge_reported"}),
    "wrong_euclid": (_wrong_euclid, {"euclid_coordination"}),
    "wrong_summary": (_wrong_summary, {"summary_counts"}),
    "wrong_defect_flag": (_wrong_defect_flag, {"defect_flags"}),
    "flipped_triangle": (_flipped_triangle, {"oriented"}),
    "hole": (_hole, {"closed"}),
    "inverted": (_inverted, {"outward"}),
    "two_components": (_two_components, {"one_component"}),
    "off_sphere": (_off_sphere, {"on_sphere"}),
    "missing_maximum": (_missing_maximum, {"particle_count", "particles_at_maxima", "particle_vertex"}),
    "missing_particle": (_missing_particle, {"particle_count", "maxima_have_particles"}),
    "wrong_vertex": (_wrong_vertex, {"particle_vertex"}),
    "schema_violation": (_schema_violation, {"schema"}),
}

# Breakages that must be caught by exactly these checks and no other.
EXACT = {"wrong_euclid", "wrong_summary", "wrong_defect_flag", "flipped_triangle", "hole", "inverted",
         "off_sphere", "wrong_vertex"}


@pytest.mark.parametrize("case", list(BROKEN_STAGE1))
def test_stage1_broken_fails(stage1_fixture, tmp_path, case):
    mutate, expected = BROKEN_STAGE1[case]
    f = stage1_fixture.copy()
    mutate(f)
    got = failed(cc.run_stage1(f.write(tmp_path / case)))
    assert expected <= got, f"{case}: expected {expected} to fail, failed: {got}"
    if case in EXACT:
        assert got == expected, f"{case}: only {expected} should fail, failed: {got}"


def test_stage1_wrong_checksum_fails(stage1_fixture, tmp_path):
    f = stage1_fixture.copy()
    f.write(tmp_path / "r")
    f.data["mesh"]["sha256"] = "f" * 64
    f.write(tmp_path / "r", fix_sha=False)
    assert failed(cc.run_stage1(tmp_path / "r")) == {"mesh_sha256"}


def test_stage1_mesh_edited_after_checksum_fails(stage1_fixture, tmp_path):
    run = stage1_fixture.copy().write(tmp_path / "r")
    text = (run / "mesh.vtu").read_text()
    (run / "mesh.vtu").write_text(text.replace("<Points>", "<Points>\n", 1))  # same mesh, other bytes
    assert failed(cc.run_stage1(run)) == {"mesh_sha256"}


def test_stage1_low_precision_vtu_fails(stage1_fixture, tmp_path):
    """Points printed with 6 significant digits are off the sphere by ~1e-7 R: the VTU needs full precision."""
    f = stage1_fixture.copy()
    f.points = np.array([float(f"{x:.6g}") for x in f.points.ravel()]).reshape(-1, 3)
    assert "on_sphere" in failed(cc.run_stage1(f.write(tmp_path / "r")))


def test_stage1_unreadable_json_is_a_failure(tmp_path):
    (tmp_path / "defects.json").write_text("{not json")
    assert failed(cc.run_stage1(tmp_path)) == {"load"}


# ---------------------------------------------------------------------------
# Stage two
# ---------------------------------------------------------------------------


def _surface(run, k=-1):
    s = json.loads((run / "summary.json").read_text())["surfaces"]
    return run / sorted(s, key=lambda x: x["time"])[k]["file"]


def _edit_surface(run, fn, k=-1):
    path = _surface(run, k)
    m = meshio.read(path)
    pts, tris = fn(m.points.copy(), m.cells_dict["triangle"].copy())
    n = len(pts)
    sy.write_vtu(path, pts, tris, {"kappa_n": np.full(n, 0.1), "rho": np.full(n, 0.5)})


def test_stage2_good_passes(tmp_path):
    results = cc.run_stage2(sy.make_stage2(tmp_path / "good"))
    assert not failed(results), cc.format_table([("good", r) for r in results])
    names = {r.name for r in results if r.ok}
    assert {"closed", "oriented", "outward", "one_component", "area_vs_timeseries", "volume_vs_timeseries",
            "asphericity_final", "asphericity_timeseries", "defects_at_apexes", "closer_to_icosahedron"} <= names
    assert {r.name for r in results if r.ok is None} == {"area_penalty"}


def test_stage2_area_penalty_holds(tmp_path):
    results = cc.run_stage2(sy.make_stage2(tmp_path / "r", area_penalty=True))
    assert not failed(results)
    assert {"area_penalty_surfaces", "area_penalty_timeseries"} <= {r.name for r in results if r.ok}


def test_stage2_area_penalty_drift_fails(tmp_path):
    got = failed(cc.run_stage2(sy.make_stage2(tmp_path / "r", area_penalty=True, shape_scale={2: 1.05})))
    assert {"area_penalty_surfaces", "area_penalty_timeseries"} <= got


def test_stage2_no_defects_skips_icosahedral(tmp_path):
    results = cc.run_stage2(sy.make_stage2(tmp_path / "r", with_defects=False))
    assert not failed(results)
    assert "icosahedral" in {r.name for r in results if r.ok is None}


def _flip(p, t):
    t[3] = t[3][::-1]
    return p, t


def _hole2(p, t):
    return p, t[1:]


def _invert(p, t):
    return p, t[:, ::-1]


def _second_blob(p, t):
    return np.vstack([p, p * 0.1 + 30.0]), np.vstack([t, t + len(p)])


BROKEN_SURFACE = {
    "flipped_triangle": (_flip, {"oriented"}),
    "hole": (_hole2, {"closed"}),
    "inverted": (_invert, {"outward"}),
    "two_components": (_second_blob, {"one_component"}),
}


@pytest.mark.parametrize("case", list(BROKEN_SURFACE))
def test_stage2_broken_surface_fails(tmp_path, case):
    fn, expected = BROKEN_SURFACE[case]
    run = sy.make_stage2(tmp_path / case)
    _edit_surface(run, fn, k=1)
    got = {r.name for r in cc.run_stage2(run, ["surfaces"]) if r.ok is False}
    assert got == expected


@pytest.mark.parametrize("factor,ok", [(1.05, False), (1.01, True)])
def test_stage2_area_timeseries_tolerance(tmp_path, factor, ok):
    run = sy.make_stage2(tmp_path / "r")
    sy.edit_json(run / "timeseries.json", lambda ts: ts.update(area=[a * factor for a in ts["area"]]))
    res = {r.name: r.ok for r in cc.run_stage2(run, ["timeseries"])}
    assert res["area_vs_timeseries"] is ok and res["volume_vs_timeseries"] is True


def test_stage2_volume_mismatch_fails(tmp_path):
    run = sy.make_stage2(tmp_path / "r")
    sy.edit_json(run / "timeseries.json", lambda ts: ts["volume"].__setitem__(-1, ts["volume"][-1] * 0.9))
    assert failed(cc.run_stage2(run)) == {"volume_vs_timeseries"}


def test_stage2_surface_time_not_sampled_fails(tmp_path):
    run = sy.make_stage2(tmp_path / "r")
    sy.edit_json(run / "summary.json", lambda s: s["surfaces"][1].__setitem__("time", 1.3))
    assert {"timeseries", "asphericity"} <= failed(cc.run_stage2(run))


def test_stage2_uneven_timeseries_fails(tmp_path):
    run = sy.make_stage2(tmp_path / "r")
    sy.edit_json(run / "timeseries.json", lambda ts: ts["energy"].pop())
    assert "timeseries_shape" in failed(cc.run_stage2(run))


def test_stage2_wrong_asphericity_fails(tmp_path):
    run = sy.make_stage2(tmp_path / "r")
    sy.edit_json(run / "summary.json", lambda s: s.update(asphericity=s["asphericity"] * 1.01))
    assert failed(cc.run_stage2(run)) == {"asphericity_final"}


def test_stage2_asphericity_from_vertices_fails(tmp_path):
    """The vertex-weighted variant is a different definition and must not pass for the centroid one."""
    run = sy.make_stage2(tmp_path / "r")
    m = meshio.read(_surface(run))
    r = np.linalg.norm(m.points - m.points.mean(axis=0), axis=1)
    sy.edit_json(run / "summary.json", lambda s: s.update(asphericity=float(((r - r.mean()) ** 2).mean() / r.mean() ** 2)))
    assert "asphericity_final" in failed(cc.run_stage2(run))


def test_stage2_defects_off_apexes_fail(tmp_path):
    run = sy.make_stage2(tmp_path / "r", defect_rot=sy.random_rotation(99))
    assert {"defects_at_apexes", "closer_to_icosahedron"} <= failed(cc.run_stage2(run))


def test_stage2_dual_shape_fails(tmp_path):
    """Bulges at the icosahedron's face centres instead of its vertices."""
    run = sy.make_stage2(tmp_path / "r", dual=True)
    assert failed(cc.run_stage2(run)) == {"defects_at_apexes", "closer_to_icosahedron"}


def test_stage2_defect_count_not_12_is_skipped(tmp_path):
    run = sy.make_stage2(tmp_path / "r")
    sy.edit_json(run / "summary.json", lambda s: s.update(defect_directions=s["defect_directions"][:4]))
    assert {r.name: r.ok for r in cc.run_stage2(run, ["icosahedral"])} == {"icosahedral": None}


def test_grid_convergence(tmp_path):
    fine = sy.make_stage2(tmp_path / "fine", h=0.25, subdivisions=4)
    coarse = sy.make_stage2(tmp_path / "coarse", h=0.5, subdivisions=3)
    other = sy.make_stage2(tmp_path / "other", h=0.5, subdivisions=3, blends=(0.0, 0.0, 0.0), scene_name="x")
    assert cc.grid_pairs([fine, coarse, other]) == [(fine, coarse)]
    assert cc.grid_convergence(fine, coarse).ok
    assert not cc.grid_convergence(fine, other).ok  # final shapes differ by ~0.9 > 0.5


# ---------------------------------------------------------------------------
# Entry points: pytest options and report.py, as `make verify` calls them
# ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def run_tree(stage1_fixture, tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    stage1_fixture.copy().write(root / "good" / "s1_a")
    f = stage1_fixture.copy()
    _wrong_coordination(f)
    f.write(root / "bad" / "s1_wrong")
    sy.make_stage2(root / "good" / "s2_fine", h=0.25)
    sy.make_stage2(root / "good" / "s2_coarse", h=0.5, subdivisions=3)
    return root


def _run(*args):
    return subprocess.run([sys.executable, *map(str, args)], capture_output=True, text=True, cwd=HERE.parent)


def test_pytest_entry_point(run_tree):
    ok = _run("-m", "pytest", HERE / "test_artifacts.py", "-q", "-rA",
              "--stage1-dir", run_tree / "good", "--stage2-dir", run_tree / "good")
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert "test_stage1[s1_a-coordination]" in ok.stdout and "test_grid_convergence[s2_fine~s2_coarse]" in ok.stdout
    bad = _run("-m", "pytest", HERE / "test_artifacts.py", "-q", "--stage1-dir", run_tree / "bad")
    assert bad.returncode == 1 and "delaunay_coordination" in bad.stdout
    empty = _run("-m", "pytest", HERE / "test_artifacts.py", "-q", "--stage1-dir", run_tree / "good" / "s2_fine")
    assert empty.returncode == 1 and "no run dir" in empty.stdout


def test_pytest_without_dirs_skips(run_tree):
    r = _run("-m", "pytest", HERE / "test_artifacts.py", "-q", "-rs")
    assert r.returncode == 0 and "no --stage1-dir given" in r.stdout and "passed" not in r.stdout


def test_report_entry_point(run_tree):
    good = _run(HERE / "report.py", run_tree / "good")
    assert good.returncode == 0, good.stdout
    assert "1 stage-one and 2 stage-two runs" in good.stdout and "grid_convergence" in good.stdout
    bad = _run(HERE / "report.py", run_tree)
    assert bad.returncode == 1 and "FAIL" in bad.stdout and "delaunay_coordination" in bad.stdout
    empty = _run(HERE / "report.py", run_tree / "nothing")
    assert empty.returncode == 2
