"""Summary arithmetic on hand-made records."""

import json
import math

import pytest

from dell_rl.evaluation import RouteRecord, format_table, summarize


def rec(ability, i, success, ds, rc=100.0, counts=None):
    return RouteRecord(ability, i, 1000 + i, rc, ds, success, counts or {}, steps=10, wall_time=0.1)


class TestSummarize:
    def test_means_and_rates(self):
        recs = [
            rec("EmgBrake", 0, True, 100.0),
            rec("EmgBrake", 1, False, 60.0, counts={"collision": 1}),
            rec("EmgBrake", 2, False, 30.0, rc=50.0, counts={"collision": 1, "timeout": 1}),
            rec("EmgBrake", 3, True, 100.0),
            rec("GiveWay", 0, False, 70.0, counts={"failed_to_yield": 1}),
        ]
        s = summarize(recs)
        assert s["driving_score"] == pytest.approx((100 + 60 + 30 + 100 + 70) / 5)
        assert s["success_rate"] == pytest.approx(40.0)
        assert s["route_completion"] == pytest.approx((400 + 50) / 5)
        assert s["ability_success_rate"] == {"EmgBrake": 50.0, "GiveWay": 0.0}
        # multi-ability SR weighs each ability once, whatever its number of routes
        assert s["multi_ability_success_rate"] == pytest.approx(25.0)
        assert s["ability_driving_score"]["EmgBrake"] == pytest.approx(72.5)
        assert s["ability_route_completion"]["EmgBrake"] == pytest.approx(87.5)
        assert s["ability_num_routes"] == {"EmgBrake": 4, "GiveWay": 1}
        assert s["num_routes"] == 5
        assert s["infraction_counts"] == {"collision": 2, "failed_to_yield": 1, "timeout": 1}

    def test_abilities_in_lifelong_order(self):
        recs = [rec("GiveWay", 0, True, 100.0), rec("EmgBrake", 0, True, 100.0),
                rec("Merge", 0, False, 0.0)]
        assert list(summarize(recs)["ability_success_rate"]) == ["EmgBrake", "Merge", "GiveWay"]

    def test_percent_bounds_and_json(self):
        recs = [rec("TSign", i, i % 3 == 0, 33.3 * (i % 4), rc=25.0 * (i % 5)) for i in range(12)]
        s = summarize(recs)
        for k in ("driving_score", "success_rate", "route_completion", "multi_ability_success_rate"):
            assert 0.0 <= s[k] <= 100.0 and math.isfinite(s[k])
        json.dumps(s, allow_nan=False)

    def test_empty_raises(self):
        with pytest.raises(ValueError, match="empty"):
            summarize([])


class TestRouteRecord:
    def test_roundtrip(self):
        r = rec("Merge", 3, False, 48.0, counts={"timeout": 1, "collision": 2})
        d = r.to_dict()
        assert list(d["infraction_counts"]) == ["collision", "timeout"]
        assert RouteRecord.from_dict(json.loads(json.dumps(d))) == r

    def test_from_dict_unknown_field(self):
        d = rec("Merge", 0, True, 100.0).to_dict() | {"bogus": 1}
        with pytest.raises(ValueError, match="bogus"):
            RouteRecord.from_dict(d)

    def test_without_timing(self):
        r = rec("Merge", 0, True, 100.0)
        assert r.without_timing().wall_time == 0.0
        assert r.without_timing().steps == r.steps


def test_format_table_rows():
    s = summarize([rec("Merge", 0, True, 100.0), rec("Overtake", 0, False, 60.0,
                                                      counts={"collision": 1})])
    lines = format_table(s).splitlines()
    assert lines[0].split() == ["ability", "routes", "SR", "%", "DS", "%", "RC", "%"]
    assert lines[1].split() == ["Merge", "1", "100.0", "100.0", "100.0"]
    assert lines[2].split() == ["Overtake", "1", "0.0", "60.0", "100.0"]
    assert lines[3].split() == ["all", "2", "50.0", "80.0", "100.0"]
    assert "multi-ability SR: 50.0 %" in lines[4]
    assert "collision 1" in lines[5]
