"""Measurement trends: the fitted change, its confidence interval and the scatter,
checked against hand-computed fits and, statistically, against simulated timelines with
a known rate and known measurement noise."""

from __future__ import annotations

import json
import math
import sys
from datetime import timedelta
from pathlib import Path

import numpy as np
import pytest

from avatar_cli.main import main
from avatars.library import Library
from avatars.timeline import format_table, html_page, timeline_report
from avatars.trend import fit_trend, report_trends

sys.path.insert(0, str(Path(__file__).parent))
from test_timeline import DAYS, T0, girth_body  # noqa: E402

MM = 1e-3


def test_exact_line_has_no_scatter():
    days = [0.0, 10.0, 25.0, 40.0]
    t = fit_trend(days, [1.10 + 0.0002 * d for d in days], "height_m")
    assert t.rate == pytest.approx(0.0002, rel=1e-9)
    assert t.scatter == pytest.approx(0.0, abs=1e-12)
    assert t.low == pytest.approx(t.rate, abs=1e-12) and t.high == pytest.approx(t.rate, abs=1e-12)
    assert t.distinguishable and t.count == 4 and t.span_days == 40.0
    assert t.first == pytest.approx(1.10) and t.last == pytest.approx(1.108)


def test_hand_computed_three_captures():
    # 1.800, 1.800, 1.812 m on days 0, 1, 2: slope 6 mm/day, residuals +2, -4, +2 mm,
    # scatter sqrt(24e-6 / 1), slope error scatter / sqrt(2), t(0.975, 1) = 12.706.
    t = fit_trend([0, 1, 2], [1.800, 1.800, 1.812], "height_m")
    assert t.rate == pytest.approx(0.006, abs=1e-12)
    assert t.scatter == pytest.approx(math.sqrt(24e-6), rel=1e-9)
    half = 12.7062047 * math.sqrt(24e-6) / math.sqrt(2)
    assert t.low == pytest.approx(0.006 - half, rel=1e-6) and t.high == pytest.approx(0.006 + half, rel=1e-6)
    assert t.distinguishable is False           # 12 mm in two days, but 5 mm of scatter
    # ... and the same with numpy's fit
    slope, intercept = np.polyfit([0, 1, 2], [1.800, 1.800, 1.812], 1)
    assert t.rate == pytest.approx(slope) and t.first == pytest.approx(intercept)


def test_constant_values():
    t = fit_trend([0, 5, 9], [0.6, 0.6, 0.6])
    assert t.rate == pytest.approx(0.0, abs=1e-15) and t.scatter == pytest.approx(0.0, abs=1e-15)
    assert t.low == pytest.approx(0.0, abs=1e-15) and t.high == pytest.approx(0.0, abs=1e-15)
    assert t.distinguishable is False and math.isfinite(t.low)


def test_too_few_captures_missing_values_and_bad_input():
    two = fit_trend([0, 30], [1.0, 1.006])
    assert two.rate == pytest.approx(0.0002) and not two.has_interval and two.distinguishable is None
    one = fit_trend([0, 30], [1.0, None])
    assert one.rate is None and one.count == 1
    same_day = fit_trend([3, 3, 3], [1.0, 1.1, 1.2])
    assert same_day.rate is None and same_day.count == 3 and same_day.span_days == 0
    skip = fit_trend([0, 10, 20, 30], [1.0, float("nan"), None, 1.003])
    assert skip.count == 2 and skip.rate == pytest.approx(0.0001)
    with pytest.raises(ValueError, match="confidence"):
        fit_trend([0, 1, 2], [1, 2, 3], confidence=1.0)
    with pytest.raises(ValueError, match="one length"):
        fit_trend([0, 1], [1, 2, 3])


@pytest.mark.parametrize("n", [4, 8])
def test_interval_covers_the_true_rate_as_often_as_it_says(n):
    """Simulated timelines: a child growing 0.2 mm/day, captured n times at random dates
    over 90 days, measured with 4 mm of Gaussian noise. The 95 % interval must hold the
    true rate in 95 % of 4,000 timelines, and the scatter estimate the noise."""
    rng = np.random.default_rng(7 + n)
    rate, sigma, trials = 0.2 * MM, 4 * MM, 4000
    covered, scatter2 = 0, []
    for _ in range(trials):
        days = np.sort(rng.uniform(0, 90, n))
        values = 1.20 + rate * days + rng.normal(0, sigma, n)
        t = fit_trend(days, values, "height_m")
        covered += t.low <= rate <= t.high
        scatter2.append(t.scatter ** 2)
    # binomial standard error at p = 0.95 over 4,000 trials: 0.34 %
    assert abs(covered / trials - 0.95) < 0.015, covered / trials
    assert math.sqrt(np.mean(scatter2)) == pytest.approx(sigma, rel=0.05)


def test_more_captures_see_a_small_change():
    # 18 mm of growth over 90 days under 4 mm of noise: four captures rarely tell it from
    # the scatter (the interval is wide with two degrees of freedom), twelve nearly always.
    rng = np.random.default_rng(11)

    def found(n):
        return np.mean([bool(fit_trend(days, 1.2 + 0.2 * MM * days + rng.normal(0, 4 * MM, n)).distinguishable)
                        for days in (np.sort(rng.uniform(0, 90, n)) for _ in range(2000))])

    four, twelve = found(4), found(12)
    assert four < 0.5 and twelve > 0.85, (four, twelve)


def test_no_change_is_called_a_change_five_percent_of_the_time():
    rng = np.random.default_rng(3)
    calls = [fit_trend(np.arange(6) * 30.0, 0.85 + rng.normal(0, 5 * MM, 6)).distinguishable
             for _ in range(4000)]
    assert abs(np.mean(calls) - 0.05) < 0.012


def test_bones_are_tested_together():
    """24 unchanged bones measured with 3 mm of noise on 5 dates: at 95 % each, most
    timelines would call some bone changed; tested together, at most 5 % do."""
    from types import SimpleNamespace

    rng = np.random.default_rng(5)
    keys = ("height_m",) + tuple(f"bone_lengths_m.b{i}" for i in range(24))
    flagged, flagged_alone = [], []
    for _ in range(400):
        rows = [SimpleNamespace(captured_at=T0 + timedelta(days=30 * i),
                                values={k: 0.3 + rng.normal(0, 3 * MM) for k in keys}) for i in range(5)]
        trends = report_trends(SimpleNamespace(keys=keys, bone_keys=keys[1:], readable=rows))
        flagged.append(any(trends[k].distinguishable for k in keys[1:]))
        days = np.arange(5) * 30.0
        flagged_alone.append(any(fit_trend(days, [r.values[k] for r in rows]).distinguishable for k in keys[1:]))
    assert trends["bone_lengths_m.b0"].confidence == pytest.approx(1 - 0.05 / 24)
    assert trends["height_m"].confidence == 0.95
    assert np.mean(flagged) <= 0.075 and np.mean(flagged_alone) > 0.5, (np.mean(flagged), np.mean(flagged_alone))


# --------------------------------------------------------------------------- in the timeline


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    lib = Library.open(tmp_path_factory.mktemp("trend") / "lib", create=True)
    lib.add_subject("ana", display_name="Ana")
    for day, changes in DAYS:
        lib.add_capture("ana", girth_body(**changes), T0 + timedelta(days=day))
    return lib


def test_report_trends_follow_the_captures(library):
    report = timeline_report(library, "ana")
    trends = report_trends(report)
    assert set(trends) == set(report.keys)
    days, heights = report.series("height_m")
    expect = fit_trend([(d - days[0]).total_seconds() / 86400 for d in days], heights, "height_m")
    assert trends["height_m"] == expect
    assert trends["height_m"].rate == pytest.approx(0.006, abs=1e-6)       # +12 mm on day 2
    assert trends["arm_span_m"].distinguishable is False                   # never changed
    leg = trends["bone_lengths_m.leftLowerLeg"]
    assert leg.rate == pytest.approx(0.006, abs=1e-6) and leg.distinguishable is False


def test_table_page_and_json_show_trends(library, capsys):
    report = timeline_report(library, "ana")
    text = format_table(report)
    height = [ln for ln in text.splitlines() if ln.startswith("height ") and "over 2 days" in ln]
    assert height and "+12.0 mm over 2 days" in height[0] and "within the scatter" in height[0]
    assert "scatter 4.9 mm" in height[0] and "3 captures" in height[0]
    page = html_page(report, plot=False)
    assert "<h2>Trends</h2>" in page and "within the scatter" in page
    assert main(["library", "timeline", "ana", "--library", str(library.root), "--json", "--trends"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert len(doc["captures"]) == 3
    height = {t["key"]: t for t in doc["trends"]}["height_m"]
    assert height["rate_per_day"] == pytest.approx(0.006, abs=1e-6) and height["distinguishable"] is False
    assert main(["library", "timeline", "ana", "--library", str(library.root), "--json"]) == 0
    assert isinstance(json.loads(capsys.readouterr().out), list)             # the old shape


def test_one_capture_has_no_trend_section(tmp_path):
    lib = Library.open(tmp_path / "lib", create=True)
    lib.add_subject("ana")
    lib.add_capture("ana", girth_body(), T0)
    report = timeline_report(lib, "ana")
    assert all(t.rate is None for t in report_trends(report).values())
    assert "trends:" not in format_table(report) and "<h2>Trends</h2>" not in html_page(report, plot=False)
