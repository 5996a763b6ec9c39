"""Height of a stage-two run's final particles on its final surface, by coordination.

For each particle of `summary.json`'s `final_particles`: the radius of the last surface (VTU)
along the particle's direction from the surface's area centroid (the triangle whose centroid
direction is closest), minus the surface's area-weighted mean radius. Prints, per coordination,
the count and the mean, min and max of that deviation (length units). Used for the Fig 7.4 claim
that VBS puts the 4-fold particles higher than the 5-fold ones (docs/results.md).

    .venv/bin/python verify/radius_by_coordination.py data/fig7/fig7_4
"""

import json
import sys
from pathlib import Path

import meshio
import numpy as np


def deviations(run: Path) -> dict[int, np.ndarray]:
    summary = json.loads((run / "summary.json").read_text())
    mesh = meshio.read(run / summary["surfaces"][-1]["file"])
    tri = mesh.cells_dict["triangle"]
    a, b, c = (mesh.points[tri[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    cen = (a + b + c) / 3.0
    centroid = (area[:, None] * cen).sum(0) / area.sum()
    r = np.linalg.norm(cen - centroid, axis=1)
    rbar = (area * r).sum() / area.sum()
    dirs = (cen - centroid) / r[:, None]
    out: dict[int, list[float]] = {}
    for p in summary["final_particles"]:
        x = np.asarray(p["position"]) - centroid
        k = int(np.argmax(dirs @ (x / np.linalg.norm(x))))
        out.setdefault(p["coordination"], []).append(r[k] - rbar)
    return {k: np.asarray(v) for k, v in sorted(out.items())}


def main() -> None:
    if len(sys.argv) != 2:
        sys.exit("usage: radius_by_coordination.py <stage-two run directory>")
    for k, d in deviations(Path(sys.argv[1])).items():
        print(f"{k}-fold: {len(d)} particles, mean {d.mean():+.3f}, min {d.min():+.3f}, max {d.max():+.3f}")


if __name__ == "__main__":
    main()
