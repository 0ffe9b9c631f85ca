"""Vehicle fitting: an oriented box per car-sized cluster, mapped to the lead vehicle's body origin, with a covariance.

1. Rectangle search (Zhang et al., "Efficient L-shape fitting for vehicle detection using laser scanners",
   2017): the rectangle orientation theta in [0, 90) deg maximizing the closeness criterion (points near
   an edge score high), coarse then fine, on at most max_search_points of the cluster.
2. Refinement: the faces turned to the sensor (one or two) get a least-squares line each, its offset
   drifting linearly with the points' firing time (a face seen on both sides of the revolution's seam, or
   by two sensors of a merged rig, up to 0.16 s apart, has moved by the relative motion; the drift has a
   ridge prior, relative_speed_sigma_mps, and the points are moved back to the cluster's mean firing time
   by it); theta moves by their information-weighted angle; the same fits give the yaw variance
   s^2 C_slope per face (C: the inverse normal matrix, so a slope confounded with the drift is as uncertain
   as it is), s the face's residual spread pooled with the prior surface_sigma_m.
3. Heading: of the four headings theta + k 90 deg whose seen extents fit the model's (a side longer than
   the model width is a length), the one closest to a prior: the V2V-predicted heading of the smart
   vehicle if given, otherwise the follower's own heading (traffic on the same road). A cluster that fits
   none (longer and wider than the model: a larger vehicle, or the lead and a parked car merged into one
   cluster at range) gives no box: a miss rather than a box metres off.
4. Vehicle model (params.VehicleModel): along each box axis, the near face's line plus half the model
   extent when that face has points (its offset is far better known than where the returns along the
   other face stop); else the middle of both ends when both are seen; else the near end plus half the model
   extent. An end is where the returns stop: each scan line (a ring of one sensor) that reaches it leaves a
   gap to the body's edge uniform over one ring's return spacing (the azimuth step times the range, over the
   incidence), the lines' phases independent (several sensors, tilted rings), so the outermost return lies
   inside the edge by the nearest of m such gaps, m the lines that reach the end (counted in the points):
   mean s / (m + 1), variance m s^2 / ((m + 1)^2 (m + 2)): one line at a far car's edge, several at a near
   one's. The range noise moves each return along its ray: across a face it is the face fit's spread,
   along the axis that times the line of sight's component along it (largest at a near car's edges). The
   variance also holds the face fit, the model's extent uncertainty, and how well the box's time is known
   (time_sigma_s: the body moves by the faces' fitted relative speed). A cluster without a return below the
   windows is the cabin seen alone: fitted as the model's cabin box (shorter, narrower, its centre behind the
   body's), not as the body.
5. Body origin o = c - R(psi) box_center; its (x, y, yaw) covariance is J diag(sigma_u^2, sigma_v^2 in
   the box frame, sigma_yaw^2) J^T, the yaw's column taken about the anchor (the seen faces' lines, or the
   middle of the seen extents: what the points fix), not the box centre: seen from behind, a heading error
   turns the body about its rear face, so the origin's lateral error follows the yaw error's sign.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from toolkit.detect.params import FitParams, VehicleModel

BODY_BAND_M = 0.1  # a cluster whose lowest return is above lower_body_top_m - this saw the cabin only
PRIOR_DOF = 4.0  # weight of surface_sigma_m, in points, against a face's own residuals
MIN_GAP_M = 0.004  # positions along an edge closer than this are one (returns of one azimuth, several rings)
N_LINES = 32  # a sensor's rings interleave at most this finely within one ring's return spacing (32 lasers): an end's
# lines are told apart down to min(MIN_GAP_M, spacing / N_LINES)


@dataclass(frozen=True)
class Boxes:
    """Fitted vehicle boxes of one revolution, in the follower's body frame (K rows)."""

    cluster: np.ndarray  # (K,) int32 cluster label
    n_points: np.ndarray  # (K,) int32
    n_faces: np.ndarray  # (K,) int32 visible faces with points (0, 1, 2)
    range_m: np.ndarray  # (K,) distance from the sensor to the box centre
    center_xy: np.ndarray  # (K, 2) box centre
    yaw_rad: np.ndarray  # (K,) heading of the box's length axis
    extent_m: np.ndarray  # (K, 2) seen extents along the length and width axes
    top_z_m: np.ndarray  # (K,) highest point
    origin: np.ndarray  # (K, 3) the vehicle's body origin (x, y, z) by the vehicle model
    cov: np.ndarray  # (K, 3, 3) covariance of (origin x, origin y, yaw)
    t_s: np.ndarray  # (K,) when the pose holds: s after the revolution's stamp (mean firing time)
    cabin_only: np.ndarray  # (K,) bool: no return from below the windows (the cabin seen only)

    def __len__(self) -> int:
        return len(self.cluster)


@nb.njit(cache=True, inline="always")
def _extents(px, py, c, s):
    a0 = np.inf
    a1 = -np.inf
    b0 = np.inf
    b1 = -np.inf
    for i in range(px.shape[0]):
        a = px[i] * c + py[i] * s
        b = -px[i] * s + py[i] * c
        a0 = min(a0, a)
        a1 = max(a1, a)
        b0 = min(b0, b)
        b1 = max(b1, b)
    return a0, a1, b0, b1


@nb.njit(cache=True)
def _closeness(px: np.ndarray, py: np.ndarray, theta: float, d0: float) -> float:
    c = np.cos(theta)
    s = np.sin(theta)
    n = px.shape[0]
    a0, a1, b0, b1 = _extents(px, py, c, s)
    score = 0.0
    for i in range(n):
        a = px[i] * c + py[i] * s
        b = -px[i] * s + py[i] * c
        d = min(min(a1 - a, a - a0), min(b1 - b, b - b0))
        score += 1.0 / max(d, d0)
    return score


@nb.njit(cache=True)
def _search_theta(px: np.ndarray, py: np.ndarray, coarse: float, fine: float) -> float:
    best = 0.0
    best_s = -1.0
    n_c = int(np.ceil(0.5 * np.pi / coarse))
    for k in range(n_c):
        th = k * coarse
        sc = _closeness(px, py, th, 0.01)
        if sc > best_s:
            best_s = sc
            best = th
    center = best
    n_f = int(np.ceil(0.5 * coarse / fine))
    for k in range(-n_f, n_f + 1):
        th = center + k * fine
        sc = _closeness(px, py, th, 0.01)
        if sc > best_s:
            best_s = sc
            best = th
    return best


@nb.njit(cache=True)
def _near(s_proj: float, lo: float, hi: float) -> float:
    """The end of [lo, hi] facing a sensor at s_proj, or nan when the sensor is alongside."""
    if s_proj < lo:
        return lo
    if s_proj > hi:
        return hi
    return np.nan


@nb.njit(cache=True)
def _line_time_fit(n, s_t, s_tt, s_b, s_bb, s_bt, s_a, s_aa, s_ab, s_at, lam, out, o):
    """Least squares a = alpha + beta (b - mean b) + gamma t of one face from its sums (t: firing time after the
    cluster's reference time; gamma, the relative speed along the face's normal, has the ridge lam). Writes (beta,
    1 / C_beta, -, alpha, rms residual, gamma, C_alpha) at out[o:], C the inverse normal matrix (var = sigma^2 C)."""
    mb = s_b / n
    sbb = s_bb - n * mb * mb
    sbt = s_bt - mb * s_t
    sab = s_ab - mb * s_a
    # normal matrix [[n, 0, s_t], [0, sbb, sbt], [s_t, sbt, s_tt + lam]]
    m00 = n
    m02 = s_t
    m11 = sbb
    m12 = sbt
    m22 = s_tt + lam
    det = m00 * (m11 * m22 - m12 * m12) - m02 * m02 * m11
    if sbb <= 1e-9 * n or det <= 0.0:
        return
    c00 = (m11 * m22 - m12 * m12) / det
    c01 = (m02 * m12) / det
    c02 = -(m02 * m11) / det
    c11 = (m00 * m22 - m02 * m02) / det
    c12 = -(m00 * m12) / det
    c22 = (m00 * m11) / det
    alpha = c00 * s_a + c01 * sab + c02 * s_at
    beta = c01 * s_a + c11 * sab + c12 * s_at
    gamma = c02 * s_a + c12 * sab + c22 * s_at
    # residual sum of squares (the ridge term's pseudo-observation left out)
    rss = (
        s_aa
        - 2.0 * (alpha * s_a + beta * sab + gamma * s_at)
        + alpha * alpha * n
        + beta * beta * sbb
        + gamma * gamma * s_tt
        + 2.0 * alpha * gamma * s_t
        + 2.0 * beta * gamma * sbt
    )
    out[o] = beta
    out[o + 1] = 1.0 / c11
    out[o + 3] = alpha
    out[o + 4] = np.sqrt(max(rss, 0.0) / max(n - 3, 1))
    out[o + 5] = gamma
    out[o + 6] = c00


@nb.njit(cache=True)
def _face_fits(px, py, pz, ph, pt, z_cut, h_cut, c, s, a_near, b_near, band, band_up, lam):
    """Least-squares lines of the two near faces in the (e1, e2) frame of angle atan2(s, c), each offset drifting
    linearly in the firing time `pt` (module step 2). Returns 16 values, (dtheta, 1 / C_slope, n, offset at the mean
    along-face position and time 0, rms residual, offset rate m/s, C_offset, -) for face A (e1 = a_near) then face B
    (e2 = b_near). Points above z_cut (a roof seen from above) join no face; higher than h_cut above the ground `ph`
    (the cabin, set in from the lower body's faces), only within band_up of a face's line."""
    n = px.shape[0]
    sa = saa = st = stt = sat = ta = taa = tat = 0.0
    sb = sbb = su = suu = sbu = tb = tbb = tbt = 0.0
    ua = ub = 0.0
    na = 0
    nb_ = 0
    a_ref = a_near if not np.isnan(a_near) else 0.0
    b_ref = b_near if not np.isnan(b_near) else 0.0
    for i in range(n):
        if pz[i] > z_cut:
            continue
        a = px[i] * c + py[i] * s
        b = -px[i] * s + py[i] * c
        da = abs(a - a_near) if not np.isnan(a_near) else np.inf
        db = abs(b - b_near) if not np.isnan(b_near) else np.inf
        t = pt[i]
        bnd = band_up if ph[i] > h_cut else band
        if da < bnd and da <= db:
            na += 1
            x = a - a_ref
            sa += x
            saa += x * x
            st += b
            stt += b * b
            sat += x * b
            ta += t
            taa += t * t
            tat += t * b
            ua += x * t
        elif db < bnd:
            nb_ += 1
            x = b - b_ref
            sb += x
            sbb += x * x
            su += a
            suu += a * a
            sbu += a * x
            tb += t
            tbb += t * t
            tbt += t * a
            ub += x * t
    out = np.full(16, np.nan)
    out[2] = na
    out[10] = nb_
    if na >= 3:
        # face A: offset a along e1 as a function of b (along the face) and t
        _line_time_fit(na, ta, taa, st, stt, tat, sa, saa, sat, ua, lam, out, 0)
        out[0] = -out[0]  # a = a0 - dtheta * b
        out[3] += a_ref
    if nb_ >= 3:
        _line_time_fit(nb_, tb, tbb, su, suu, tbt, sb, sbb, sbu, ub, lam, out, 8)
        out[11] += b_ref  # b = b0 + dtheta * a
    return out


@nb.njit(cache=True)
def _anchor(lo, hi, spacing, model_ext, full_frac):
    """Where along an axis without a face the points fix the box: the near end when only it is seen (the centre
    is placed from it by the model), else the middle of the seen extent."""
    near = _near(0.0, lo, hi)
    if np.isnan(near) or hi - lo + spacing >= full_frac * model_ext:
        return 0.5 * (lo + hi)
    return near


@nb.njit(cache=True)
def _axis_lines(px, py, c, s, window, min_gap, line_gap):
    """(mean gap, low-end lines, high-end lines) of the points projected on (c, s): the mean spacing of positions
    more than min_gap apart (closer: one azimuth's rings; inf with fewer than three), and at each end the positions
    more than line_gap apart within `window` (one ring's return spacing) of it: one per scan line reaching it."""
    n = px.shape[0]
    w = np.empty(n)
    for i in range(n):
        w[i] = px[i] * c + py[i] * s
    w.sort()
    gaps = 0
    for i in range(1, n):
        if w[i] - w[i - 1] > min_gap:
            gaps += 1
    gap = np.inf if gaps < 2 else (w[n - 1] - w[0]) / gaps
    m_lo = 1
    last = w[0]
    for i in range(1, n):
        if w[i] - w[0] >= window:
            break
        if w[i] - last > line_gap:
            m_lo += 1
            last = w[i]
    m_hi = 1
    last = w[n - 1]
    for i in range(n - 2, -1, -1):
        if w[n - 1] - w[i] >= window:
            break
        if last - w[i] > line_gap:
            m_hi += 1
            last = w[i]
    return gap, m_lo, m_hi


@nb.njit(cache=True)
def _end_moments(m, spacing, along_sigma):
    """(mean, variance) of how far inside the body's edge its outermost return lies, m scan lines reaching it with
    returns `spacing` apart (the nearest of m uniform gaps, module step 4), plus the range noise along the axis."""
    mean = spacing / (m + 1.0)
    var = m * spacing * spacing / ((m + 1.0) * (m + 1.0) * (m + 2.0))
    return mean, var + along_sigma * along_sigma


@nb.njit(cache=True)
def _axis_center(
    lo, hi, face_n, face_mean, face_sigma2, spacing, e_lo, v_lo, e_hi, v_hi, model_ext, model_sigma, full_frac, corner
):
    """(centre, variance) along one box axis by module step 4; an end is its outermost return moved out by e_lo
    (e_hi) of variance v_lo (v_hi) (_end_moments); `spacing`, the returns' mean spacing, says whether both ends are
    seen; both seen farther apart than the model extent: the middle uncertain by half the excess."""
    ext = hi - lo + spacing
    near = _near(0.0, lo, hi)
    corner2 = corner * corner
    if np.isnan(near) or (face_n == 0 and ext >= full_frac * model_ext):
        mid = 0.5 * ((lo - e_lo) + (hi + e_hi))
        # seen longer than the model: one end is not the body's (a neighbour's returns merged in), which one is
        # unknown, so the middle is off by up to half the excess
        over = max(hi - lo - model_ext, 0.0)
        var = 0.25 * (v_lo + v_hi) + 0.5 * corner2 + 0.25 * over * over
        if ext >= full_frac * model_ext:
            return mid, var
        miss = max(model_ext - ext, 0.0)
        return mid, miss * miss / 12.0 + var
    sign = 1.0 if near == lo else -1.0  # the box extends away from the sensor
    if face_n > 0:
        pos = face_mean
        var = face_sigma2 + corner2
    elif sign > 0:
        pos = lo - e_lo
        var = v_lo + corner2
    else:
        pos = hi + e_hi
        var = v_hi + corner2
    return pos + sign * 0.5 * model_ext, var + 0.25 * model_sigma * model_sigma


@nb.njit(cache=True)
def _fit_all(x, y, z, h, t, labels, n_clusters, sx, sy, yaw_prior, ip, fp, out_i, out_f, out_cov):
    """Every car-sized cluster's box (the module's steps) into out_i (cluster, n_points, n_faces), out_f (range,
    centre x, y, yaw, extents u, v, top z, origin x, y, z, t_s, cabin) and out_cov; returns how many. ip, fp: the
    int and float params in fit_boxes' order."""
    n = x.shape[0]
    counts = np.zeros(n_clusters + 1, dtype=np.int64)
    for i in range(n):
        counts[labels[i] + 1] += 1
    for k in range(n_clusters):
        counts[k + 1] += counts[k]
    order = np.empty(n, dtype=np.int64)
    fill = counts[:-1].copy()
    for i in range(n):
        lab = labels[i]
        order[fill[lab]] = i
        fill[lab] += 1
    (
        max_ext,
        min_ext,
        min_hspan,
        coarse,
        fine,
        band,
        full_frac,
        sigma_s0,
        daz,
        corner,
        yaw_floor,
        length,
        width,
        height,
        bcx,
        bcy,
        bcz,
        sig_l,
        sig_w,
        slack,
        roof_band,
        max_bottom,
        body_top,
        cab_len,
        cab_wid,
        min_top,
        lam,
        cab_dx,
        cab_sig,
        time_sigma,
    ) = fp
    min_points, min_face, max_search = ip
    k_out = 0
    for lab in range(n_clusters):
        i0 = counts[lab]
        i1 = counts[lab + 1]
        m = i1 - i0
        if m < min_points:
            continue
        px0 = np.empty(m)
        py0 = np.empty(m)
        pz = np.empty(m)
        ph = np.empty(m)
        pt = np.empty(m)
        x0 = y0 = zlo = hlo = np.inf
        x1 = y1 = zhi = hhi = -np.inf
        t_ref = 0.0
        for j in range(m):
            i = order[i0 + j]
            px0[j] = x[i] - sx
            py0[j] = y[i] - sy
            pz[j] = z[i]
            ph[j] = h[i]
            pt[j] = t[i]
            t_ref += t[i]
            x0 = min(x0, px0[j])
            x1 = max(x1, px0[j])
            y0 = min(y0, py0[j])
            y1 = max(y1, py0[j])
            zlo = min(zlo, z[i])
            zhi = max(zhi, z[i])
            hlo = min(hlo, h[i])
            hhi = max(hhi, h[i])
        span = max(x1 - x0, y1 - y0)
        if span > max_ext or span < min_ext or zhi - zlo < min_hspan or hlo > max_bottom or hhi < min_top:
            continue
        t_ref /= m
        for j in range(m):
            pt[j] -= t_ref
        px = px0.copy()
        py = py0.copy()
        z_cut = zhi - roof_band if zhi - zlo > 3.0 * roof_band else np.inf
        # the faces are the lower body's (full length and width) when it is seen: the cabin's sides are set in from
        # them, so above the lower body a return joins a face within half that inset only (a cabin's would pull a
        # side face's line inwards; a body without one keeps its upper returns); a cabin seen alone gives the faces
        cabin = hlo > body_top - BODY_BAND_M
        h_cut = np.inf if cabin else body_top
        inset = 0.5 * (width - cab_wid)  # the cabin's sides from the lower body's
        band_up = min(band, 0.5 * inset) if inset > 0.0 else band
        # 1. rectangle search, 2. refinement by the near faces' lines (sensor at the origin of px, py), each
        # face's offset drifting with the firing time: the points are moved back to t_ref by the drift found
        if m > max_search:  # the search on an even subsample; the line fits below use every point
            step = (m + max_search - 1) // max_search
            th = _search_theta(px[::step].copy(), py[::step].copy(), coarse, fine)
        else:
            th = _search_theta(px, py, coarse, fine)
        ff = np.full(16, np.nan)
        vx = vy = 0.0
        for _ in range(3):
            c = np.cos(th)
            s = np.sin(th)
            a0, a1, b0, b1 = _extents(px, py, c, s)
            ff = _face_fits(
                px, py, pz, ph, pt, z_cut, h_cut, c, s, _near(0.0, a0, a1), _near(0.0, b0, b1), band, band_up, lam
            )
            ok_a = ff[2] >= min_face and not np.isnan(ff[1])
            ok_b = ff[10] >= min_face and not np.isnan(ff[9])
            wa = ff[1] if ok_a else 0.0
            wb = ff[9] if ok_b else 0.0
            if wa + wb <= 0.0:
                break
            d = ((wa * ff[0]) if wa > 0 else 0.0) + ((wb * ff[8]) if wb > 0 else 0.0)
            th += d / (wa + wb)
            va = ff[5] if ok_a else 0.0  # drift along e1 (face A's normal), along e2 (face B's)
            vb = ff[13] if ok_b else 0.0
            vx += va * c - vb * s
            vy += va * s + vb * c
            for j in range(m):
                px[j] = px0[j] - vx * pt[j]
                py[j] = py0[j] - vy * pt[j]
        c = np.cos(th)
        s = np.sin(th)
        a0, a1, b0, b1 = _extents(px, py, c, s)
        ff = _face_fits(
            px, py, pz, ph, pt, z_cut, h_cut, c, s, _near(0.0, a0, a1), _near(0.0, b0, b1), band, band_up, lam
        )
        na = int(ff[2]) if ff[2] >= min_face and not np.isnan(ff[1]) else 0
        nbf = int(ff[10]) if ff[10] >= min_face and not np.isnan(ff[9]) else 0
        # each face's spread about its line: its residuals pooled with the prior (PRIOR_DOF pseudo-points)
        sig_a = sigma_s0
        if na > 3 and not np.isnan(ff[4]):
            sig_a = np.sqrt(((na - 3) * ff[4] ** 2 + PRIOR_DOF * sigma_s0**2) / (na - 3 + PRIOR_DOF))
        sig_b = sigma_s0
        if nbf > 3 and not np.isnan(ff[12]):
            sig_b = np.sqrt(((nbf - 3) * ff[12] ** 2 + PRIOR_DOF * sigma_s0**2) / (nbf - 3 + PRIOR_DOF))
        info = 0.0
        if na > 0:
            info += ff[1] / (sig_a * sig_a)
        if nbf > 0:
            info += ff[9] / (sig_b * sig_b)
        yaw_var = (1.0 / info if info > 0 else (20.0 * np.pi / 180.0) ** 2) + yaw_floor * yaw_floor
        # 3. heading: theta + k 90 deg, the feasible one closest to the prior (none: the follower's heading);
        # no feasible heading: no box
        ext_a = a1 - a0
        ext_b = b1 - b0
        # feasible headings: the seen extents fit the model's (a seen side longer than the width is a length)
        prior = 0.0 if np.isnan(yaw_prior) else yaw_prior
        best_k = 0
        best_d = np.inf
        for k in range(4):
            eu = ext_a if k % 2 == 0 else ext_b
            ev = ext_b if k % 2 == 0 else ext_a
            if eu > length + slack or ev > width + slack:
                continue
            dk = (th + k * 0.5 * np.pi - prior + np.pi) % (2.0 * np.pi) - np.pi
            if abs(dk) < best_d:
                best_d = abs(dk)
                best_k = k
        if best_d == np.inf:
            continue  # larger than the model both ways: another vehicle, or two objects in one cluster
        yaw = (th + best_k * 0.5 * np.pi + np.pi) % (2.0 * np.pi) - np.pi
        # 4. the box axes u (length), v (width) in terms of e1, e2 and the faces along them
        if best_k % 2 == 0:
            lo_u, hi_u, lo_v, hi_v = a0, a1, b0, b1
            fu_n, fu_mean, fu_var = na, ff[3], sig_a * sig_a * ff[6]
            fv_n, fv_mean, fv_var = nbf, ff[11], sig_b * sig_b * ff[14]
        else:
            lo_u, hi_u, lo_v, hi_v = b0, b1, a0, a1
            fu_n, fu_mean, fu_var = nbf, ff[11], sig_b * sig_b * ff[14]
            fv_n, fv_mean, fv_var = na, ff[3], sig_a * sig_a * ff[6]
        sgn_u = 1.0 if best_k in (0, 1) else -1.0  # e-axis orientation relative to u, v
        if sgn_u < 0:
            lo_u, hi_u = -hi_u, -lo_u
            lo_v, hi_v = -hi_v, -lo_v
            fu_mean = -fu_mean
            fv_mean = -fv_mean
        if best_k == 1 or best_k == 3:  # v = -e1 when u = e2 (k = 1), v = e1 when u = -e2 (k = 3)
            lo_v, hi_v = -hi_v, -lo_v
            fv_mean = -fv_mean
        cu_ = 0.5 * (lo_u + hi_u)
        cv_ = 0.5 * (lo_v + hi_v)
        rng = np.sqrt(cu_ * cu_ + cv_ * cv_)
        # incidence of the line of sight on the faces: spacing of returns along each face
        dir_u = abs(cu_) / max(rng, 1e-6)  # |d . u|
        dir_v = abs(cv_) / max(rng, 1e-6)
        cy_ = np.cos(yaw)
        sy_ = np.sin(yaw)
        # the spacing of one ring's returns at this range and incidence, or the finer one the points show
        ring_u = rng * daz / max(dir_v, 0.2)  # one ring's return spacing along u, along v
        ring_v = rng * daz / max(dir_u, 0.2)
        gap_u, m_ulo, m_uhi = _axis_lines(px, py, cy_, sy_, ring_u, MIN_GAP_M, min(MIN_GAP_M, ring_u / N_LINES))
        gap_v, m_vlo, m_vhi = _axis_lines(px, py, -sy_, cy_, ring_v, MIN_GAP_M, min(MIN_GAP_M, ring_v / N_LINES))
        spacing_u = min(ring_u, gap_u)  # the spacing the points show (whether both ends are seen)
        spacing_v = min(ring_v, gap_v)
        # each end: the scan lines reaching it (m), the gap to the edge they leave (_end_moments), and the range
        # noise along the axis (sigma times the line of sight's component along it, at that end)
        e_ulo, v_ulo = _end_moments(m_ulo, ring_u, sigma_s0 * abs(lo_u) / max(np.hypot(lo_u, cv_), 1e-6))
        e_uhi, v_uhi = _end_moments(m_uhi, ring_u, sigma_s0 * abs(hi_u) / max(np.hypot(hi_u, cv_), 1e-6))
        e_vlo, v_vlo = _end_moments(m_vlo, ring_v, sigma_s0 * abs(lo_v) / max(np.hypot(cu_, lo_v), 1e-6))
        e_vhi, v_vhi = _end_moments(m_vhi, ring_v, sigma_s0 * abs(hi_v) / max(np.hypot(cu_, hi_v), 1e-6))
        if cabin and na + nbf == 0:
            continue  # a few returns through the glass, no face: no pose worth a box
        # no return from below the windows: what is seen is the cabin, a box shorter and narrower than the body,
        # its centre cab_dx along the length from the body box's (the model of the cabin takes the body's place)
        m_len, m_wid = (cab_len, cab_wid) if cabin else (length, width)
        s_len, s_wid = (cab_sig, cab_sig) if cabin else (sig_l, sig_w)
        bcx_m = bcx + cab_dx if cabin else bcx
        # how far the surface the returns stop at may be off the box: the body's corners, or the cabin's glass
        # (porous, dark: its returns stop anywhere up to cabin_sigma_m short of the cabin's edges)
        end_sig = cab_sig if cabin else corner
        cu, var_u = _axis_center(
            lo_u, hi_u, fu_n, fu_mean, fu_var, spacing_u, e_ulo, v_ulo, e_uhi, v_uhi, m_len, s_len, full_frac, end_sig
        )
        cv, var_v = _axis_center(
            lo_v, hi_v, fv_n, fv_mean, fv_var, spacing_v, e_vlo, v_vlo, e_vhi, v_vhi, m_wid, s_wid, full_frac, end_sig
        )
        # when the points were seen is known to time_sigma_s only: the body moved by the faces' fitted relative
        # speed (vx, vy, sensor frame) times that along each axis
        var_u += (time_sigma * (vx * cy_ + vy * sy_)) ** 2
        var_v += (time_sigma * (-vx * sy_ + vy * cy_)) ** 2
        # centre in the follower frame: cu along u = (cos yaw, sin yaw), cv along v = (-sin yaw, cos yaw)
        cx = sx + cu * cy_ - cv * sy_
        cyy = sy + cu * sy_ + cv * cy_
        # 5. body origin and covariance
        ox = cx - (cy_ * bcx_m - sy_ * bcy)
        oy = cyy - (sy_ * bcx_m + cy_ * bcy)
        oz = zhi - (bcz + 0.5 * height)
        # the yaw's lever: what was measured is where the seen faces are (the near faces' lines, or the middle of
        # the seen extents), the anchor; the centre and the origin are placed from it along the box axes, so a
        # heading error moves the origin by the anchor-to-origin arm, not by the centre's box_center_m
        a_u = fu_mean if fu_n > 0 else _anchor(lo_u, hi_u, spacing_u, m_len, full_frac)
        a_v = fv_mean if fv_n > 0 else _anchor(lo_v, hi_v, spacing_v, m_wid, full_frac)
        wx = bcx_m + (a_u - cu)  # the anchor from the body origin, box frame
        wy = bcy + (a_v - cv)
        j0 = sy_ * wx + cy_ * wy  # d ox / d yaw (anchor fixed)
        j1 = -(cy_ * wx - sy_ * wy)  # d oy / d yaw
        sxx = cy_ * cy_ * var_u + sy_ * sy_ * var_v
        syy = sy_ * sy_ * var_u + cy_ * cy_ * var_v
        sxy = cy_ * sy_ * (var_u - var_v)
        out_cov[k_out, 0, 0] = sxx + j0 * j0 * yaw_var
        out_cov[k_out, 1, 1] = syy + j1 * j1 * yaw_var
        out_cov[k_out, 0, 1] = out_cov[k_out, 1, 0] = sxy + j0 * j1 * yaw_var
        out_cov[k_out, 0, 2] = out_cov[k_out, 2, 0] = j0 * yaw_var
        out_cov[k_out, 1, 2] = out_cov[k_out, 2, 1] = j1 * yaw_var
        out_cov[k_out, 2, 2] = yaw_var
        out_i[k_out, 0] = lab
        out_i[k_out, 1] = m
        out_i[k_out, 2] = (na > 0) + (nbf > 0)
        out_f[k_out, 0] = np.sqrt((cx - sx) ** 2 + (cyy - sy) ** 2)
        out_f[k_out, 1] = cx
        out_f[k_out, 2] = cyy
        out_f[k_out, 3] = yaw
        out_f[k_out, 4] = hi_u - lo_u
        out_f[k_out, 5] = hi_v - lo_v
        out_f[k_out, 6] = zhi
        out_f[k_out, 7] = ox
        out_f[k_out, 8] = oy
        out_f[k_out, 9] = oz
        out_f[k_out, 10] = t_ref
        out_f[k_out, 11] = 1.0 if cabin else 0.0
        k_out += 1
    return k_out


def fit_boxes(
    xyz: np.ndarray,
    height_m: np.ndarray,
    labels: np.ndarray,
    n_clusters: int,
    sensor_xy: tuple[float, float],
    fit: FitParams,
    vehicle: VehicleModel,
    yaw_prior_rad: float | None = None,
    t_rel_s: np.ndarray | None = None,
) -> Boxes:
    """Vehicle boxes of the car-sized clusters among `labels` of obstacle points `xyz` (N, 3) with their
    heights above the ground `height_m` (N,), seen from a sensor at `sensor_xy` (body frame);
    `yaw_prior_rad` picks among the four headings (see the module); `t_rel_s` (N,): each point's firing time
    after the revolution's stamp (None: all at the stamp), so a face seen at several times is fitted as moving."""
    x = np.ascontiguousarray(xyz[:, 0], dtype=np.float64)
    y = np.ascontiguousarray(xyz[:, 1], dtype=np.float64)
    z = np.ascontiguousarray(xyz[:, 2], dtype=np.float64)
    h = np.ascontiguousarray(height_m, dtype=np.float64)
    t = np.zeros(len(x)) if t_rel_s is None else np.ascontiguousarray(t_rel_s, dtype=np.float64)
    ip = np.array([fit.min_points, fit.min_face_points, fit.max_search_points], dtype=np.int64)
    fp = np.array(
        [
            fit.max_extent_m,
            fit.min_extent_m,
            fit.min_height_span_m,
            np.radians(fit.coarse_step_deg),
            np.radians(fit.fine_step_deg),
            fit.face_band_m,
            fit.full_extent_fraction,
            fit.surface_sigma_m,
            np.radians(fit.azimuth_step_deg),
            fit.corner_sigma_m,
            np.radians(fit.yaw_floor_deg),
            vehicle.length_m,
            vehicle.width_m,
            vehicle.height_m,
            *vehicle.box_center_m,
            vehicle.length_sigma_m,
            vehicle.width_sigma_m,
            fit.extent_slack_m,
            fit.roof_band_m,
            fit.max_bottom_m,
            vehicle.lower_body_top_m,
            vehicle.cabin_length_m,
            vehicle.cabin_width_m,
            fit.min_top_m,
            (fit.surface_sigma_m / fit.relative_speed_sigma_mps) ** 2,
            vehicle.cabin_center_x_m,
            vehicle.cabin_sigma_m,
            fit.time_sigma_s,
        ],
        dtype=np.float64,
    )
    out_i = np.empty((n_clusters, 3), dtype=np.int32)
    out_f = np.empty((n_clusters, 12))
    out_cov = np.zeros((n_clusters, 3, 3))
    prior = np.nan if yaw_prior_rad is None else float(yaw_prior_rad)
    sx, sy = float(sensor_xy[0]), float(sensor_xy[1])
    k = _fit_all(x, y, z, h, t, labels.astype(np.int32), int(n_clusters), sx, sy, prior, ip, fp, out_i, out_f, out_cov)
    out_i, out_f, out_cov = out_i[:k], out_f[:k], out_cov[:k]
    return Boxes(
        cluster=out_i[:, 0].copy(),
        n_points=out_i[:, 1].copy(),
        n_faces=out_i[:, 2].copy(),
        range_m=out_f[:, 0].copy(),
        center_xy=out_f[:, 1:3].copy(),
        yaw_rad=out_f[:, 3].copy(),
        extent_m=out_f[:, 4:6].copy(),
        top_z_m=out_f[:, 6].copy(),
        origin=out_f[:, 7:10].copy(),
        cov=out_cov.copy(),
        t_s=out_f[:, 10].copy(),
        cabin_only=out_f[:, 11] > 0.5,
    )
