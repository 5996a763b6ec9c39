"""Grain-boundary scars of a stage-two run: the defects (coordination != 6) of
`summary.json`'s final particles, grouped into connected chains along the edges of the
Delaunay triangulation of their directions from the centroid (the convex hull of the unit
vectors, as capsid counts coordination). Prints one line per scar: its particles, five- and
seven-fold counts and charge sum(6 - n); an isolated five-fold particle is a scar of length 1.
An independent check of `capsid scars` (verify/test_scars.py compares the two).

    python verify/scars.py data/fig7/fig7_3/summary.json
"""

import json
import sys

import numpy as np
from scipy.spatial import ConvexHull


def neighbours(summary_path):
    """Recorded coordination and hull neighbour sets of the final particles."""
    s = json.load(open(summary_path))
    parts = s["final_particles"]
    x = np.array([p["position"] for p in parts], dtype=float)
    n = np.array([p["coordination"] for p in parts])
    d = x - x.mean(axis=0)
    d /= np.linalg.norm(d, axis=1)[:, None]
    hull = ConvexHull(d)
    nbrs = [set() for _ in parts]
    for a, b, c in hull.simplices:
        for i, j in ((a, b), (b, c), (c, a)):
            nbrs[i].add(int(j))
            nbrs[j].add(int(i))
    # The hull's degrees are the coordination numbers capsid reports.
    deg = np.array([len(v) for v in nbrs])
    if not np.array_equal(deg, n):
        raise SystemExit(f"{summary_path}: hull degrees differ from the recorded coordination")
    return n, nbrs


def components(n, nbrs):
    """Connected components of the defects (n != 6) along `nbrs`, each a sorted index list."""
    defect = n != 6
    seen = np.zeros(len(n), dtype=bool)
    out = []
    for i in np.flatnonzero(defect):
        if seen[i]:
            continue
        stack, comp = [i], []
        seen[i] = True
        while stack:
            k = stack.pop()
            comp.append(int(k))
            for j in nbrs[k]:
                if defect[j] and not seen[j]:
                    seen[j] = True
                    stack.append(j)
        out.append(sorted(comp))
    return out


def scars(summary_path):
    n, nbrs = neighbours(summary_path)
    return n, components(n, nbrs)


def main():
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    n, comps = scars(sys.argv[1])
    comps.sort(key=len, reverse=True)
    for c in comps:
        five = int(np.sum(n[c] == 5))
        seven = int(np.sum(n[c] == 7))
        other = len(c) - five - seven
        charge = int(np.sum(6 - n[c]))
        print(f"scar of {len(c)}: {five} five-fold, {seven} seven-fold, {other} other, charge {charge}")
    total = int(np.sum(6 - n))
    print(f"{len(comps)} scars; total charge {total} (Euler: 12)")


if __name__ == "__main__":
    main()
