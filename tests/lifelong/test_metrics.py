"""The lifelong metrics (paper §4.1) on hand-computed matrices and on the paper's Table 1 rows."""

import json
import math

import pytest

import dell_rl.lifelong.metrics as metrics_module
from dell_rl.lifelong import lifelong_metrics, summary
from dell_rl.lifelong.metrics import MIN_DENOMINATOR_SUCCESSES, ratio_support

#: Table 1's ability columns, and the task (training) order of its rows
TABLE_COLUMNS = ["Merge", "Overtake", "EmgBrake", "GiveWay", "TSign"]
TASK_ORDER = ["EmgBrake", "TSign", "Merge", "Overtake", "GiveWay"]

TFPP_ROWS = [
    [62.50, 8.89, 40.00, 50.00, 70.00],
    [42.50, 15.56, 83.33, 50.00, 78.42],
    [53.75, 11.11, 51.67, 50.00, 74.74],
    [37.50, 46.67, 21.67, 50.00, 57.37],
    [35.00, 8.89, 26.67, 50.00, 55.79],
]
DELL_ROWS = [
    [43.75, 20.00, 90.00, 50.00, 79.47],
    [52.50, 15.56, 80.00, 50.00, 82.11],
    [55.00, 17.76, 68.33, 50.00, 77.89],
    [42.50, 40.00, 41.67, 50.00, 65.26],
    [36.25, 22.22, 51.67, 50.00, 70.00],
]


def task_ordered(rows):
    """Table 1 rows with their columns reordered to the task order (so the diagonal = just learned)."""
    idx = [TABLE_COLUMNS.index(a) for a in TASK_ORDER]
    return [[row[k] for k in idx] for row in rows]


def test_two_by_two_by_hand():
    m = lifelong_metrics([[80.0, 20.0], [40.0, 60.0]])
    assert m["FR"] == pytest.approx(100 * (80 - 40) / 80)
    assert m["PFR"] == pytest.approx(100 * (80 - 40) / 80)  # H_{2,1} = SR_{1,1}
    assert m["FT"] == pytest.approx(20.0)
    assert m["BT"] == pytest.approx(40.0)
    assert (m["FR_terms"], m["PFR_terms"]) == (1, 1)


def test_three_by_three_by_hand():
    sr = [[60.0, 30.0, 10.0],
          [30.0, 80.0, 20.0],
          [45.0, 40.0, 90.0]]
    m = lifelong_metrics(sr)
    fr = ((60 - 45) / 60 + (80 - 40) / 80) / 2
    # j=1: i=2 H=60 -> (60-30)/60; i=3 H=max(60,30)=60 -> (60-45)/60. j=2: i=3 H=max(30,80)=80 -> (80-40)/80
    pfr = (((60 - 30) / 60 + (60 - 45) / 60) / 2 + (80 - 40) / 80) / 2
    ft = ((30 + 10) / 2 + 20) / 2
    bt = (30 + (45 + 40) / 2) / 2
    assert m["FR"] == pytest.approx(100 * fr)
    assert m["PFR"] == pytest.approx(100 * pfr)
    assert m["FT"] == pytest.approx(ft)
    assert m["BT"] == pytest.approx(bt)
    assert (m["FR_terms"], m["PFR_terms"]) == (2, 3)


def test_pfr_best_includes_stages_before_the_task_was_learned():
    # task 2 was solved at stage 1 (zero-shot) better than right after learning it
    m = lifelong_metrics([[50.0, 90.0], [50.0, 60.0]])
    assert m["PFR"] == pytest.approx(0.0)  # j=1 only: H_{2,1}=50, SR_{2,1}=50
    m = lifelong_metrics([[50.0, 90.0, 0.0], [50.0, 60.0, 0.0], [50.0, 30.0, 0.0]])
    # j=2: i=3, H = max(90, 60) = 90 -> (90-30)/90
    assert m["PFR"] == pytest.approx(100 * (0.0 + (90 - 30) / 90) / 2)


def test_zero_denominators_are_left_out():
    sr = [[0.0, 0.0, 0.0],
          [0.0, 50.0, 0.0],
          [0.0, 25.0, 40.0]]
    m = lifelong_metrics(sr)
    assert m["FR"] == pytest.approx(50.0)  # only i=2: (50-25)/50
    assert m["FR_terms"] == 1
    assert m["PFR"] == pytest.approx(50.0)  # j=1: all H=0, left out; j=2: (50-25)/50
    assert m["PFR_terms"] == 1
    assert m["FT"] == pytest.approx(0.0)
    assert m["BT"] == pytest.approx((0.0 + (0 + 25) / 2) / 2)


def test_all_terms_left_out_gives_none_and_json_null():
    m = lifelong_metrics([[0.0, 30.0], [0.0, 50.0]])
    assert m["FR"] is None and m["PFR"] is None
    assert (m["FR_terms"], m["PFR_terms"]) == (0, 0)
    assert m["FT"] == 30.0 and m["BT"] == 0.0
    assert json.loads(json.dumps(m))["FR"] is None


@pytest.mark.parametrize(
    "rows, fr, pfr, ft, bt",
    [(TFPP_ROWS, 44.50, 40.25, 41.11, 54.24), (DELL_ROWS, 33.97, 29.80, 42.88, 61.99)],
    ids=["tfpp", "dell"],
)
def test_paper_table1(rows, fr, pfr, ft, bt):
    m = lifelong_metrics(task_ordered(rows))
    assert m["FR"] == pytest.approx(fr, abs=0.01)
    assert m["PFR"] == pytest.approx(pfr, abs=0.01)
    assert m["FT"] == pytest.approx(ft, abs=0.01)
    # the formula as written, not the printed 52.83 / 79.63
    assert m["BT"] == pytest.approx(bt, abs=0.01)
    assert (m["FR_terms"], m["PFR_terms"]) == (4, 10)


def test_min_denominators_and_ratio_support():
    # FR divides by SR_{1,1} = 20 and SR_{2,2} = 40; PFR by H = 20 (j=1: i=2,3) and 40 (j=2)
    sr = [[20.0, 0.0, 0.0], [20.0, 40.0, 0.0], [60.0, 40.0, 80.0]]
    m = lifelong_metrics(sr)
    assert m["FR"] == pytest.approx(100 * ((20 - 60) / 20 + 0.0) / 2)  # the paper's formula: −100
    assert (m["FR_min_denominator"], m["PFR_min_denominator"]) == (20.0, 20.0)
    assert MIN_DENOMINATOR_SUCCESSES == 3
    assert ratio_support(m, "FR", 5) == (False, 1.0)  # 1 of 5 routes
    assert ratio_support(m, "FR", 15) == (True, 3.0)  # 3 of 15
    assert ratio_support(m, "PFR", None) == (True, None)  # routes unknown: not judged
    none = lifelong_metrics([[0.0, 30.0], [0.0, 50.0]])
    assert none["FR_min_denominator"] is None and ratio_support(none, "FR", 5) == (True, None)
    with pytest.raises(ValueError, match="FR or PFR"):
        ratio_support(m, "BT", 5)


@pytest.mark.parametrize("rows", [TFPP_ROWS, DELL_ROWS], ids=["tfpp", "dell"])
def test_paper_table1_denominators_rest_on_enough_routes(rows):
    # the paper's smallest denominators (TF++: EmgBrake 40.00 after task 1) are printed from
    # 8 routes per ability on; its FR is then shown as computed
    m = lifelong_metrics(task_ordered(rows))
    assert m["FR_min_denominator"] >= 40.0 and m["PFR_min_denominator"] >= 40.0
    assert ratio_support(m, "FR", 8)[0] and ratio_support(m, "PFR", 8)[0]


def test_module_docstring_says_printed_bt_does_not_follow():
    doc = metrics_module.__doc__
    assert "printed BT does not" in doc and "52.83" in doc and "79.63" in doc


@pytest.mark.parametrize(
    "bad, match",
    [
        ([[1.0, 2.0, 3.0]], "square"),
        ([[1.0, 2.0], [3.0]], "N×N"),
        ([[50.0]], "at least 2"),
        ([[50.0, math.nan], [1.0, 2.0]], "NaN"),
        ([[50.0, 101.0], [1.0, 2.0]], r"\[0, 100\]"),
        ([[50.0, -1.0], [1.0, 2.0]], r"\[0, 100\]"),
        ([["a", "b"], ["c", "d"]], "numbers"),
    ],
)
def test_validation(bad, match):
    with pytest.raises(ValueError, match=match):
        lifelong_metrics(bad)


def test_summary_means_over_stages():
    stages = [
        {"driving_score": 75.89, "success_rate": 53.18, "multi_ability_success_rate": 46.28},
        {"driving_score": 74.31, "success_rate": 52.27, "multi_ability_success_rate": 53.69},
        {"driving_score": 72.57, "success_rate": 48.18, "multi_ability_success_rate": 48.25},
        {"driving_score": 69.12, "success_rate": 39.09, "multi_ability_success_rate": 42.64},
        {"driving_score": 60.89, "success_rate": 30.00, "multi_ability_success_rate": 35.27},
    ]
    s = summary(stages)
    # the paper's TF++ Avg DS / Avg SR (Table 1)
    assert s["avg_driving_score"] == pytest.approx(70.55, abs=0.01)
    assert s["avg_success_rate"] == pytest.approx(44.54, abs=0.01)
    assert s["avg_multi_ability_success_rate"] == pytest.approx(45.23, abs=0.01)
    assert set(s) == {"avg_driving_score", "avg_success_rate", "avg_multi_ability_success_rate"}


def test_summary_errors():
    with pytest.raises(ValueError, match="non-empty"):
        summary([])
    with pytest.raises(ValueError, match="stage 1 has no 'success_rate'"):
        summary([{"driving_score": 1, "success_rate": 1, "multi_ability_success_rate": 1},
                 {"driving_score": 1, "multi_ability_success_rate": 1}])
