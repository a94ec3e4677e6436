"""Paired differences of sweep cells from their baseline: the interval by hand and against
scipy, synthetic sweeps with and without an effect, the seeds a target half-width needs."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.stats import t as student_t, ttest_rel

from experiments.analysis.intervals import excludes_zero, paired_interval, seeds_needed
from experiments.cli import build_parser
from experiments.run.study import report
from experiments.run.sweep import (Baseline, SweepError, load_sweep, paired_differences, paired_table,
                                   seeds_for_targets, sweep_from_values)

SETTINGS = settings(derandomize=True, max_examples=200, deadline=None)


def test_the_paired_interval_by_hand():
    # differences 2, 3, 1: mean 2, s = 1, t(0.975, 2) = 4.302652730 -> half 2.484137712
    mean, lo, hi, sd, n = paired_interval({1: 3.0, 2: 5.0, 3: 4.0}, {1: 1.0, 2: 2.0, 3: 3.0})
    assert (mean, sd, n) == (2.0, 1.0, 3)
    assert (lo, hi) == pytest.approx((2.0 - 2.484137712, 2.0 + 2.484137712), rel=1e-9)
    assert not excludes_zero(lo, hi)
    # a seed either side lacks (missing, None, NaN) is left out of both
    same = paired_interval({1: 3.0, 2: 5.0, 3: 4.0, 4: 9.0, 5: None, 6: 1.0},
                           {1: 1.0, 2: 2.0, 3: 3.0, 5: 0.0, 6: math.nan, 7: 0.0})
    assert same == (mean, lo, hi, sd, n)
    # one pair: a difference but no interval; none: nothing
    one = paired_interval({1: 3.0}, {1: 1.0})
    assert one[0] == 2.0 and all(math.isnan(v) for v in one[1:4]) and one[4] == 1
    assert math.isnan(paired_interval({}, {1: 1.0})[0]) and not excludes_zero(math.nan, math.nan)


@SETTINGS
@given(st.lists(st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3)), min_size=2, max_size=30))
def test_the_paired_interval_is_scipys_paired_t_test(pairs):
    a, b = np.array(pairs).T
    d = a - b
    if np.ptp(d) < 1e-6 * max(1.0, float(np.abs(d).max())):
        return  # differences (nearly) all equal: scipy's test is undefined
    mean, lo, hi, sd, n = paired_interval(dict(enumerate(a)), dict(enumerate(b)))
    res = ttest_rel(a, b)
    ci = res.confidence_interval(0.95)
    assert n == len(pairs) and mean == pytest.approx(float(d.mean()), abs=1e-9)
    assert (lo, hi) == pytest.approx((ci.low, ci.high), rel=1e-7, abs=1e-7)
    assert sd == pytest.approx(float(d.std(ddof=1)), rel=1e-9)
    if abs(res.pvalue - 0.05) > 1e-6:
        assert excludes_zero(lo, hi) == (res.pvalue < 0.05)


@SETTINGS
@given(st.lists(st.tuples(st.floats(0, 1), st.floats(0, 1)), min_size=2, max_size=12))
def test_a_fractions_difference_interval_stays_in_minus_one_one_and_decides_as_the_t_test(pairs):
    a, b = np.array(pairs).T
    mean, lo, hi, _, _ = paired_interval(dict(enumerate(a)), dict(enumerate(b)), (0.0, 1.0))
    _, t_lo, t_hi, _, _ = paired_interval(dict(enumerate(a)), dict(enumerate(b)))
    assert -1.0 <= lo <= mean <= hi <= 1.0
    assert (lo, hi) == (max(t_lo, -1.0), min(t_hi, 1.0))
    assert excludes_zero(lo, hi) == excludes_zero(t_lo, t_hi)


def test_a_fraction_near_its_bound_is_clipped():
    mean, lo, hi, _, _ = paired_interval({1: 1.0, 2: 1.0, 3: 0.9}, {1: 0.0, 2: 0.0, 3: 0.3}, (0.0, 1.0))
    assert hi == 1.0 and lo < mean < hi


def synthetic_rows(rng: np.random.Generator, effect: float, seeds: int = 12, spread: float = 0.1,
                   noise: float = 0.01, losses=(0.0, 0.6)) -> list[dict]:
    """A sweep's run rows: each seed's coverage varies a lot (``spread``, shared by its cells),
    each run a little on its own (``noise``); the last loss shifts it by ``effect``."""
    rows = []
    for seed in range(1, seeds + 1):
        base = 0.5 + spread * rng.standard_normal()
        for loss in losses:
            shift = effect if loss == losses[-1] else 0.0
            value = float(np.clip(base + shift + noise * rng.standard_normal(), 0.0, 1.0))
            rows.append({"agents": 4, "loss": loss, "variant": "base", "seed": seed, "status": "ok",
                         "coverage_final": value})
    return rows


def test_a_synthetic_sweep_with_a_known_effect_recovers_it_where_the_unpaired_means_cannot():
    from experiments.run.sweep import aggregate

    rows = synthetic_rows(np.random.default_rng(30), effect=-0.02)
    (row,) = paired_differences(rows, ["coverage_final"])
    assert (row["loss"], row["baseline_loss"], row["baseline_variant"]) == (0.6, 0.0, "base")
    assert row["coverage_final_diff_lo"] < -0.02 < row["coverage_final_diff_hi"]
    assert row["coverage_final_excludes_0"] and row["coverage_final_diff_n"] == 12
    # the cells' own intervals overlap: summarised apart the effect is hidden in the seeds' spread
    zero, lossy = aggregate(rows, ["coverage_final"])
    assert lossy["coverage_final_ci95_hi"] > zero["coverage_final_ci95_lo"]


def test_over_many_synthetic_sweeps_without_effect_one_in_twenty_claims_one_and_with_one_it_is_covered():
    rng = np.random.default_rng(2030)
    trials = 2000
    claims = sum(paired_differences(synthetic_rows(rng, 0.0), ["coverage_final"])[0]["coverage_final_excludes_0"]
                 for _ in range(trials))
    # 5 % stated; the binomial sd of the rate over 2000 sweeps is 0.0049: within 3 sd
    assert 0.035 <= claims / trials <= 0.065
    covered = 0
    for _ in range(trials):
        (row,) = paired_differences(synthetic_rows(rng, 0.03), ["coverage_final"])
        covered += row["coverage_final_diff_lo"] <= 0.03 <= row["coverage_final_diff_hi"]
    assert 0.935 <= covered / trials <= 0.965


def test_a_named_baseline_variant_is_compared_at_the_same_loss():
    rows = [{"agents": 4, "loss": loss, "variant": v, "seed": s, "status": "ok",
             "map_divergence_mean": loss * (0.1 if v == "repair" else 1.0) + 0.001 * s}
            for loss in (0.0, 0.5) for v in ("plain", "repair") for s in (1, 2, 3)]
    by_loss = paired_differences(rows, ["map_divergence_mean"])
    assert [(r["loss"], r["variant"], r["baseline_loss"]) for r in by_loss] == [(0.5, "plain", 0.0),
                                                                                 (0.5, "repair", 0.0)]
    by_variant = paired_differences(rows, ["map_divergence_mean"], Baseline(variant="plain"))
    assert [(r["loss"], r["variant"], r["baseline_variant"]) for r in by_variant] == [(0.0, "repair", "plain"),
                                                                                       (0.5, "repair", "plain")]
    zero, lossy = by_variant
    assert zero["map_divergence_mean_diff"] == 0.0 and not zero["map_divergence_mean_excludes_0"]
    assert lossy["map_divergence_mean_diff"] == pytest.approx(-0.45)
    table = paired_table(by_variant, ["map_divergence_mean"], Baseline(variant="plain"))
    assert "from variant plain" in table and table.splitlines()[-1].endswith("*")
    assert not table.splitlines()[-2].endswith("*")
    # a failed run leaves its seed out of the pairs
    rows[-1]["status"] = "failed"
    assert paired_differences(rows, ["map_divergence_mean"], Baseline(variant="plain"))[1][
        "map_divergence_mean_diff_n"] == 2


def test_the_baseline_is_read_from_the_sweep_file_and_checked(tmp_path):
    path = tmp_path / "s.toml"
    body = ('[sweep]\nagents = [2]\nloss = [0.0, 0.3]\nseeds = 2\n'
            '[[sweep.variants]]\nname = "plain"\n[[sweep.variants]]\nname = "rep"\ncomm = { repair = true }\n')
    path.write_text(body)
    assert load_sweep(path).baseline == Baseline()
    path.write_text(body.replace("seeds = 2\n", 'seeds = 2\nbaseline = { variant = "plain", loss = 0.0 }\n'))
    assert load_sweep(path).baseline == Baseline(loss=0.0, variant="plain")
    for bad, field in (('{ variant = "none" }', "sweep.baseline.variant"), ("{ loss = 0.5 }", "sweep.baseline.loss"),
                       ('"loss"', "sweep.baseline"), ("{ agents = 2 }", "sweep.baseline")):
        path.write_text(body.replace("seeds = 2\n", f"seeds = 2\nbaseline = {bad}\n"))
        with pytest.raises(SweepError) as err:
            load_sweep(path)
        assert err.value.field_path == field, err.value


def test_seeds_needed_is_the_fewest_seeds_with_the_asked_half_width():
    # sd 1, half-width 1: t(0.975, 5) / sqrt(6) = 1.050 > 1, t(0.975, 6) / sqrt(7) = 0.925
    assert seeds_needed(1.0, 1.0) == 7
    assert seeds_needed(0.0, 0.1) == 2 and seeds_needed(math.nan, 1.0) is None
    assert seeds_needed(1.0, 1e-4) is None  # more than the cap


@SETTINGS
@given(st.floats(1e-3, 10.0), st.floats(0.1, 20.0))
def test_seeds_needed_against_a_search(sd, half):
    n = seeds_needed(sd, half)
    def width(k):
        return student_t.ppf(0.975, k - 1) * sd / math.sqrt(k)
    assert width(n) <= half and (n == 2 or width(n - 1) > half)


def test_a_pilots_seed_estimate_gives_about_the_asked_half_width():
    rng = np.random.default_rng(7)
    pilot = synthetic_rows(rng, -0.02, seeds=12)
    (est,) = seeds_for_targets(pilot, {"coverage_final": 0.004})
    assert est["pilot_seeds"] == 12 and est["cell_difference"] == "n4_loss0.6_base"
    # the cell mean carries the seeds' spread (0.1): far more seeds than the difference
    assert est["seeds_mean"] > 10 * est["seeds_difference"]
    halves = []
    for _ in range(200):
        (row,) = paired_differences(synthetic_rows(rng, -0.02, seeds=est["seeds_difference"]), ["coverage_final"])
        halves.append((row["coverage_final_diff_hi"] - row["coverage_final_diff_lo"]) / 2)
    assert 0.0028 <= float(np.median(halves)) <= 0.0052


def test_a_sweep_prints_its_paired_table_and_with_target_ci_the_seeds(tmp_path, capsys):
    args = build_parser().parse_args(["sweep", "--agents", "4", "--loss", "0,0.6", "--seeds", "12",
                                      "--target-ci", "coverage_final=0.01"])
    assert args.target_ci == {"coverage_final": 0.01}
    with pytest.raises(SystemExit):
        build_parser().parse_args(["sweep", "--target-ci", "coverage_final=-1"])
    spec = sweep_from_values([4], [0.0, 0.6], 12, metrics=["coverage_final"])
    report(synthetic_rows(np.random.default_rng(1), -0.05), spec, tmp_path, args.target_ci)
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("paired differences from loss 0 (same team size and variant)")
    assert out[2].split()[:3] == ["4", "0.6", "base"] and out[2].endswith("*")
    assert out[3].startswith("seeds for a 95 % interval") and "coverage_final +-0.01" in out[4]
    assert out[-1] == str(tmp_path / "seeds_needed.csv") and (tmp_path / "seeds_needed.csv").is_file()


def test_the_study_figure_draws_differences_beside_means_a_colour_per_team_size():
    from experiments.run.sweep import aggregate, study_figure

    rows = [dict(r, agents=n) for n in (4, 8) for r in synthetic_rows(np.random.default_rng(n), -0.05)]
    fig = study_figure(aggregate(rows, ["coverage_final"]), ["coverage_final"], "t",
                       paired_differences(rows, ["coverage_final"]))
    means, diffs = fig.axes
    assert len({line.get_color() for line in means.lines}) == 2
    filled = [tuple(line.get_xydata()[0]) for line in diffs.lines
              if line.get_markerfacecolor() != "white" and line.get_marker() == "o" and len(line.get_xydata())]
    assert [x for x, _ in filled] == [0.6, 0.6] and all(y < 0 for _, y in filled)
