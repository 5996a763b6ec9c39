"""`capsid scars` (the Rust scar analysis) against verify/scars.py, on each stage-two run.

Run as: python -m pytest verify -q --stage2-dir DIR. The binary is $CAPSID_BIN, else
target/release/capsid of this checkout; a missing binary fails the test.
"""

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import ConvexHull

import scars as py

ROOT = Path(__file__).resolve().parent.parent


def _rust_scars(summary):
    exe = Path(os.environ.get("CAPSID_BIN", ROOT / "target" / "release" / "capsid"))
    if not exe.exists():
        pytest.fail(f"{exe} not found: build it (cargo build --release) or set CAPSID_BIN")
    out = subprocess.run([str(exe), "scars", str(summary)], capture_output=True, text=True)
    if out.returncode != 0:
        pytest.fail(f"capsid scars {summary} failed: {out.stderr}")
    return json.loads(out.stdout)


def _write_summary(tmp_path, points, coordination):
    parts = [{"position": list(map(float, p)), "coordination": int(c), "g": 0.0}
             for p, c in zip(points, coordination)]
    p = tmp_path / "summary.json"
    p.write_text(json.dumps({"final_particles": parts}))
    return p


def _icosahedron():
    t = (1 + 5 ** 0.5) / 2
    v = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t),
         (0, -1, -t), (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    return np.array(v, dtype=float)


def test_python_scars_of_an_icosahedron(tmp_path):
    # All twelve are five-fold and neighbours of five others: one scar of charge 12.
    n, comps = py.scars(_write_summary(tmp_path, _icosahedron() * 3 + 1, [5] * 12))
    assert comps == [list(range(12))]
    assert int(np.sum(6 - n)) == 12


def test_python_scars_refuse_a_wrong_coordination(tmp_path):
    with pytest.raises(SystemExit, match="differ from the recorded coordination"):
        py.scars(_write_summary(tmp_path, _icosahedron(), [5] * 11 + [6]))


def _compare(summary):
    n, nbrs = py.neighbours(summary)
    comps = py.components(n, nbrs)
    rust = _rust_scars(summary)
    assert rust["particles"] == len(n)
    assert rust["defects"] == int(np.sum(n != 6))
    assert rust["total_charge"] == int(np.sum(6 - n)) == 12
    assert sorted(s["particles"] for s in rust["scars"]) == sorted(comps)
    for s in rust["scars"]:
        c = np.array(s["particles"])
        assert s["five_fold"] == int(np.sum(n[c] == 5))
        assert s["seven_fold"] == int(np.sum(n[c] == 7))
        assert s["other"] == len(c) - s["five_fold"] - s["seven_fold"]
        assert s["charge"] == int(np.sum(6 - n[c]))
        want = sorted([i, j] for i in s["particles"] for j in nbrs[i] if i < j and n[j] != 6)
        assert s["links"] == want
    lengths = [len(s["particles"]) for s in rust["scars"]]
    assert lengths == sorted(lengths, reverse=True)
    return comps


def test_rust_and_python_scars_agree(stage2_run):
    if not isinstance(stage2_run, Path):  # conftest's NoRuns: a DIR that held no run
        pytest.fail(f"no run dir (holding {stage2_run.marker}) in {stage2_run.path}")
    comps = _compare(stage2_run / "summary.json")
    print(f"{stage2_run.name}: {len(comps)} scars, lengths {sorted(map(len, comps), reverse=True)}")


@pytest.mark.parametrize("n_points", [60, 300])
def test_rust_and_python_scars_agree_on_random_spheres(stage2_run, tmp_path, n_points):
    # The small test runs have isolated pentamers only; seeded random points on a sphere give
    # 4- to 8-fold particles in long chains. The run's summary.json is the template.
    if not isinstance(stage2_run, Path):
        pytest.fail(f"no run dir (holding {stage2_run.marker}) in {stage2_run.path}")
    s = json.load(open(stage2_run / "summary.json"))
    x = np.random.default_rng(n_points).normal(size=(n_points, 3))
    x = 20 * x / np.linalg.norm(x, axis=1)[:, None] + [1.0, -2.0, 0.5]
    hull = ConvexHull(x - x.mean(axis=0))
    deg = [set() for _ in x]
    for a, b, c in hull.simplices:
        for i, j in ((a, b), (b, c), (c, a)):
            deg[i].add(j)
            deg[j].add(i)
    s["final_particles"] = [{"position": list(map(float, p)), "coordination": len(d), "g": 0.0}
                            for p, d in zip(x, deg)]
    summary = tmp_path / "summary.json"
    summary.write_text(json.dumps(s))
    comps = _compare(summary)
    assert max(map(len, comps)) > 3, "random points should give chains"
