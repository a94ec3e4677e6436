"""Receiver-side link fault model (common/faults.py)."""

import math

import pytest

from common.faults import LinkFaults, apply_change, delivered, loss_of, parse_link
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
