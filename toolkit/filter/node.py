"""The offline robot_localization node: orders measurements as the ROS node would, then runs the kernel.

Scheduling depends only on times (arrival, stamp, timer ticks), never on the filter state, so it is
computed first as a list of operations (kernel.OP_*), then executed by one compiled call.

Timer mode reproduces `ekf_localization_node` playing a bag with sim time: messages are delivered by
record time, queued by header stamp (a priority queue), and at every tick (each 1/frequency of bag
time, from the first message on) all queued measurements stamped up to the tick are processed in stamp
order. With `smooth_lagged_data`, a measurement older than the filter's last one reverts the filter to
the saved state before it and re-processes the history (`history_length` seconds kept); without it, it
is corrected without prediction. With an empty queue and no measurement for `sensor_timeout`, or always
with `predict_to_current_time`, the state is predicted to the tick. The state is published when its
stamp is newer than the last published one (or always, with `permit_corrected_publication`).

Per-message mode processes every measurement in stamp order and publishes after each distinct stamp.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from toolkit.filter import kernel as K
from toolkit.filter.config import EkfConfig


@dataclass(frozen=True)
class Packed:
    """Every stream's measurements indexed together (the kernel's inputs): per-measurement stamps,
    order and (stream, row); the streams' value arrays stay per stream (no concatenated copies)."""

    t_ns: np.ndarray
    log_t_ns: np.ndarray
    seq: np.ndarray
    stream: np.ndarray
    row: np.ndarray
    z: list[np.ndarray]
    mask: list[np.ndarray]
    cov6: list[np.ndarray]
    flags: list[np.ndarray]
    off_s: np.ndarray  # (S,) per stream
    dex_s: np.ndarray  # (S, 15)
    lever_s: np.ndarray  # (S, 3)
    thresh_s: np.ndarray  # (S,)


@dataclass(frozen=True)
class Schedule:
    code: np.ndarray  # (n_ops,) int8
    arg: np.ndarray  # (n_ops,) int64
    t: np.ndarray  # (n_ops,) int64
    n_publish: int
    n_slots: int
    n_reverts: int = 0


def per_message_schedule(t_ns: np.ndarray, seq: np.ndarray) -> Schedule:
    """Process in (stamp, arrival) order; publish after the last measurement of each stamp."""
    n = len(t_ns)
    order = np.lexsort((seq, t_ns))
    ts = t_ns[order]
    pub = np.ones(n, bool)
    if n > 1:
        pub[:-1] = ts[1:] != ts[:-1]
    n_pub = int(pub.sum())
    n_ops = n + n_pub
    # ops: PROCESS at positions i + (number of publishes before i); PUBLISH right after flagged ones
    cum = np.cumsum(pub) - pub
    pos_proc = np.arange(n) + cum
    code = np.empty(n_ops, np.int8)
    arg = np.empty(n_ops, np.int64)
    code[pos_proc] = K.OP_PROCESS
    arg[pos_proc] = order
    pos_pub = pos_proc[pub] + 1
    code[pos_pub] = K.OP_PUBLISH
    arg[pos_pub] = np.arange(n_pub)
    return Schedule(code, arg, np.zeros(n_ops, np.int64), n_pub, 0)


@njit(cache=True)
def _heap_push(ht, hs, hi, size, t, s, i):
    j = size
    ht[j] = t
    hs[j] = s
    hi[j] = i
    while j > 0:
        p = (j - 1) // 2
        if ht[p] > ht[j] or (ht[p] == ht[j] and hs[p] > hs[j]):
            ht[p], ht[j] = ht[j], ht[p]
            hs[p], hs[j] = hs[j], hs[p]
            hi[p], hi[j] = hi[j], hi[p]
            j = p
        else:
            break
    return size + 1


@njit(cache=True)
def _heap_pop(ht, hs, hi, size):
    size -= 1
    ht[0] = ht[size]
    hs[0] = hs[size]
    hi[0] = hi[size]
    j = 0
    while True:
        a = 2 * j + 1
        b = a + 1
        m = j
        if a < size and (ht[a] < ht[m] or (ht[a] == ht[m] and hs[a] < hs[m])):
            m = a
        if b < size and (ht[b] < ht[m] or (ht[b] == ht[m] and hs[b] < hs[m])):
            m = b
        if m == j:
            break
        ht[m], ht[j] = ht[j], ht[m]
        hs[m], hs[j] = hs[j], hs[m]
        hi[m], hi[j] = hi[j], hi[m]
        j = m
    return size


@njit(cache=True)
def _grow(code, arg, tt):
    n = code.shape[0] * 2
    c2 = np.empty(n, np.int8)
    a2 = np.empty(n, np.int64)
    t2 = np.empty(n, np.int64)
    for i in range(code.shape[0]):  # element loops: a slice assignment compiles numba's shape-error formatting (~2 s)
        c2[i] = code[i]
        a2[i] = arg[i]
        t2[i] = tt[i]
    return c2, a2, t2


@njit(cache=True, inline="always")
def _emit(code, arg, tt, no, op, a, t):
    """Append operation `op` (argument a, time t), growing the buffers when needed; returns them and the new length."""
    if no + 3 >= code.shape[0]:
        code, arg, tt = _grow(code, arg, tt)
    code[no] = op
    arg[no] = a
    tt[no] = t
    return code, arg, tt, no + 1


@njit(cache=True, inline="always")
def _emit_process(code, arg, tt, no, i, t, initialized, last_t):
    """Append OP_PROCESS i (stamp t); the last measurement time advances only forward (the first measurement
    sets it). Returns the buffers, the new length and last time."""
    code, arg, tt, no = _emit(code, arg, tt, no, K.OP_PROCESS, i, t)
    if not initialized or t >= last_t:
        last_t = t
    return code, arg, tt, no, last_t


@njit(cache=True, nogil=True)
def _timer_schedule(
    t_ns, log_t_ns, seq, arrival, tick0, period_ns, n_ticks, smooth, history_ns, timeout_ns, predict_now, permit
):
    n = t_ns.shape[0]
    cap = 4 * n + 16
    code = np.empty(cap, np.int8)
    arg = np.empty(cap, np.int64)
    tt = np.empty(cap, np.int64)
    no = 0
    ht = np.empty(n + 1, np.int64)
    hs = np.empty(n + 1, np.int64)
    hi = np.empty(n + 1, np.int64)
    hsize = np.int64(0)  # not a literal 0: _heap_push would compile a second specialization for it
    # state history: contiguous ids in a deque [s_lo, s_hi); parallel ring of times
    ring = n + 2
    st_t = np.empty(ring, np.int64)
    s_lo = 0
    s_hi = 0
    max_states = 0
    # measurement history deque (indices into arrays), ring of size n + 1
    mh = np.empty(n + 1, np.int64)
    m_lo = 0
    m_hi = 0
    initialized = False
    last_t = np.int64(0)
    last_pub = np.int64(-(2**62))
    n_pub = 0
    n_rev = 0
    a = 0  # next arrival
    for k in range(n_ticks):
        now = tick0 + k * period_ns
        a0 = a
        while a < n and log_t_ns[arrival[a]] <= now:
            a += 1
        # fast path (the usual case): nothing queued and this tick's arrivals already in (stamp, seq) order,
        # so the queue would hand them out in arrival order: those stamped up to now are processed directly
        fast = not smooth and hsize == 0 and a > a0
        if fast:
            for j in range(a0 + 1, a):
                i0 = arrival[j - 1]
                i1 = arrival[j]
                if t_ns[i1] < t_ns[i0] or (t_ns[i1] == t_ns[i0] and seq[i1] < seq[i0]):
                    fast = False
                    break
        b = a0
        if fast:
            while b < a and t_ns[arrival[b]] <= now:
                i = arrival[b]
                b += 1
                code, arg, tt, no, last_t = _emit_process(code, arg, tt, no, i, t_ns[i], initialized, last_t)
                initialized = True
        for j in range(b, a):  # queued (all of them, or the ones stamped after now)
            i = arrival[j]
            hsize = _heap_push(ht, hs, hi, hsize, t_ns[i], seq[i], i)
        predict_flag = predict_now
        if hsize > 0 or fast:
            if smooth and initialized and ht[0] < last_t:
                # revertTo(first time - 1 ns)
                target = ht[0] - 1
                popped = -1
                while s_hi > s_lo and st_t[(s_hi - 1) % ring] > target:
                    s_hi -= 1
                    popped = s_hi
                rid = -1
                if s_hi > s_lo:
                    rid = s_hi - 1
                elif popped >= 0:
                    rid = popped
                if rid >= 0:
                    n_rev += 1
                    rt = st_t[rid % ring]
                    code, arg, tt, no = _emit(code, arg, tt, no, K.OP_RESTORE, rid, rt)
                    last_t = rt
                    while m_hi > m_lo and t_ns[mh[(m_hi - 1) % (n + 1)]] > rt:
                        m_hi -= 1
                        j = mh[m_hi % (n + 1)]
                        hsize = _heap_push(ht, hs, hi, hsize, t_ns[j], seq[j], j)
                    if s_hi == s_lo:
                        # the oldest state was used and dropped; new ids continue after it
                        s_lo = rid + 1
                        s_hi = rid + 1
            while hsize > 0 and ht[0] <= now:
                i = hi[0]
                hsize = _heap_pop(ht, hs, hi, hsize)
                code, arg, tt, no, last_t = _emit_process(code, arg, tt, no, i, t_ns[i], initialized, last_t)
                initialized = True
                if smooth:
                    mh[m_hi % (n + 1)] = i
                    m_hi += 1
                    if m_hi - m_lo > n + 1:
                        m_lo = m_hi - (n + 1)
                    if hsize == 0 or abs(ht[0] - last_t) > 1:
                        code, arg, tt, no = _emit(code, arg, tt, no, K.OP_SAVE, s_hi, last_t)
                        st_t[s_hi % ring] = last_t
                        s_hi += 1
                        if s_hi - s_lo > ring:
                            s_lo = s_hi - ring
                        if s_hi - s_lo > max_states:
                            max_states = s_hi - s_lo
        elif initialized:
            if now - last_t >= timeout_ns:
                predict_flag = True
        if initialized and predict_flag:
            if now != last_t:
                code, arg, tt, no = _emit(code, arg, tt, no, K.OP_PREDICT_TO, 0, now)
            last_t = now
        if initialized and (last_t > last_pub or permit):
            code, arg, tt, no = _emit(code, arg, tt, no, K.OP_PUBLISH, n_pub, last_t)
            n_pub += 1
            last_pub = last_t
        if smooth:
            cutoff = last_t - history_ns
            while s_hi > s_lo and st_t[s_lo % ring] < cutoff:
                s_lo += 1
            while m_hi > m_lo and t_ns[mh[m_lo % (n + 1)]] < cutoff:
                m_lo += 1
    return code[:no], arg[:no], tt[:no], n_pub, max_states, n_rev


def make_schedule(config: EkfConfig, packed: Packed) -> Schedule:
    """The node's operations over the packed measurements: robot_localization's timer loop, or per message."""
    if config.mode == "per_message":
        return per_message_schedule(packed.t_ns, packed.seq)
    return timer_schedule(packed.t_ns, packed.log_t_ns, packed.seq, config)


def timer_schedule(t_ns: np.ndarray, log_t_ns: np.ndarray, seq: np.ndarray, config: EkfConfig) -> Schedule:
    """The operations of robot_localization's timer loop over a bag played with sim time (config's frequency,
    sensor_timeout, smooth_lagged_data and history_length, predict_to_current_time, permit_corrected_publication)."""
    n = len(t_ns)
    if n == 0:
        return Schedule(np.zeros(0, np.int8), np.zeros(0, np.int64), np.zeros(0, np.int64), 0, 0)
    period = round(1e9 / float(config.frequency))
    if period <= 0:
        period = 1
    arrival = np.lexsort((seq, log_t_ns)).astype(np.int64)
    tick0 = int(log_t_ns.min())
    # ticks run until the last arrival, then on (at most 10 s) until the queue's latest stamp: a bag's
    # clock stops at its end, so measurements stamped further in the future are never processed
    last_log = int(log_t_ns.max())
    end = max(last_log, min(int(t_ns.max()), last_log + 10 * 1_000_000_000))
    n_ticks = (end - tick0) // period + 2
    code, arg, tt, n_pub, n_slots, n_rev = _timer_schedule(
        np.ascontiguousarray(t_ns, np.int64),
        np.ascontiguousarray(log_t_ns, np.int64),
        np.ascontiguousarray(seq, np.int64),
        arrival,
        tick0,
        period,
        n_ticks,
        bool(config.smooth_lagged_data),
        round(abs(config.history_length) * 1e9),
        round(config.timeout_s * 1e9),
        bool(config.predict_to_current_time),
        bool(config.permit_corrected_publication),
    )
    return Schedule(code, arg, tt, int(n_pub), int(n_slots) + 1, int(n_rev))


@dataclass(frozen=True)
class NodeOutput:
    t_ns: np.ndarray  # (M,) published stamps
    state: np.ndarray  # (M, 15)
    pose_cov: np.ndarray  # (M, 6, 6)
    twist_cov: np.ndarray  # (M, 6, 6)
    innovation: np.ndarray  # (N, 15) per measurement (last processing)
    nis: np.ndarray  # (N,)
    status: np.ndarray  # (N,) kernel.ST_*
    n_reverts: int


def execute(
    schedule: Schedule, packed: Packed, config: EkfConfig, flat: tuple[np.ndarray, ...] | None = None
) -> NodeOutput:
    """Run a schedule over the packed measurements in one compiled call, with the node's parameters from config.
    `flat`: kernel.flatten_streams of the packed per-stream arrays, when the caller already has it."""
    p = packed
    n = len(p.t_ns)
    m = schedule.n_publish
    out_t = np.zeros(m, np.int64)
    out_x = np.zeros((m, 15))
    out_pc = np.zeros((m, 6, 6))
    out_tc = np.zeros((m, 6, 6))
    d_innov = np.empty((n, 15))  # every processed row is written; the rest set to NaN below
    d_nis = np.empty(n)
    d_status = np.zeros(n, np.int8)
    zf, mf, cf, ff, rf, crf = K.flatten_streams(p.z, p.mask, p.cov6, p.flags, p.stream, p.row) if flat is None else flat
    n_pub = K.run_ops_flat(
        schedule.code,
        schedule.arg,
        schedule.t,
        np.ascontiguousarray(p.t_ns, np.int64),
        zf,
        mf,
        cf,
        ff,
        np.ascontiguousarray(p.stream, np.int64),
        rf,
        crf,
        np.ascontiguousarray(p.off_s, np.int64),
        np.ascontiguousarray(p.dex_s, np.float64).reshape(-1, 15),
        np.ascontiguousarray(p.lever_s, np.float64).reshape(-1, 3),
        np.ascontiguousarray(p.thresh_s, np.float64),
        np.ascontiguousarray(config.initial_state, np.float64),
        np.ascontiguousarray(config.initial_estimate_covariance, np.float64),
        np.ascontiguousarray(config.process_noise, np.float64),
        bool(config.dynamic_process_noise_covariance),
        bool(config.two_d_mode),
        float(config.gravitational_acceleration),
        int(schedule.n_slots),
        config.jacobian == "ros",
        out_t,
        out_x,
        out_pc,
        out_tc,
        d_innov,
        d_nis,
        d_status,
    )
    never = d_status == K.ST_UNPROCESSED
    if never.any():
        d_innov[never] = np.nan
        d_nis[never] = np.nan
    return NodeOutput(
        out_t[:n_pub], out_x[:n_pub], out_pc[:n_pub], out_tc[:n_pub], d_innov, d_nis, d_status, schedule.n_reverts
    )
