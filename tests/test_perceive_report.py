"""The detection report (toolkit.perceive.report) on hand-built series: counts per outcome, wrong associations,
misses, RMSE and NEES computed here independently (numpy, scipy's chi-square), the verdict, the JSON form and the
printed table."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.stats import chi2

from toolkit.detect.associate import ACQUIRING, AMBIGUOUS, ASSOCIATED, NO_CANDIDATE, NO_PREDICTION
from toolkit.model import DetectionSeries
from toolkit.perceive.report import detection_report, report_text, wrong_associations


def _series(n: int = 400, seed: int = 3, inflate: float = 1.0) -> DetectionSeries:
    """n revolutions with the lead at 5-45 m; associated ones carry a relative pose drawn from N(truth, cov)
    (times `inflate` in the draw), a few wrong by 5 m; the others of every other outcome."""
    rng = np.random.default_rng(seed)
    truth = np.column_stack([rng.uniform(5, 45, n), rng.uniform(-3, 3, n), rng.uniform(-0.2, 0.2, n)])
    status = rng.choice([ASSOCIATED] * 6 + [AMBIGUOUS, NO_CANDIDATE, NO_PREDICTION, ACQUIRING], n).astype(np.int8)
    a = status == ASSOCIATED
    cov = np.zeros((n, 3, 3))
    cov[:, 0, 0], cov[:, 1, 1], cov[:, 2, 2] = 0.04, 0.01, 1e-4
    err = rng.normal(size=(n, 3)) * np.sqrt(np.diagonal(cov, axis1=1, axis2=2)) * inflate
    rel = np.where(a[:, None], truth + err, np.nan)
    wrong = np.flatnonzero(a)[:5]
    rel[wrong, 0] += 5.0
    counts = rng.integers(0, 6, n)
    counts[a] = np.maximum(counts[a], 1)
    return DetectionSeries(
        t_ns=np.arange(n, dtype=np.int64) * 100_000_000,
        status=status,
        counts=counts,
        associated_box=np.where(a, 0, -1),
        rel=rel,
        rel_cov=np.where(a[:, None, None], cov, np.nan),
        predicted=truth,
        predicted_cov=cov,
        truth_rel=truth,
        visible=rng.random(n) < 0.9,
        box_center_m=np.zeros((int(counts.sum()), 3)),
        box_size_m=np.ones((int(counts.sum()), 3)),
        box_yaw_rad=np.zeros(int(counts.sum())),
    )


def test_counts_and_scores_are_the_ones_computed_here() -> None:
    s = _series()
    r = detection_report(s, perceived_count=123)
    st = s.status
    assert (r.revolutions, r.boxes, r.perceived) == (len(st), int(s.counts.sum()), 123)
    assert r.with_boxes == int((s.counts > 0).sum())
    for name, code in (("associated", ASSOCIATED), ("ambiguous", AMBIGUOUS), ("no_candidate", NO_CANDIDATE)):
        assert getattr(r, name) == int((st == code).sum())
    assert (r.no_prediction, r.acquiring) == (int((st == NO_PREDICTION).sum()), int((st == ACQUIRING).sum()))
    a = st == ASSOCIATED
    err = s.rel - s.truth_rel
    d = np.hypot(err[:, 0], err[:, 1])
    wrong = a & (d > 2.0)
    assert r.wrong == int(wrong.sum()) == 5
    np.testing.assert_array_equal(wrong_associations(s), np.flatnonzero(wrong))
    assert r.missed == int((s.visible & ~a).sum()) and r.visible == int(s.visible.sum())
    right = a & ~wrong
    e = err[right]
    nees = np.array([x @ np.linalg.inv(c) @ x for x, c in zip(e, s.rel_cov[right], strict=True)])
    o = r.overall
    assert o.nees_mean == pytest.approx(nees.mean(), rel=1e-9)
    assert o.rmse_xy_m == pytest.approx(np.sqrt(np.mean(d[right] ** 2)), rel=1e-9)
    k = len(nees)
    assert (o.nees_lo, o.nees_hi) == pytest.approx(tuple(chi2.ppf([0.025, 0.975], 3 * k) / k), rel=1e-9)
    assert o.consistent  # drawn from the covariance itself
    # per range bin: the revolutions by their true distance
    rng_m = np.hypot(s.truth_rel[:, 0], s.truth_rel[:, 1])
    for b in r.bins:
        sel = (rng_m >= b.lo_m) & (rng_m < b.hi_m)
        assert (b.visible, b.associated, b.wrong) == (
            int((sel & s.visible).sum()),
            int((sel & a).sum()),
            int((sel & wrong).sum()),
        )
    assert sum(b.associated for b in r.bins) == r.associated


def test_an_overconfident_covariance_is_not_consistent() -> None:
    r = detection_report(_series(inflate=2.0), 0)
    assert r.overall.nees_mean == pytest.approx(12.0, rel=0.15) and not r.overall.consistent
    assert "NOT consistent" in report_text(r)


def test_json_and_table() -> None:
    r = replace(detection_report(_series(), 7), wrong_to=(("parked_3", 4), ("the lead, misplaced", 1)))
    d = json.loads(json.dumps(r.to_dict()))  # strict JSON: no NaN, no Infinity
    assert (
        d["wrong"] == 5
        and d["overall"]["hi_m"] is None
        and d["wrong_to"] == [["parked_3", 4], ["the lead, misplaced", 1]]
    )
    assert all(b["nees_mean"] is None or math.isfinite(b["nees_mean"]) for b in d["bins"])
    text = report_text(r)
    assert "wrong associations 5 (to parked_3 x4, the lead, misplaced x1)" in text
    assert text.splitlines()[-1].lstrip().startswith("all")


def test_without_truth_nothing_is_scored() -> None:
    s = _series()
    s = replace(s, truth_rel=np.full_like(s.truth_rel, np.nan))
    r = detection_report(s, 3)
    assert not r.scored and r.overall is None and r.bins == () and r.wrong == 0
    assert "no scoring" in report_text(r)
    assert json.loads(json.dumps(r.to_dict()))["bins"] == []
