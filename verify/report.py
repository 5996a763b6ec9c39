"""Verification report for `make verify`.

    python verify/report.py DIR [DIR ...] [--allow-empty]

Walks each DIR recursively for stage-one runs (defects.json) and stage-two runs
(summary.json), runs every applicable check from capsid_checks, prints one
table (run, check, measured, bound, result) and exits 1 if any check fails,
2 if no run was found (unless --allow-empty), else 0.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import capsid_checks as cc  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Re-check capsid run artifacts independently.")
    ap.add_argument("dirs", nargs="+", type=Path, help="folders to search (recursively) for run dirs")
    ap.add_argument("--allow-empty", action="store_true", help="exit 0 when no run dir is found")
    args = ap.parse_args(argv)

    stage1, stage2, missing = [], [], []
    for d in args.dirs:
        if not d.is_dir():
            missing.append(d)
            continue
        stage1 += cc.find_runs(d, "stage1", recursive=True)
        stage2 += cc.find_runs(d, "stage2", recursive=True)
    stage1, stage2 = sorted(set(stage1)), sorted(set(stage2))

    def label(p: Path) -> str:
        rel = os.path.relpath(p)
        return str(p) if rel.startswith("..") else rel
    rows: list[tuple[str, cc.CheckResult]] = []
    for d in missing:
        rows.append((str(d), cc.CheckResult("dir_exists", "missing", "is a directory", False, f"{d} not found")))
    for run in stage1:
        rows += [(label(run), r) for r in cc.run_stage1(run)]
    for run in stage2:
        rows += [(label(run), r) for r in cc.run_stage2(run)]
    for fine, coarse in cc.grid_pairs(stage2):
        rows += [(f"{label(fine)} ~ {label(coarse)}", r)
                 for r in cc.guarded("grid_convergence", cc.grid_convergence, fine, coarse)]

    if not stage1 and not stage2:
        print(f"no stage-one (defects.json) or stage-two (summary.json) run found under: "
              f"{' '.join(map(str, args.dirs))}")
        if rows:
            print(cc.format_table(rows))
        return 0 if args.allow_empty and not missing else 2

    print(cc.format_table(rows))
    n_fail = sum(r.ok is False for _, r in rows)
    n_pass = sum(r.ok is True for _, r in rows)
    n_skip = sum(r.ok is None for _, r in rows)
    print(f"\n{len(stage1)} stage-one and {len(stage2)} stage-two runs: "
          f"{n_pass} passed, {n_fail} failed, {n_skip} skipped")
    return 1 if n_fail else 0


if __name__ == "__main__":
    sys.exit(main())
