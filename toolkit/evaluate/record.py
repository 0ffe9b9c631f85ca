"""Log an Evaluation to a Rerun .rrd recording (rerun imported lazily; columnar `send_columns`).

Entities: `world/ground_truth` and `world/estimate` (aligned) as static line strips plus
per-stamp Points3D columns; `errors/ate/trans_m`, `errors/ate/rot_deg`, `errors/ate/yaw_deg`,
`errors/ate/{x,y,z}_m`, `errors/nees/{pos,pose}` as Scalars columns. Timeline `time`:
int64 ns stamps (as numpy datetime64[ns], so no float rounding).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from toolkit.evaluate.api import Evaluation
from toolkit.io.atomic import atomic_output

TIMELINE = "time"


def write_recording(ev: Evaluation, path: str | Path, *, force: bool = False, application_id: str = "toolkit") -> Path:
    """Write the aligned trajectories and error series of `ev` to `path` (.rrd), atomically."""
    import rerun as rr

    target = Path(path)
    with atomic_output(target, force=force) as tmp:
        rec = rr.RecordingStream(application_id, recording_id=f"evaluate-{target.stem}")
        rec.save(tmp)
        t = ev.gt.t_ns.astype("datetime64[ns]")
        time = rr.TimeColumn(TIMELINE, timestamp=t)
        gt_p, es_p = ev.gt.p, ev.est_aligned.p
        rec.log("world/ground_truth/path", rr.LineStrips3D([gt_p], colors=[[40, 40, 40]]), static=True)
        rec.log("world/estimate/path", rr.LineStrips3D([es_p], colors=[[30, 90, 230]]), static=True)
        rec.send_columns("world/ground_truth/pose", indexes=[time], columns=rr.Points3D.columns(positions=gt_p))
        rec.send_columns("world/estimate/pose", indexes=[time], columns=rr.Points3D.columns(positions=es_p))
        series = {
            "errors/ate/trans_m": ev.ate.trans_m,
            "errors/ate/rot_deg": ev.ate.rot_deg,
            "errors/ate/yaw_deg": ev.ate.rpy_deg[:, 2],
            "errors/ate/x_m": ev.ate.trans_vec_m[:, 0],
            "errors/ate/y_m": ev.ate.trans_vec_m[:, 1],
            "errors/ate/z_m": ev.ate.trans_vec_m[:, 2],
        }
        if ev.nees is not None:
            for name, vals in (("errors/nees/pos", ev.nees.pos), ("errors/nees/pose", ev.nees.pose)):
                ok = np.isfinite(vals)
                nt = rr.TimeColumn(TIMELINE, timestamp=ev.nees.t_ns[ok].astype("datetime64[ns]"))
                rec.send_columns(name, indexes=[nt], columns=rr.Scalars.columns(scalars=vals[ok]))
        for name, vals in series.items():
            rec.send_columns(name, indexes=[time], columns=rr.Scalars.columns(scalars=np.asarray(vals, np.float64)))
        for r in ev.relative:
            if r.num_samples == 0:
                continue
            rt = rr.TimeColumn(TIMELINE, timestamp=ev.gt.t_ns[r.end_index].astype("datetime64[ns]"))
            base = f"errors/relative/{r.length_m:g}m"
            rec.send_columns(f"{base}/trans_m", indexes=[rt], columns=rr.Scalars.columns(scalars=r.trans_m))
            rec.send_columns(f"{base}/yaw_deg", indexes=[rt], columns=rr.Scalars.columns(scalars=r.yaw_deg))
        rec.flush()
        rec.disconnect()
    return target
