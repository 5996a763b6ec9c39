"""Whether two stage-two output folders hold the same results, timings aside.

Used to check that a change meant to be bitwise (a faster loop, a different storage) leaves a
run's results alone: every JSON file is compared value by value, keys naming a timing or the
peak memory left out (`wall_time_s`, `seconds_per_step`, `peak_memory_mb`, ...); every other
file (.vtu, .pvd) byte for byte; logs are skipped. Prints each difference and exits 1 if any.

usage: same_outputs.py DIR_A DIR_B
"""
import filecmp
import json
import os
import sys

# Keys holding run-dependent measurements, not results.
SKIP = ("wall", "timing", "seconds", "elapsed", "memory")


def strip(v):
    if isinstance(v, dict):
        return {k: strip(x) for k, x in v.items() if not any(s in k.lower() for s in SKIP)}
    if isinstance(v, list):
        return [strip(x) for x in v]
    return v


def diff(u, v, path):
    """Number of differing leaves of u and v; prints each."""
    if type(u) is not type(v):
        print(f"  {path}: type {type(u).__name__} against {type(v).__name__}")
        return 1
    if isinstance(u, dict):
        n = 0
        for k in sorted(set(u) | set(v)):
            if k not in u or k not in v:
                print(f"  {path}/{k}: only in one")
                n += 1
            else:
                n += diff(u[k], v[k], f"{path}/{k}")
        return n
    if isinstance(u, list):
        if len(u) != len(v):
            print(f"  {path}: length {len(u)} against {len(v)}")
            return 1
        return sum(diff(x, y, f"{path}[{i}]") for i, (x, y) in enumerate(zip(u, v)))
    if u != v:
        print(f"  {path}: {u!r} against {v!r}")
        return 1
    return 0


def main(a, b):
    names = set()
    for d in (a, b):
        for root, _, files in os.walk(d):
            names |= {os.path.relpath(os.path.join(root, f), d) for f in files}
    bad = 0
    for rel in sorted(names):
        if rel.endswith(".log"):
            continue
        pa, pb = os.path.join(a, rel), os.path.join(b, rel)
        if not (os.path.exists(pa) and os.path.exists(pb)):
            print(f"{rel}: only in one folder")
            bad += 1
        elif rel.endswith(".json"):
            with open(pa) as fa, open(pb) as fb:
                bad += diff(strip(json.load(fa)), strip(json.load(fb)), rel) > 0
        elif not filecmp.cmp(pa, pb, shallow=False):
            print(f"{rel}: bytes differ")
            bad += 1
    print(f"{len(names)} files, {bad} differ")
    return 1 if bad else 0


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    sys.exit(main(sys.argv[1], sys.argv[2]))
