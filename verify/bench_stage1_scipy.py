"""A fair SciPy baseline for stage one's stabilised step (`make bench`).

For each stage-one run directory given, reads `mesh.vtu` (the mesh capsid ran on and its final
rho), builds the same P1 cotangent stiffness K and lumped mass m, the stabilised scheme's constant
matrix A = M + tau (s K - 2 K M^-1 K + K M^-1 K M^-1 K), s = 1 - eps + S, factorises it once with
`scipy.sparse.linalg.splu` in symmetric mode (what a careful SciPy user does), and times the step capsid takes:

    rhs = M rho - tau K (rho^3 - S rho);  rho* = A^-1 rhs
    nu = -M^-1 K rho*,  mu = (1 - eps) rho* + S (rho* - rho) + rho^3 + 2 nu - M^-1 K nu
    rho <- rho - tau M^-1 K mu

capsid solves with A by partial fractions of its cubic (A^-1 = sum_i w_i (K - r_i M)^-1, one real
and one complex root, see src/pfc.rs). The same algorithm is timed in SciPy too: `splu` once of
K - r1 M (real) and of K - r2 M (complex), same ordering options. It prints one Markdown row per
run with capsid's time per step (from the JSON the Rust bench writes) beside both SciPy steps and
the ratios. Parameters are read from the run's `defects.json`.

usage: bench_stage1_scipy.py CAPSID_TIMES.json RUN_DIR [RUN_DIR ...]
"""

import json
import sys
import time
from pathlib import Path

import meshio
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla


def cotangent_stiffness(points, tris):
    """K_ij = -(cot a_ij + cot b_ij)/2 off the diagonal, rows summing to zero; lumped m_i = sum A_T/3."""
    n = len(points)
    rows, cols, vals = [], [], []
    mass = np.zeros(n)
    p = points[tris]  # (T, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    for k in range(3):
        mass += np.bincount(tris[:, k], weights=area / 3.0, minlength=n)
    for k in range(3):
        i, j, o = tris[:, (k + 1) % 3], tris[:, (k + 2) % 3], tris[:, k]
        u, v = points[i] - points[o], points[j] - points[o]
        cot = np.einsum("ij,ij->i", u, v) / np.linalg.norm(np.cross(u, v), axis=1)
        w = 0.5 * cot
        rows += [i, j, i, j]
        cols += [j, i, i, j]
        vals += [-w, -w, w, w]
    K = sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    )
    return K, mass


def bench(run_dir, steps):
    art = json.loads((run_dir / "defects.json").read_text())
    scene = art["scene"]
    eps, S, tau = scene["epsilon"], scene["stabilization"], scene["tau"]
    mesh = meshio.read(run_dir / art["mesh"]["file"])
    tris = mesh.cells_dict["triangle"]
    K, m = cotangent_stiffness(mesh.points, tris)
    rho = np.array(mesh.point_data["rho"], dtype=float)
    s = 1.0 - eps + S
    minv = sp.diags(1.0 / m)
    t0 = time.perf_counter()
    KMK = K @ minv @ K
    A = sp.diags(m) + tau * (s * K - 2.0 * KMK + KMK @ minv @ K)
    # A is SPD: a symmetric minimum-degree ordering and no pivoting, the best of SuperLU's options
    # here (COLAMD, splu's default, gives 1.6x the fill and 2x the solve time at 24012 vertices).
    lu = spla.splu(
        A.tocsc(),
        permc_spec="MMD_AT_PLUS_A",
        diag_pivot_thresh=0.0,
        options=dict(SymmetricMode=True),
    )
    setup = time.perf_counter() - t0

    # Partial fractions: p(x) = tau x^3 - 2 tau x^2 + s tau x + 1 = tau prod (x - r_i),
    # A^-1 = sum_i (K - r_i M)^-1 / p'(r_i); one real root, one complex pair (s >= 1).
    roots = np.roots([tau, -2.0 * tau, s * tau, 1.0])
    r1 = roots[np.argmin(np.abs(roots.imag))].real
    r2 = roots[np.argmax(roots.imag)]
    dp = lambda z: tau * (3 * z * z - 4 * z + s)
    w1, w2 = 1.0 / dp(r1), 1.0 / dp(r2)
    opts = dict(permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))
    lu1 = spla.splu((K - r1 * sp.diags(m)).tocsc(), **opts)
    lu2 = spla.splu((K.astype(complex) - r2 * sp.diags(m)).tocsc(), **opts)

    def solve_a(rhs):
        return lu.solve(rhs)

    def solve_pf(rhs):
        return w1 * lu1.solve(rhs) + 2.0 * (w2 * lu2.solve(rhs.astype(complex))).real

    def step(rho, solve):
        rhs = m * rho - tau * (K @ (rho**3 - S * rho))
        new = solve(rhs)
        nu = -(K @ new) / m
        mu = (1 - eps) * new + S * (new - rho) + rho**3 + 2 * nu - (K @ nu) / m
        return rho - tau * (K @ mu) / m

    rhs = m * rho - tau * (K @ (rho**3 - S * rho))
    a, b = solve_a(rhs), solve_pf(rhs)
    pf_diff = np.abs(a - b).max() / np.abs(a).max()
    times = {}
    for name, solve in (("A", solve_a), ("pf", solve_pf)):
        r = step(rho, solve)  # warm-up
        t1 = time.perf_counter()
        for _ in range(steps):
            r = step(r, solve)
        times[name] = (time.perf_counter() - t1) / steps
    return len(m), setup, times, lu.L.nnz, lu1.L.nnz + lu2.L.nnz, pf_diff


def main(argv):
    if len(argv) < 3:
        print(__doc__)
        return 2
    capsid = json.loads(Path(argv[1]).read_text())
    print(
        "| run | vertices | capsid per step [ms] | SciPy splu(A) once, per step [ms] | SciPy setup [s] "
        "| nnz(L) of A | capsid speed-up | SciPy partial fractions, per step [ms] | nnz(L) of both "
        "| capsid speed-up | pf vs A (rel.) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for d in argv[2:]:
        run = Path(d)
        c = capsid[run.name]
        n, setup, dt, nnz_l, nnz_pf, pf_diff = bench(run, 50 if c["vertices"] > 10000 else 200)
        if n != c["vertices"]:
            raise SystemExit(f"{run}: {n} vertices in mesh.vtu, capsid timed {c['vertices']}")
        cs = c["per_step_s"]
        print(
            f"| {c['label']} | {n} | {cs * 1e3:.2f} | {dt['A'] * 1e3:.2f} | {setup:.2f} | "
            f"{nnz_l / 1e6:.1f} M | {dt['A'] / cs:.1f}x | {dt['pf'] * 1e3:.2f} | {nnz_pf / 1e6:.2f} M | "
            f"{dt['pf'] / cs:.1f}x | {pf_diff:.0e} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
