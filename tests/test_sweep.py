"""The Monte Carlo sweep: grid parsing, batch ≡ split ≡ single runs, Dask ≡ local."""

from __future__ import annotations

import numpy as np
import pytest

from companion.core.params import ParameterError
from sitl import sweep

SHORT_S = 8.0   # a cut of the 150 s course: the tests check equality, not the paper's numbers


def test_default_grid_is_the_papers_1323_runs():
    runs = sweep.grid_runs(sweep.DEFAULT_GRID, 3, seed=0)
    assert len(runs) == 21 * 21 * 3
    assert {r.mass_kg for r in runs} == set(map(float, range(5, 26)))
    assert {r.damping_n_s_m for r in runs} == set(map(float, range(5, 26)))
    assert [r.seed for r in runs] == list(range(1323))


@pytest.mark.parametrize("bad", ["m_v", "m_v=5:1:1", "m_v=5:25:0", "x=1:2:1", "c_v=-1,2",
                                 "m_v=a:b:c"])
def test_bad_grid_axis_is_refused(bad):
    with pytest.raises(ParameterError):
        sweep.grid_runs([bad], 1, 0)


def _rows_equal(a, b, atol=1e-9):
    assert [r["run"] for r in a] == [r["run"] for r in b]
    for ra, rb in zip(a, b, strict=True):
        for k in ("rms_m", "sync_index"):
            assert abs(ra[k] - rb[k]) <= atol, (ra, rb)


@pytest.fixture(scope="module")
def small():
    runs = sweep.grid_runs(["m_v=5,20", "c_v=5,20"], 2, seed=7)
    return runs, sweep.run_sweep(runs, workers=1, chunks=1, duration_s=SHORT_S)


def test_batch_equals_split_and_single_runs(small):
    runs, whole = small
    split = sweep.run_sweep(runs, workers=1, chunks=3, duration_s=SHORT_S)   # sequential chunks
    _rows_equal(whole, split, atol=0.0)
    for r in (runs[0], runs[5]):
        single = sweep.run_chunk("obstacle-course", {}, [r], duration_s=SHORT_S)
        _rows_equal([whole[r.run]], single)
    assert len({round(r["rms_m"], 9) for r in whole}) > 1   # the parameters matter


@pytest.mark.e2e
@pytest.mark.timeout(240)
def test_dask_cluster_gives_the_same_table(small):
    distributed = pytest.importorskip("dask.distributed")
    runs, whole = small
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        rows = sweep.run_sweep(runs, scheduler=cluster.scheduler_address, chunks=2,
                               duration_s=SHORT_S)
    _rows_equal(whole, rows, atol=0.0)


def test_feasible_region_connectivity():
    rms = np.array([[1.0, 1.1, 3.0], [3.0, 1.2, 3.0], [3.0, 3.0, 1.05]])
    mask, region = sweep.feasible_region(rms)
    assert mask.sum() == 4 and region.sum() == 3 and not region[2, 2]


def test_sweep_benchmark_runs_and_writes_its_numbers(tmp_path):
    """tools/bench/bench_sweep.py on a tiny grid: it runs, spot-checks, and writes its file."""
    import json
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from tools.bench import bench_sweep

    out = tmp_path / "sweep.json"
    assert bench_sweep.main(["--workers", "1", "--grid", "m_v=5", "c_v=5,10", "--repeats", "1",
                             "--spot-checks", "2", "--duration", "2", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["runs"] == 2 and doc["spot_check_max_abs_diff"] <= 1e-9
    assert doc["speedup_vs_scalar"] > 0 and doc["physics_speedup_vs_scalar"] > 1
