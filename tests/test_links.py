"""The link models of common/faults.py in whole runs: the in-process twin with every model on
is bit-reproducible and its replay equals it; a delay drives the late-share path."""

from __future__ import annotations

import json
import uuid
from pathlib import Path

import pytest

from common import codec
from common.config import load_scenario, parse_scenario, scenario_to_dict
from common.messages import FaultChange, Header
from experiments.run.launcher import RunOptions
from experiments.analysis.results import replay
from experiments.run.twin import run_in_process, simulate

SMALL = Path(__file__).resolve().parent / "data" / "small.toml"
STEPS = 30

EVERY_MODEL = {
    "loss": 0.1,
    "burst": {"mean_loss": 0.2, "burst_steps": 3.0},
    "delay": {"steps": 1, "jitter_steps": 1},
    "range": {"d50_m": 700.0, "width_m": 100.0, "cutoff_m": 1100.0},
    "bandwidth": {"bytes_per_step": 3000},
    "overrides": [{"link": "uav_0>*", "delay": {"steps": 2}}, {"link": "*>uav_2", "bandwidth": {"bytes_per_step": 0}}],
    "partitions": [{"groups": [["uav_0"], ["uav_1", "uav_2"]], "from_step": 10, "to_step": 15}],
    "changes": [{"step": 20, "burst": {"p_gb": 0.05, "p_bg": 0.5}, "overrides": [
        {"link": "uav_1>uav_0", "range": {"d50_m": 400.0, "width_m": 50.0}}]}],
}


def scenario(**comm):
    data = scenario_to_dict(load_scenario(SMALL).with_overrides(steps=STEPS))
    data["comm"].update(comm)
    return parse_scenario(data, source="test_links")


def twin(tmp: Path, name: str, sc) -> tuple[dict, Path]:
    run = f"l-{name}-{uuid.uuid4().hex[:8]}"
    opts = RunOptions(scenario=sc, run=run, out_dir=tmp / run, progress=False, plots=False)
    return run_in_process(opts), opts.out_dir


def team_after(sc) -> dict:
    team: dict = {}
    simulate(sc, f"l-{uuid.uuid4().hex[:8]}", lambda *_: None, team_out=team)
    return team


def test_every_model_on_is_bit_reproducible_and_replays_to_its_summary(tmp_path):
    sc = scenario(**EVERY_MODEL)
    first, a = twin(tmp_path, "a", sc)
    _, b = twin(tmp_path, "b", sc)
    assert (a / "metrics.csv").read_bytes() == (b / "metrics.csv").read_bytes()
    assert json.loads((a / "links.json").read_text()) == json.loads((b / "links.json").read_text())
    replayed = replay(a)
    assert {k: v for k, v in replayed.items() if k != "wall_s"} == {k: v for k, v in first.items() if k != "wall_s"}
    assert first["exact"] is True
    m = first["messages"]
    assert m["dropped"] > 0 and m["late"] == 0 and m["malformed"] == 0
    # every model did something: a quiet seed would make this test prove nothing
    team = team_after(sc)
    assert sum(rs.delayed_total for rs, _ in team.values()) > 0
    bare, _ = twin(tmp_path, "bare", scenario(loss=0.1))
    assert m["dropped"] > bare["messages"]["dropped"]


def test_each_model_changes_the_run(tmp_path):
    base = (twin(tmp_path, "base", scenario())[1] / "metrics.csv").read_bytes()
    for name, comm in [("burst", {"burst": {"mean_loss": 0.4, "burst_steps": 5.0}}),
                       ("range", {"range": {"d50_m": 300.0, "width_m": 50.0}}),
                       ("partition", {"partitions": [{"groups": [["uav_0"]], "from_step": 2, "to_step": 25}]}),
                       ("bandwidth", {"bandwidth": {"bytes_per_step": 100}})]:
        summary, out = twin(tmp_path, name, scenario(**comm))
        assert summary["messages"]["dropped"] > 0, name
        assert (out / "metrics.csv").read_bytes() != base, name


def test_a_delay_drives_the_late_share_path_counted_and_reproducible(tmp_path):
    delay = 2
    late = scenario(delay={"steps": delay})
    s0, out0 = twin(tmp_path, "d0", scenario())
    s1, out1 = twin(tmp_path, "d2", late)
    _, out2 = twin(tmp_path, "d2b", late)
    assert (out1 / "metrics.csv").read_bytes() == (out2 / "metrics.csv").read_bytes()
    assert (out1 / "metrics.csv").read_bytes() != (out0 / "metrics.csv").read_bytes()
    assert s1["map_digests"] != s0["map_digests"]
    n, links = late.agents.count, late.agents.count * (late.agents.count - 1)
    # every share of steps 0..STEPS-2 is held; those of the last `delay` steps are still held at the end
    assert s1["messages"]["delivered"] == links * (STEPS - 1 - delay) and s1["messages"]["dropped"] == 0
    assert s1["exact"] is True and s1["messages"]["late"] == 0
    team = team_after(late)
    for a, (rs, core) in team.items():
        assert rs.delayed_total == (n - 1) * (STEPS - 1), a
        assert len(rs.held) == (n - 1) * delay, a
        # the core took them on its late path: footprints of steps its map already holds
        assert core.repaired_footprints + core.late_footprints == (n - 1) * (STEPS - 1 - delay), a
    assert "shares delayed by the link model: " + str(n * (n - 1) * (STEPS - 1)) in \
        (out1 / "logs" / "twin.log").read_text()


def test_a_fault_change_of_the_models_on_the_wire():
    h = Header("operator", 7, 7.0)
    change = FaultChange(header=h, params={"delay_steps": 2, "burst_p_gb": 0.1},
                         link_params={"uav_0>*": {"range_d50_m": 400.0}}, partition=(("uav_0",), ("uav_1", "uav_2")))
    assert codec.decode(codec.encode(change)) == change
    # a change of loss alone encodes as before the models existed (the optional fields omitted)
    plain = codec.encode(FaultChange(header=h, loss=0.5))
    assert b"params" not in plain and b"part" not in plain and codec.decode(plain).params == {}
    for bad in [dict(params={"delay_steps": 1.5}), dict(params={"burst_p_gb": 2.0}), dict(params={"warp": 1.0}),
                dict(link_params={"a>>b": {"delay_steps": 1}}), dict(partition=(("uav_0",), ("uav_0",)))]:
        with pytest.raises(codec.EncodeError):
            codec.encode(FaultChange(header=h, **bad))
