"""Fast paths of the per-peer and per-target work (issue 14, large teams) against the code
they replace, bit for bit on random cases."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.control import controller as C
from agent import core as AC
from common.motion import WallMode

BOUNDS = (-1200.0, 1200.0, 250.0, 1750.0)


def _bits(a: np.ndarray) -> np.ndarray:
    # the bit patterns: -0.0 and 0.0 differ, NaN equals itself
    return np.ascontiguousarray(a, dtype=np.float64).view(np.int64)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1), m=st.integers(0, 40), n=st.integers(0, 14),
       dt=st.sampled_from([1.0, 0.1, 0.37, 1.0 / 3.0]), walls=st.sampled_from([WallMode.BOUNCE, WallMode.STOP]))
def test_batched_wall_prediction_is_motion_predict_row_by_row(seed, m, n, dt, walls):
    rng = np.random.default_rng(seed)
    # positions inside, on and outside the walls; speeds up to a wall crossing per step
    states = np.column_stack([rng.uniform(-1500.0, 1500.0, m), rng.uniform(0.0, 2000.0, m),
                              rng.normal(scale=60.0, size=(m, 2))])
    if m:
        states[0, :2] = (BOUNDS[0], BOUNDS[3])
        states[-1, 2:] = (-0.0, 0.0)
    got = C._predict_walls(states, n, dt, walls, BOUNDS)
    assert got.shape == (m, 4)
    np.testing.assert_array_equal(_bits(got), _bits(C._predict_walls_naive(states, n, dt, walls, BOUNDS)))


def test_predict_states_redoes_only_the_rows_that_meet_a_wall():
    rng = np.random.default_rng(5)
    states = np.column_stack([rng.uniform(-1500.0, 1500.0, 50), rng.uniform(0.0, 2000.0, 50),
                              rng.normal(scale=30.0, size=(50, 2))])
    fn, _ = C.propagation(1.0, 5, 0.0)
    for walls in (WallMode.BOUNCE, WallMode.STOP):
        got = C.predict_states(states, 5, 1.0, walls, BOUNDS)
        free = states @ fn.T
        lo, hi = np.array(BOUNDS[0::2]), np.array(BOUNDS[1::2])
        met = ((free[:, :2] < lo) | (free[:, :2] > hi) | (states[:, :2] < lo) | (states[:, :2] > hi)).any(axis=1)
        assert 0 < met.sum() < 50
        for i in range(50):
            ref = C.predict(states[i], 5.0, 1.0, C._free_limits(walls, BOUNDS)) if met[i] else free[i]
            np.testing.assert_array_equal(_bits(got[i]), _bits(ref))
        assert np.all((got[:, :2] >= lo) & (got[:, :2] <= hi))


@lru_cache(maxsize=1)
def _core() -> AC.AgentCore:
    from common.config import Scenario

    return AC.new_core("uav_0", Scenario(seed=1))


def _held_reference(held: dict, keys: list, oldest: int) -> dict:
    # the per-footprint union _consolidate did before (one new frozenset per footprint)
    new = {s: senders for s, senders in held.items() if s >= oldest}
    for s, sender in keys:
        if new.get(s, frozenset()) is not AC.ALL_SENDERS:
            new[s] = new.get(s, frozenset()) | {sender}
    return new


@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_consolidated_held_record_is_the_per_footprint_union(data):
    from common.messages import Footprint

    core = _core()
    k = data.draw(st.integers(12, 20))
    steps = list(range(k - 12, k))
    held = {s: (AC.ALL_SENDERS if data.draw(st.booleans()) and s % 3 == 0 else
                frozenset(data.draw(st.lists(st.sampled_from(["uav_1", "uav_2", "uav_3"]), max_size=3))))
            for s in steps[:-1]}
    kmap = AC.replace(core.knowledge, step=k - 2)
    core = AC.replace(core, held=held, knowledge=kmap)
    fps = [Footprint(f"uav_{a}", s, (0.0, 1000.0), (100.0, 75.0), 2.0, 0.02)
           for s, a in data.draw(st.lists(st.tuples(st.sampled_from(steps), st.integers(1, 6)), max_size=20))]
    _, new_held, applied, *_ = AC._consolidate(core, kmap, fps, k)
    ref = _held_reference(held, [(fp.step, fp.sender) for fp in applied], k - AC.HELD_WINDOW_STEPS)
    assert new_held == ref and list(new_held) == list(ref)
