"""Key space of one run (common/keys.py)."""

import pytest

from common import keys


def test_keys_of_one_run_follow_design():
    assert keys.run_prefix("r1") == "swarmtrack/r1"
    assert keys.sense("r1", "uav_0") == "swarmtrack/r1/world/sense/uav_0"
    assert keys.cmd("r1", "uav_0") == "swarmtrack/r1/agent/uav_0/cmd"
    assert keys.share("r1", "uav_0") == "swarmtrack/r1/agent/uav_0/share"
    assert keys.map_query("r1", "uav_0") == "swarmtrack/r1/agent/uav_0/map"
    assert keys.alive("r1", "uav_0") == "swarmtrack/r1/alive/uav_0"
    assert keys.mission_weights("r1") == "swarmtrack/r1/mission/weights"
    assert keys.faults("r1") == "swarmtrack/r1/faults"
    assert keys.truth("r1") == "swarmtrack/r1/world/truth"


def test_wildcards():
    assert keys.all_shares("r1") == "swarmtrack/r1/agent/*/share"
    assert keys.all_cmds("r1") == "swarmtrack/r1/agent/*/cmd"
    assert keys.all_alive("r1") == "swarmtrack/r1/alive/*"
    assert keys.everything("r1") == "swarmtrack/r1/**"


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "*", "**", "a$b", "a?b", "a#b", "a b", "é", "x" * 129,
                                 None, 3])
def test_invalid_ids_raise_naming_the_id(bad):
    with pytest.raises(ValueError, match="invalid run id"):
        keys.run_prefix(bad)
    with pytest.raises(ValueError, match="invalid agent id"):
        keys.share("r1", bad)
    with pytest.raises(ValueError) as err:
        keys.alive("r1", bad)
    assert repr(bad) in str(err.value)


@pytest.mark.parametrize("good", ["a", "uav_0", "UAV-1.2", "0", "x" * 128, "run-2024.01_a"])
def test_valid_ids_accepted(good):
    assert keys.cmd(good, good) == f"swarmtrack/{good}/agent/{good}/cmd"


def test_agent_of_parses_agent_keys():
    for make in (keys.share, keys.cmd, keys.map_query, keys.alive, keys.sense):
        assert keys.agent_of(make("run.7", "uav_3")) == "uav_3"


@pytest.mark.parametrize("key", [
    "swarmtrack/r1/agent/*/share",          # wildcard, not an id
    "swarmtrack/r1/world/truth",
    "swarmtrack/r1/faults",
    "swarmtrack/r1/mission/weights",
    "swarmtrack/r1/agent/uav_0/other",
    "swarmtrack/r1/agent/uav_0/share/x",
    "other/r1/agent/uav_0/share",
    "swarmtrack/r*/agent/uav_0/share",
    "swarmtrack/r1/alive",
    "swarmtrack/r1/world/sense",
    "",
    None,
])
def test_agent_of_rejects_other_keys(key):
    assert keys.agent_of(key) is None


def test_run_of():
    assert keys.run_of(keys.truth("abc")) == "abc"
    assert keys.run_of("swarmtrack/a*b/faults") is None
    assert keys.run_of("nope/abc/faults") is None


def test_detections_key():
    key = keys.detections("r1", "uav_2")
    assert key == "swarmtrack/r1/agent/uav_2/detections"
    assert keys.agent_of(key) == "uav_2" and keys.kind_of_key(key) == "detections"
    with pytest.raises(ValueError, match="invalid agent id"):
        keys.detections("r1", "uav_*")
