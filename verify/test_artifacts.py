"""Checks of real run artifacts, one test per (run dir, check group).

Run as: python -m pytest verify -q --stage1-dir DIR [--stage2-dir DIR ...]
Measured values and bounds are printed (see them with -rA) and form the
failure message.
"""

from functools import lru_cache
from pathlib import Path

import pytest

import capsid_checks as cc


@lru_cache(maxsize=None)
def _stage1(path: Path) -> cc.Stage1Run:
    return cc.Stage1Run(path)


@lru_cache(maxsize=None)
def _stage2(path: Path) -> cc.Stage2Run:
    return cc.Stage2Run(path)


def _require_run(run):
    if not isinstance(run, Path):  # conftest's NoRuns: a DIR that held no run
        pytest.fail(f"no run dir (holding {run.marker}) in {run.path} or its subfolders")


def _assert_results(run_name: str, results: list[cc.CheckResult]) -> None:
    table = cc.format_table([(run_name, r) for r in results])
    print(table)
    if all(r.ok is None for r in results):
        pytest.skip("; ".join(r.detail for r in results))
    if any(r.ok is False for r in results):
        pytest.fail("\n" + table, pytrace=False)


@pytest.mark.parametrize("group", list(cc.STAGE1_GROUPS))
def test_stage1(stage1_run, group):
    _require_run(stage1_run)
    run = _stage1(stage1_run)
    _assert_results(run.name, cc.guarded(group, cc.STAGE1_GROUPS[group], run))


@pytest.mark.parametrize("group", list(cc.STAGE2_GROUPS))
def test_stage2(stage2_run, group):
    _require_run(stage2_run)
    run = _stage2(stage2_run)
    _assert_results(run.name, cc.guarded(group, cc.STAGE2_GROUPS[group], run))


def test_grid_convergence(stage2_pair):
    fine, coarse = stage2_pair
    _assert_results(f"{fine.name}~{coarse.name}", cc.guarded("grid_convergence", cc.grid_convergence, fine, coarse))
