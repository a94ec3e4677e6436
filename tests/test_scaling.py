"""Fast paths of the per-peer and per-target work (issue 14, large teams) against the code
they replace, bit for bit on random cases."""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.control import controller as C
from agent import core as AC
from common.motion import MotionLimits, WallMode, predict
from reference import motion_reference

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
    got = predict(states, n * dt, dt, MotionLimits(math.inf, math.inf, walls, BOUNDS))
    assert got.shape == (m, 4)
    np.testing.assert_array_equal(_bits(got), _bits(motion_reference.predict_walls(states, n, dt, walls, BOUNDS)))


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
            ref = predict(states[i], 5.0, 1.0, MotionLimits(math.inf, math.inf, walls, BOUNDS)) if met[i] else free[i]
            np.testing.assert_array_equal(_bits(got[i]), _bits(ref))
        assert np.all((got[:, :2] >= lo) & (got[:, :2] <= hi))


@lru_cache(maxsize=1)
def _core() -> AC.AgentCore:
    from common.config import Scenario

    return AC.new_core("uav_0", Scenario(seed=1))


def _held_reference(held: dict, fps: list, k: int, map_step: int) -> dict:
    """The held record after a step ``k`` that consolidates ``fps`` onto a map of ``map_step``:
    the footprints the step applies (after the map, or in the window and not held yet, each
    key once), added to the record one footprint at a time."""
    oldest = k - AC.HELD_WINDOW_STEPS
    new = {s: senders for s, senders in held.items() if s >= oldest}
    seen = set()
    # those after the map first, then the late ones (the order the step adds them in)
    for fp in [f for f in fps if f.step > map_step] + [f for f in fps if f.step <= map_step]:
        key = (fp.step, fp.sender)
        have = held.get(fp.step, frozenset())
        if key in seen or fp.step < oldest or (fp.step <= map_step and (have is AC.ALL_SENDERS or fp.sender in have)):
            continue
        seen.add(key)
        if new.get(fp.step, frozenset()) is not AC.ALL_SENDERS:
            new[fp.step] = new.get(fp.step, frozenset()) | {fp.sender}
    return new


@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_consolidated_held_record_is_the_per_footprint_union(data):
    from common.messages import Footprint, Header, Sense, Share, TrackTable

    core = _core()
    k = data.draw(st.integers(12, 20))
    steps = list(range(k - 12, k))
    held = {s: (AC.ALL_SENDERS if data.draw(st.booleans()) and s % 3 == 0 else
                frozenset(data.draw(st.lists(st.sampled_from(["uav_1", "uav_2", "uav_3"]), max_size=3))))
            for s in steps[:-1]}
    core = AC.replace(core, held=held, knowledge=AC.replace(core.knowledge, step=k - 2), step=k - 1)
    fps = [Footprint(f"uav_{a}", s, (0.0, 1000.0), (100.0, 75.0), 2.0, 0.02)
           for s, a in data.draw(st.lists(st.tuples(st.sampled_from(steps), st.integers(1, 6)), max_size=20))]
    # one peer's share of k - 1 carries them all again (its own footprint of k - 1 first)
    own = Footprint("uav_1", k - 1, (0.0, 1000.0), (100.0, 75.0), 2.0, 0.02)
    share = Share(Header("uav_1", k - 1, float(k - 1)), core.knowledge.region, np.array([0.0, 1000.0, 0.0, 0.0]),
                  np.zeros(2), own, (), TrackTable.empty(), k - 2, "", np.zeros((10, 16)), 0.0,
                  extra_footprints=tuple(fps))
    sense = Sense(Header("world", k, float(k)), "uav_0", np.array([0.0, 1000.0, 0.0, 0.0]),
                  Footprint("uav_0", k, (0.0, 1000.0), (100.0, 75.0), 2.0, 0.02), (), ())
    after, _ = AC.core_step(core, sense, [share])
    ref = _held_reference(held, [own, *fps], k, k - 2)
    assert after.held == ref and list(after.held) == list(ref)
