"""Receiver-side link fault model (common/faults.py)."""

import math

import pytest

from common.faults import (LinkFaults, LinkParams, MAX_DELAY_STEPS, ModelError, Partition, apply_change,
                           burst_lost, burst_params, burst_state, burst_stationary_bad, check_param, delay_of,
                           delivered, in_range, loss_of, model_params, params_of, parse_link, partitioned,
                           reception_probability, within_bandwidth)
from common.messages import FaultChange, Header
from common.rng import uniform_of


def test_decision_is_the_documented_uniform():
    f = LinkFaults(loss=0.5)
    for step in range(200):
        u = uniform_of(7, "loss", "a", "b", step)
        assert delivered(f, 7, "a", "b", step) == (not u < 0.5)


def test_deterministic_and_independent_of_order():
    f = LinkFaults(loss=0.4)
    events = [(s, r, k) for s in ("a", "b", "c") for r in ("a", "b", "c") for k in range(50)]
    forward = {e: delivered(f, 11, *e) for e in events}
    backward = {e: delivered(f, 11, *e) for e in reversed(events)}
    assert forward == backward
    # interleaving other decisions (another seed, other links) changes nothing
    mixed = {}
    for e in events:
        delivered(f, 12, e[1], e[0], e[2] + 1)
        mixed[e] = delivered(f, 11, *e)
    assert mixed == forward


def test_seed_sender_receiver_and_step_all_matter():
    f = LinkFaults(loss=0.5)
    base = [delivered(f, 1, "a", "b", k) for k in range(200)]
    assert base != [delivered(f, 2, "a", "b", k) for k in range(200)]
    assert base != [delivered(f, 1, "c", "b", k) for k in range(200)]
    assert base != [delivered(f, 1, "a", "c", k) for k in range(200)]
    assert base != [delivered(f, 1, "a", "b", k + 1) for k in range(200)]


def test_loss_zero_delivers_all_and_one_none():
    zero, one = LinkFaults(loss=0.0), LinkFaults(loss=1.0)
    pairs = [(s, r) for s in ("u0", "u1", "u2") for r in ("u0", "u1", "u2") if s != r]
    assert all(delivered(zero, 3, s, r, k) for s, r in pairs for k in range(300))
    assert not any(delivered(one, 3, s, r, k) for s, r in pairs for k in range(300))


def test_own_messages_never_dropped():
    f = LinkFaults(loss=1.0, links={"*>*": 1.0})
    assert loss_of(f, "a", "a") == 0.0
    assert all(delivered(f, 5, "a", "a", k) for k in range(50))


def test_loss_rate_within_binomial_band():
    n, p = 20000, 0.3
    f = LinkFaults(loss=p)
    senders = [f"uav_{i}" for i in range(10)]
    dropped = sum(not delivered(f, 42, senders[k % 10], "uav_x", k // 10) for k in range(n))
    sigma = math.sqrt(n * p * (1 - p))
    assert abs(dropped - n * p) < 4 * sigma


def test_wildcard_overrides_most_specific_wins():
    f = LinkFaults(loss=0.1, links={"*>*": 0.2, "*>b": 0.3, "a>*": 0.4, "a>b": 0.5})
    assert loss_of(f, "a", "b") == 0.5
    assert loss_of(f, "a", "c") == 0.4
    assert loss_of(f, "c", "b") == 0.3
    assert loss_of(f, "c", "d") == 0.2
    assert loss_of(LinkFaults(loss=0.1, links={"a>b": 1.0}), "c", "d") == 0.1


def test_override_cuts_one_direction_only():
    f = LinkFaults(loss=0.0, links={"a>b": 1.0})
    assert not any(delivered(f, 9, "a", "b", k) for k in range(100))
    assert all(delivered(f, 9, "b", "a", k) for k in range(100))
    assert all(delivered(f, 9, "a", "c", k) for k in range(100))


def test_apply_change_replaces_loss_and_merges_links():
    f = LinkFaults(loss=0.1, links={"a>b": 0.5, "c>*": 0.7})
    h = Header(sender="launcher", step=10, t_s=10.0)
    g = apply_change(f, FaultChange(header=h, loss=0.3, links={"a>b": 0.0, "*>d": 1.0}))
    assert g.loss == 0.3
    assert dict(g.links) == {"a>b": 0.0, "c>*": 0.7, "*>d": 1.0}
    assert f.loss == 0.1 and dict(f.links) == {"a>b": 0.5, "c>*": 0.7}
    assert apply_change(g, FaultChange(header=h)).loss == 0.3
    assert apply_change(g, FaultChange(header=h)) == g


@pytest.mark.parametrize("pattern", ["ab", "a>b>c", ">b", "a>", "a/x>b", "a*>b", "a>b c", 5])
def test_bad_link_patterns_raise(pattern):
    with pytest.raises(ValueError, match="invalid link pattern"):
        parse_link(pattern)
    with pytest.raises(ValueError):
        LinkFaults(links={pattern: 0.5})


@pytest.mark.parametrize("p", [-0.1, 1.5, float("nan"), float("inf"), "0.3", True])
def test_bad_probabilities_raise(p):
    with pytest.raises(ValueError, match="loss"):
        LinkFaults(loss=p)
    with pytest.raises(ValueError, match="a>b"):
        LinkFaults(links={"a>b": p})


def test_parse_link():
    assert parse_link("uav_0>*") == ("uav_0", "*")
    assert parse_link("*>*") == ("*", "*")


# --------------------------------------------------------------------------- the link models (issue 11)


def chain(seed, p, n, sender="a", receiver="b"):
    """The chain's states and the losses of steps 0..n-1, memoised step by step."""
    states, lost, memo = [], [], None
    for j in range(n):
        bad = burst_state(seed, sender, receiver, j, p, memo)
        memo = (j, bad)
        states.append(bad)
        lost.append(burst_lost(seed, sender, receiver, j, p, bad))
    return states, lost


def runs_of(flags):
    out, n = [], 0
    for f in flags:
        if f:
            n += 1
        elif n:
            out.append(n)
            n = 0
    return out + ([n] if n else [])


def test_burst_params_give_the_configured_stationary_loss_and_burst():
    p = LinkParams(**burst_params(0.2, 5.0))
    assert p.burst_p_bg == pytest.approx(0.2) and p.burst_p_gb == pytest.approx(0.05)
    assert burst_stationary_bad(p) == pytest.approx(0.2)
    # a mean burst of 1 / (1 - L) is independent loss: p_gb + p_bg = 1
    q = burst_params(0.3, 1 / 0.7)
    assert q["burst_p_gb"] + q["burst_p_bg"] == pytest.approx(1.0)
    with pytest.raises(ModelError, match=r"burst.mean_loss.*0.5"):
        burst_params(0.6, 1.0)
    with pytest.raises(ModelError, match="burst.burst_steps"):
        burst_params(0.1, 0.5)


@pytest.mark.parametrize("mean_loss,burst", [(0.2, 5.0), (0.4, 20.0)])
def test_gilbert_elliott_stationary_loss_and_mean_burst_within_bands(mean_loss, burst):
    p = LinkParams(**burst_params(mean_loss, burst))
    n = 20000
    _, lost = chain(3, p, n)
    # the loss indicators are a two-state chain with correlation rho = 1 - p_gb - p_bg per step:
    # the binomial band with the effective sample size n (1 - rho) / (1 + rho)
    rho = 1.0 - p.burst_p_gb - p.burst_p_bg
    n_eff = n * (1 - rho) / (1 + rho)
    rate = sum(lost) / n
    assert abs(rate - mean_loss) < 4 * math.sqrt(mean_loss * (1 - mean_loss) / n_eff)
    # bursts (runs of losses) are geometric of mean 1 / p_bg: the band of the mean of that many
    bursts = runs_of(lost)
    sd = math.sqrt(1 - p.burst_p_bg) / p.burst_p_bg
    mean = sum(bursts) / len(bursts)
    assert abs(mean - burst) < 4 * sd / math.sqrt(len(bursts))
    print(f"GE L={mean_loss} b={burst}: loss {rate:.4f}, mean burst {mean:.3f} over {len(bursts)} bursts")


def test_gilbert_elliott_four_probabilities_stationary_loss():
    p = LinkParams(burst_p_gb=0.1, burst_p_bg=0.3, burst_loss_good=0.05, burst_loss_bad=0.8)
    n = 20000
    states, lost = chain(9, p, n)
    pi_bad = 0.1 / 0.4
    want = (1 - pi_bad) * 0.05 + pi_bad * 0.8
    rho = 1.0 - 0.4
    n_eff = n * (1 - rho) / (1 + rho)
    assert abs(sum(states) / n - pi_bad) < 4 * math.sqrt(pi_bad * (1 - pi_bad) / n_eff)
    assert abs(sum(lost) / n - want) < 4 * math.sqrt(want * (1 - want) / n_eff)
    # within a state the losses are the state's Bernoulli
    good_lost = [x for s, x in zip(states, lost) if not s]
    assert abs(sum(good_lost) / len(good_lost) - 0.05) < 4 * math.sqrt(0.05 * 0.95 / len(good_lost))


def test_gilbert_elliott_state_is_a_pure_function_of_seed_link_and_step():
    p = LinkParams(**burst_params(0.3, 4.0))
    states, _ = chain(5, p, 300)
    # from scratch (no memo) at any step, and from any earlier memo: the same state
    for j in (0, 1, 17, 150, 299):
        assert burst_state(5, "a", "b", j, p) == states[j]
        assert burst_state(5, "a", "b", j, p, (j // 2, states[j // 2])) == states[j]
    assert states != chain(6, p, 300)[0] and states != chain(5, p, 300, sender="c")[0]
    assert states != chain(5, p, 300, sender="b", receiver="a")[0]  # per directed link
    # the chain draws from its own stream: Bernoulli loss decisions are untouched
    assert [delivered(LinkFaults(loss=0.3), 5, "a", "b", k) for k in range(50)] == \
        [not uniform_of(5, "loss", "a", "b", k) < 0.3 for k in range(50)]


def test_gilbert_elliott_off_by_default():
    p = LinkParams()
    assert not p.burst_on
    assert not any(chain(1, p, 200)[1])


@pytest.mark.parametrize("d", [0.0, 300.0, 600.0, 700.0, 800.0, 950.0])
def test_range_reception_follows_the_logistic_formula(d):
    p = LinkParams(range_d50_m=700.0, range_width_m=100.0, range_cutoff_m=1000.0)
    want = 1.0 / (1.0 + math.exp((d - 700.0) / 100.0))
    assert reception_probability(p, d) == pytest.approx(want)
    n = 4000
    got = sum(in_range(11, f"uav_{i % 8}", "uav_x", i // 8, p, d) for i in range(n)) / n
    assert abs(got - want) < 4 * math.sqrt(max(want * (1 - want), 1e-4) / n) + 1e-9
    print(f"range d={d:.0f} m: received {got:.4f}, formula {want:.4f}")


def test_range_cutoff_step_and_off():
    p = LinkParams(range_d50_m=700.0, range_width_m=100.0, range_cutoff_m=1000.0)
    assert reception_probability(p, 1000.0) > 0.0 and reception_probability(p, 1000.1) == 0.0
    assert not any(in_range(1, "a", "b", k, p, 1200.0) for k in range(100))
    step = LinkParams(range_d50_m=500.0)  # width 0: a step at d50
    assert reception_probability(step, 499.9) == 1.0 and reception_probability(step, 500.1) == 0.0
    assert reception_probability(LinkParams(), 1e9) == 1.0  # d50 = 0: off
    assert reception_probability(LinkParams(range_d50_m=1.0, range_width_m=1e-3), 1e6) == 0.0  # no overflow


def test_delay_fixed_and_jittered():
    fixed = LinkParams(delay_steps=3)
    assert {delay_of(2, "a", "b", k, fixed) for k in range(100)} == {3}
    jitter = LinkParams(delay_steps=1, delay_jitter_steps=2)
    n = 6000
    got = [delay_of(2, "a", "b", k, jitter) for k in range(n)]
    assert set(got) == {1, 2, 3}
    for v in (1, 2, 3):  # uniform over the 3 values
        assert abs(got.count(v) - n / 3) < 4 * math.sqrt(n * (1 / 3) * (2 / 3))
    assert got == [1 + min(2, int(uniform_of(2, "delay", "a", "b", k) * 3)) for k in range(n)]


def test_bandwidth_budget():
    assert within_bandwidth(LinkParams(), 10 ** 9)
    p = LinkParams(bandwidth_bytes_per_step=1000)
    assert within_bandwidth(p, 1000) and not within_bandwidth(p, 1001)


def test_partitions_cut_exactly_the_cross_group_links_in_their_window():
    f = LinkFaults(partitions=(Partition((("a", "b"), ("c",)), from_step=5, to_step=9),))
    for step in range(15):
        for s in "abcd":
            for r in "abcd":
                groups = {"a": 0, "b": 0, "c": 1, "d": -1}
                cut = 5 <= step < 9 and groups[s] != groups[r]
                assert partitioned(f, s, r, step) == cut, (s, r, step)
    with pytest.raises(ModelError, match="two groups"):
        Partition((("a",), ("a", "b")), 0)


def test_per_link_parameters_resolve_field_by_field():
    f = LinkFaults(params=LinkParams(delay_steps=1, range_d50_m=500.0),
                   link_params={"a>*": {"delay_steps": 4}, "a>b": {"range_d50_m": 900.0}, "*>b": {"delay_steps": 2}})
    assert params_of(f, "a", "b").delay_steps == 4 and params_of(f, "a", "b").range_d50_m == 900.0
    assert params_of(f, "c", "b").delay_steps == 2 and params_of(f, "c", "b").range_d50_m == 500.0
    assert params_of(f, "c", "d") == f.params


def test_model_tables_and_bad_values_name_the_field():
    assert model_params("delay", {"steps": 2}) == {"delay_steps": 2, "delay_jitter_steps": 0, "delay_wall_s": 0.0}
    assert model_params("burst", {"p_gb": 0.1})["burst_p_bg"] == 1.0
    for model, given, field in [("delay", {"steps": -1}, "delay.steps"), ("delay", {"steps": 1.5}, "delay.steps"),
                                ("delay", {"steps": MAX_DELAY_STEPS, "jitter_steps": 1}, "delay.jitter_steps"),
                                ("burst", {"mean_loss": 0.2}, "burst.burst_steps"),
                                ("burst", {"mean_loss": 0.2, "burst_steps": 3, "p_bg": 0.5}, "burst.p_bg"),
                                ("burst", {"p_gb": 1.5}, "burst.p_gb"), ("range", {"d50_m": math.nan}, "range.d50_m"),
                                ("range", {"far": 1.0}, "range.far"), ("warp", {}, "warp")]:
        with pytest.raises(ModelError) as info:
            model_params(model, given)
        assert info.value.field == field and field in str(info.value)
    with pytest.raises(ModelError, match="bandwidth_bytes_per_step"):
        check_param("bandwidth_bytes_per_step", 0.5)


def test_apply_change_of_models_and_partition():
    f = LinkFaults(params=LinkParams(delay_steps=1), partitions=(Partition((("a",),), 0, None),
                                                                 Partition((("b",),), 50, 60)))
    h = Header("op", 10, 10.0)
    g = apply_change(f, FaultChange(header=h, params={"range_d50_m": 300.0}, link_params={"a>*": {"delay_steps": 3}}))
    assert g.params == LinkParams(delay_steps=1, range_d50_m=300.0) and params_of(g, "a", "x").delay_steps == 3
    assert g.partitions == f.partitions
    # a new partition replaces the one in effect from the shares of step 9 on; the scheduled one stays
    split = apply_change(g, FaultChange(header=h, partition=(("a", "b"),)))
    assert split.partitions == (Partition((("a",),), 0, 9), Partition((("b",),), 50, 60), Partition((("a", "b"),), 9))
    healed = apply_change(split, FaultChange(header=Header("op", 20, 20.0), partition=()))
    assert healed.partitions == (Partition((("a",),), 0, 9), Partition((("b",),), 50, 60),
                                 Partition((("a", "b"),), 9, 19))
    assert apply_change(g, FaultChange(header=h)) == g
