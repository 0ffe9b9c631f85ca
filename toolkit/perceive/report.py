"""The detection report of `toolkit detect`: counts per association outcome and, where the input has both
vehicles' ground truth, wrong associations, misses and the relative pose's RMSE and NEES per range bin
(toolkit.evaluate.detection scores them) with the chi-square band and whether the NEES is consistent."""

from __future__ import annotations

import io
import math
from dataclasses import asdict, dataclass

import numpy as np

from toolkit.detect.associate import ASSOCIATED, STATUS_NAMES
from toolkit.evaluate.detection import DetectionBin, score_detections
from toolkit.model import DetectionSeries

RANGE_BINS_M = (0.0, 10.0, 20.0, 30.0, 40.0, 60.0, math.inf)  # by the true distance between the body origins


@dataclass(frozen=True)
class DetectionReport:
    """What detection made of a run's revolutions; the scored part only where truth is known (`scored`)."""

    revolutions: int
    with_boxes: int  # revolutions with at least one fitted vehicle box
    boxes: int
    associated: int
    ambiguous: int
    no_candidate: int
    no_prediction: int
    acquiring: int
    perceived: int  # perceived poses written (associated revolutions with a V2V message)
    scored: bool  # both vehicles' ground truth known: the figures below are meaningful
    visible: int = 0  # revolutions in which the lead vehicle was visible
    wrong: int = 0
    missed: int = 0
    wrong_to: tuple[tuple[str, int], ...] = ()  # the scene objects wrong associations went to, with counts
    empty_scans: int = 0  # sensor revolutions (messages) without a point: misses where they left the lead unseen
    overall: DetectionBin | None = None  # every range in one bin
    bins: tuple[DetectionBin, ...] = ()  # per range bin (RANGE_BINS_M)

    def to_dict(self) -> dict:
        """A JSON-ready dict (NaN and infinity as None, toolkit.evaluate.report's rule), with `consistent` per bin."""
        from toolkit.evaluate.report import strict_json

        def one(b: DetectionBin) -> dict:
            return {**asdict(b), "consistent": b.consistent if math.isfinite(b.nees_mean) else None}

        d = {k: v for k, v in asdict(self).items() if k not in ("overall", "bins")}
        d["overall"] = one(self.overall) if self.overall is not None else None
        d["bins"] = [one(b) for b in self.bins]
        return strict_json(d)


def wrong_associations(series: DetectionSeries, wrong_m: float = 2.0) -> np.ndarray:
    """Revolution indices associated with a box farther than `wrong_m` from the lead's true body origin (the
    rule of toolkit.evaluate.detection)."""
    d = np.hypot(*(series.rel[:, :2] - series.truth_rel[:, :2]).T)
    return np.flatnonzero((np.asarray(series.status) == ASSOCIATED) & np.isfinite(d) & (d > wrong_m))


def detection_report(
    series: DetectionSeries,
    perceived_count: int,
    bins: list[DetectionBin] | None = None,
    bins_m: tuple[float, ...] = RANGE_BINS_M,
    wrong_m: float = 2.0,
    wrong_to: tuple[tuple[str, int], ...] = (),
    empty_scans: int = 0,
) -> DetectionReport:
    """The report of `series`; scored on the revolutions whose true relative pose is known: per range bin
    (`bins` as the perception scored them, else scored here on the edges `bins_m`) and over all ranges;
    `wrong_to`: the objects the wrong associations went to (toolkit.perceive.objects), when known."""
    st = np.asarray(series.status)
    counts = {
        "revolutions": len(st),
        "with_boxes": int((np.asarray(series.counts) > 0).sum()),
        "boxes": int(np.asarray(series.counts).sum()),
        **{name.replace(" ", "_"): int((st == code).sum()) for code, name in enumerate(STATUS_NAMES)},
        "perceived": int(perceived_count),
        "empty_scans": int(empty_scans),
    }
    known = np.isfinite(series.truth_rel).all(axis=1)
    if not known.any():
        return DetectionReport(**counts, scored=False)
    args = (
        series.truth_rel[known],
        np.asarray(series.visible, bool)[known],
        (st == ASSOCIATED)[known],
        np.where(np.isfinite(series.rel), series.rel, 0.0)[known],
        np.where(np.isfinite(series.rel_cov), series.rel_cov, 0.0)[known],
    )
    overall = score_detections(*args, np.array([0.0, math.inf]), wrong_m)[0]
    if bins is None:
        bins = score_detections(*args, np.asarray(bins_m, np.float64), wrong_m)
    return DetectionReport(
        **counts,
        scored=True,
        visible=overall.visible,
        wrong=overall.wrong,
        missed=overall.missed,
        wrong_to=tuple(wrong_to),
        overall=overall,
        bins=tuple(bins),
    )


def _f(v: float, fmt: str = ".3f") -> str:
    return "-" if not math.isfinite(v) else format(v, fmt)


def _verdict(b: DetectionBin) -> str:
    if not math.isfinite(b.nees_mean):
        return "-"
    return "consistent" if b.consistent else "NOT consistent"


def report_text(report: DetectionReport, width: int = 110) -> str:
    """The compact table the CLI prints (rich, rendered to plain text)."""
    from rich.console import Console
    from rich.table import Table

    r = report
    lines = [
        f"detect: {r.revolutions} revolutions, {r.boxes} vehicle boxes ({r.with_boxes} revolutions with boxes), "
        f"{r.perceived} perceived poses",
        f"  associated {r.associated}, ambiguous (refused) {r.ambiguous}, no candidate {r.no_candidate}, "
        f"acquiring {r.acquiring}, no prediction {r.no_prediction}"
        + (f"; {r.empty_scans} sensor revolution(s) without a point" if r.empty_scans else ""),
    ]
    if not r.scored:
        why = "no revolution to score" if r.revolutions == 0 else "the input lacks the two vehicles' /pose_ground_truth"
        lines.append(f"  no scoring: {why}")
        return "\n".join(lines)
    to = f" (to {', '.join(f'{n} x{k}' for n, k in r.wrong_to)})" if r.wrong_to else ""
    lines.append(
        f"  against ground truth: lead visible in {r.visible}, wrong associations {r.wrong}{to}, missed {r.missed}"
    )
    table = Table(box=None, pad_edge=False, show_edge=False)
    for name in ("range m", "visible", "assoc", "wrong", "missed", "RMSE xy m", "RMSE yaw deg", "NEES", "95% band", ""):
        table.add_column(name, justify="left" if name in ("range m", "") else "right")
    rows = [*r.bins, r.overall] if r.overall is not None else list(r.bins)
    for i, b in enumerate(rows):
        if b.visible == 0 and b.associated == 0 and i < len(r.bins):
            continue
        label = "all" if i == len(r.bins) else (f"{b.lo_m:g}-{b.hi_m:g}" if math.isfinite(b.hi_m) else f">{b.lo_m:g}")
        table.add_row(
            label,
            str(b.visible),
            str(b.associated),
            str(b.wrong),
            str(b.missed),
            _f(b.rmse_xy_m),
            _f(b.rmse_yaw_deg, ".2f"),
            _f(b.nees_mean, ".2f"),
            f"{b.nees_lo:.2f}-{b.nees_hi:.2f}" if math.isfinite(b.nees_mean) else "-",
            _verdict(b),
        )
    out = io.StringIO()
    Console(file=out, width=width, color_system=None, highlight=False).print(table)
    lines.extend("  " + ln.rstrip() for ln in out.getvalue().rstrip("\n").splitlines())
    return "\n".join(lines)
