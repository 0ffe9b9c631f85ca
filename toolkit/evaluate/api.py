"""The evaluator's library entry: `evaluate(gt, est) -> Evaluation` (used by the CLI, fuse and sweep).

Steps: associate by time (`associate.py`), align (`align.py`), absolute errors (`absolute.py`),
relative errors (`relative.py`), NEES when the estimate carries covariance (`consistency.py`).

`Evaluation.flat()` names are declared in metric_names.py (stable: fuse and the sweep rely on them). Angles in
degrees, lengths in metres: ate_* are errors of the aligned estimate (trans |p_est_aligned - p_gt|, rot the angle
of R_est_aligned R_gt^T, yaw/roll/pitch its |Euler angles|, x/y/z per axis, scale the step-length error in %),
re_<len>m_* those of sub-trajectories <len> metres long (e.g. re_10m_, re_12.5m_), nees_* only when the estimate
has covariance.

Default relative lengths are rpg's (10..50 % of the ground-truth path length, truncated to cm), so
their key names depend on the ground truth; pass `distances_m` for names that are the same across runs.

Where the numbers differ from rpg_trajectory_evaluation and evo, on purpose, each module says why:
association (associate.py; evo's is not one-to-one), single-frame alignment (align.py), the scale error
(absolute.py), the relative errors' pairs and closeness test (relative.py: evo's RPE agrees to 1e-9).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from toolkit import geometry as geo
from toolkit.errors import InputError
from toolkit.evaluate import align as align_mod
from toolkit.evaluate import metric_names as mn
from toolkit.evaluate.absolute import AbsoluteErrors, absolute_errors
from toolkit.evaluate.align import Alignment
from toolkit.evaluate.associate import Association, associate
from toolkit.evaluate.consistency import Nees, nees
from toolkit.evaluate.relative import RelativeErrors, default_lengths, relative_errors
from toolkit.evaluate.stats import Stats
from toolkit.trajectory import Trajectory


@dataclass(frozen=True, eq=False)
class Evaluation:
    """Everything one evaluation computed."""

    association: Association
    alignment: Alignment
    est_aligned: Trajectory  # matched estimate after alignment (gt is association.gt)
    ate: AbsoluteErrors
    relative: tuple[RelativeErrors, ...]
    nees: Nees | None
    lengths_from_fractions: bool
    warnings: tuple[str, ...] = ()

    @property
    def gt(self) -> Trajectory:
        return self.association.gt

    def relative_at(self, length_m: float) -> RelativeErrors:
        for r in self.relative:
            if abs(r.length_m - length_m) < 1e-9:
                return r
        raise KeyError(length_m)

    def flat(self) -> dict[str, float]:
        """Scalar metrics by stable name (see the module doc)."""
        assoc, al = self.association, self.alignment
        out: dict[str, float] = dict(
            zip(mn.ASSOCIATION_NAMES, (float(assoc.n_gt), float(assoc.n_est), float(assoc.n_matched)), strict=True)
        )
        t = al.translation
        align = (float(al.scale), al.yaw_deg, float(t[0]), float(t[1]), float(t[2]))
        out.update(zip(mn.ALIGNMENT_NAMES, align, strict=True))
        out[mn.ATE_NUM_SAMPLES] = float(self.ate.stats["trans"].num_samples)

        def put(names: tuple[str, ...], st: Stats) -> None:
            for name, stat in zip(names, mn.STAT_ORDER, strict=True):
                out[name] = float(getattr(st, stat))

        for key, names in mn.ATE_NAMES.items():
            put(names, self.ate.stats[key])
        for r in self.relative:
            prefix = mn.length_key(r.length_m)
            out[f"{prefix}_{mn.RELATIVE_NUM_SAMPLES}"] = float(r.num_samples)
            for key, suffixes in mn.RELATIVE_NAMES.items():
                put(tuple(f"{prefix}_{s}" for s in suffixes), r.stats[key])
        if self.nees is not None:
            n = self.nees
            vals = (n.pos_mean, *n.pos_bounds, n.pos_within_95, n.pose_mean, *n.pose_bounds, n.pose_within_95)
            out.update(zip(mn.NEES_NAMES, (*vals, float(n.num_samples)), strict=True))
        return out

    def to_dict(self) -> dict:
        """Nested plain-Python view (for JSON): association, alignment, ate, relative, nees, metrics."""
        return {
            "association": self.association.summary(),
            "alignment": self.alignment.summary(),
            "ate": {k: v.to_dict() for k, v in self.ate.stats.items()},
            "relative": [
                {"length_m": r.length_m, "num_samples": r.num_samples, **{k: v.to_dict() for k, v in r.stats.items()}}
                for r in self.relative
            ],
            "lengths_from_fractions": self.lengths_from_fractions,
            "nees": None if self.nees is None else self.nees.summary(),
            "warnings": list(self.warnings),
            "metrics": self.flat(),
        }


def _aligned_covariance(cov: np.ndarray, al: Alignment) -> np.ndarray:
    b = np.zeros((6, 6))
    b[:3, :3] = al.scale * al.rotation
    b[3:, 3:] = al.rotation
    return b @ cov @ b.T


def evaluate(
    gt: Trajectory,
    est: Trajectory,
    *,
    max_diff_s: float = 0.02,
    offset_s: float = 0.0,
    interpolate: bool = False,
    align: str = "se3",
    align_frames: int = -1,
    distances_m: list[float] | None = None,
    relative: bool = True,
) -> Evaluation:
    """Associate, align and compute ATE, relative errors (rpg definitions) and NEES (module doc)."""
    warnings: list[str] = []
    for name, tr in (("ground truth", gt), ("estimate", est)):
        if len(tr) == 0:
            raise InputError(f"{name} has no poses")
        warnings.extend(tr.meta.get("warnings", ()))
        if not (np.isfinite(tr.p).all() and np.isfinite(tr.q).all()):
            raise InputError(f"{name} has non-finite positions or orientations")
        if not tr.is_sorted():
            warnings.append(f"{name} stamps not in order; sorted them")
    assoc = associate(gt, est, max_diff_s=max_diff_s, offset_s=offset_s, interpolate=interpolate)
    if assoc.n_matched < 2:
        raise InputError(
            f"only {assoc.n_matched} pose matched within {max_diff_s:g} s; need at least 2 "
            f"(ground truth {assoc.n_gt} poses, estimate {assoc.n_est}); check --max-diff / --offset"
        )
    g, e = assoc.gt, assoc.est
    if align_frames > assoc.n_matched:
        warnings.append(f"align frames {align_frames} > {assoc.n_matched} matched poses; used all")
    al = align_mod.align(g.p, g.q, e.p, e.q, align, align_frames)
    if al.degenerate:
        warnings.append(f"{align} alignment is degenerate (positions nearly collinear); rotation is not determined")
    p_al, q_al = al.apply(e.p, e.q)
    cov_al = None if e.cov is None else _aligned_covariance(e.cov, al)
    est_al = replace(e, p=p_al, q=geo.quat_normalize(q_al), cov=cov_al, frame=g.frame)
    ate = absolute_errors(g.t_ns, g.p, g.q, est_al.p, est_al.q)

    rel: tuple[RelativeErrors, ...] = ()
    from_fractions = distances_m is None
    if relative:
        if distances_m is None:
            gt_len = gt.sorted().path_length() if not gt.is_sorted() else gt.path_length()
            if not gt_len > 0:
                raise InputError(
                    "ground truth does not move (path length 0 m): relative errors need travelled "
                    "distance; pass --no-relative"
                )
            lengths = default_lengths(gt_len)
        else:
            lengths = [float(x) for x in distances_m]
        for L in lengths:
            if not (np.isfinite(L) and L > 0):
                raise InputError(f"relative-error lengths must be positive metres, got {L}")
        if not g.path_length() > 0:
            raise InputError(
                "matched ground truth does not move (path length 0 m): relative errors need "
                "travelled distance; pass --no-relative"
            )
        rel = relative_errors(g.p, g.q, e.p, e.q, lengths, scale=al.scale)
        for r in rel:
            if r.num_samples == 0:
                warnings.append(
                    f"no sub-trajectory of {r.length_m:g} m (+-20 %) in the matched ground truth "
                    f"({g.path_length():.1f} m)"
                )
    consistency = None
    if cov_al is not None:
        consistency = nees(g.t_ns, g.p, g.q, est_al.p, est_al.q, cov_al)
    return Evaluation(
        association=assoc,
        alignment=al,
        est_aligned=est_al,
        ate=ate,
        relative=rel,
        nees=consistency,
        lengths_from_fractions=from_fractions,
        warnings=tuple(warnings),
    )
