"""pytest options --stage1-dir / --stage2-dir and per-run parametrisation.

Each DIR is a run dir (holding defects.json or summary.json) or a folder whose
subfolders are run dirs.  With no DIR the artifact tests are skipped; a DIR
holding no run fails, so a typo cannot pass silently.
"""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))  # import capsid_checks under any rootdir

import capsid_checks as cc  # noqa: E402

KINDS = {"stage1_run": ("--stage1-dir", "stage1", "defects.json"),
         "stage2_run": ("--stage2-dir", "stage2", "summary.json")}


def pytest_addoption(parser):
    g = parser.getgroup("capsid", "capsid artifact verification")
    g.addoption("--stage1-dir", action="append", default=[], metavar="DIR",
                help="stage-one run dir, or a folder of them (repeatable)")
    g.addoption("--stage2-dir", action="append", default=[], metavar="DIR",
                help="stage-two run dir, or a folder of them (repeatable)")


class NoRuns:
    """Stands in for a given DIR that holds no run, so its test fails with the reason."""

    def __init__(self, path, marker):
        self.path, self.marker = Path(path), marker


def _unique_ids(paths):
    names = [p.name for p in paths]
    return [p.name if names.count(p.name) == 1 else str(p) for p in paths]


def _runs(config, fixture):
    opt, kind, marker = KINDS[fixture]
    found, empty = [], []
    for d in config.getoption(opt):
        runs = cc.find_runs(d, kind)
        found += runs
        if not runs:
            empty.append(NoRuns(d, marker))
    return opt, found, empty


def pytest_generate_tests(metafunc):
    for fixture, (opt, kind, _) in KINDS.items():
        if fixture not in metafunc.fixturenames:
            continue
        _, found, empty = _runs(metafunc.config, fixture)
        params = [pytest.param(p, id=i) for p, i in zip(found, _unique_ids(found))]
        params += [pytest.param(e, id=f"no-run-in-{e.path.name}") for e in empty]
        if not params:
            params = [pytest.param(None, id="none", marks=pytest.mark.skip(
                reason=f"no {opt} given: pass {opt} DIR to check {kind} artifacts"))]
        metafunc.parametrize(fixture, params)

    if "stage2_pair" in metafunc.fixturenames:
        _, found, _ = _runs(metafunc.config, "stage2_run")
        pairs = cc.grid_pairs(found)
        params = [pytest.param(p, id=f"{p[0].name}~{p[1].name}") for p in pairs]
        if not params:
            why = ("no --stage2-dir given" if not metafunc.config.getoption("--stage2-dir")
                   else "no two stage-two runs of one scene with grid spacings h and 2h")
            params = [pytest.param(None, id="none", marks=pytest.mark.skip(reason=why))]
        metafunc.parametrize("stage2_pair", params)
