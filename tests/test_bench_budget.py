"""`make bench` is sized in one place: every benchmarks/bench_*.py section has a quick-run budget
in benchmarks/run.py, the budgets fit the run's 12 minutes, and a simulated scene that several
sections ask for is made once."""

from __future__ import annotations

from pathlib import Path

from benchmarks import run

BENCH = Path(run.__file__).parent


def test_every_section_has_a_quick_budget_and_they_fit_ten_minutes():
    sections = sorted(p.stem for p in BENCH.glob("bench_*.py"))
    assert sections
    missing = [s for s in sections if s not in run.QUICK_BUDGET_S]
    assert not missing, f"give these a quick budget in benchmarks/run.py: {missing}"
    assert sum(run.QUICK_BUDGET_S.values()) <= run.QUICK_TOTAL_S
    for section, sizes in run.QUICK.items():
        assert section in run.QUICK_BUDGET_S, section
        for key, value in sizes.items():
            assert run.quick_size(section, key, None) == value
    assert run.quick_size("bench_nothing", "seconds", 7.5) == 7.5


def test_a_scene_is_simulated_once_per_set_of_arguments():
    run._SIMULATED.clear()
    try:
        a = run.simulated("walk", seed=1, seconds=0.5, depth=False)
        b = run.simulated("walk", depth=False, seconds=0.5, seed=1)
        c = run.simulated("walk", seed=2, seconds=0.5, depth=False)
        assert a is b and c is not a
        assert len(a.truth) == 15 and a.sensor_ids == c.sensor_ids
    finally:
        run._SIMULATED.clear()
