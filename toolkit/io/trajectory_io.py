"""Read a Trajectory from any source the evaluator accepts, and write TUM text files.

Sources (`read_trajectory(src)`):
- a TUM text file, one pose a line: `t x y z qx qy qz qw` (t in seconds; spaces, tabs or commas;
  `#` comments and blank lines skipped). Stamps are parsed exactly to int64 ns from their text.
- an rpg_trajectory_evaluation result folder: `stamped_groundtruth.txt` (role "gt") or
  `stamped_traj_estimate.txt` (role "est"), same format as TUM.
- `file.mcap:/topic` or `file.bag:/topic` carrying geometry_msgs PoseStamped,
  PoseWithCovarianceStamped, TransformStamped or nav_msgs Odometry (pose covariance kept);
  `file.bag:/tf:parent->child` for one transform of a tf2_msgs/TFMessage topic.
- `recording.rrd:/follower/node2`: one stream of a `toolkit fuse --record` recording (its per-time
  poses; float32 relative to the recording's origin, so within float32 resolution).

Every failure is an InputError naming the source (and, for text files, the line number).
"""

from __future__ import annotations

import os
import re
from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np

from toolkit.errors import InputError, MissingTopicError
from toolkit.io.reader import check_input
from toolkit.io.rrd_read import read_stream_trajectory
from toolkit.trajectory import Trajectory

RPG_GT_NAME = "stamped_groundtruth.txt"
RPG_EST_NAME = "stamped_traj_estimate.txt"

_RRD_SRC = re.compile(r"^(?P<path>.+?\.rrd):(?P<stream>/?[^:]+)$", re.IGNORECASE)
_BAG_SRC = re.compile(r"^(?P<path>.+?\.(?:mcap|bag)):(?P<topic>/[^:]*)(?::(?P<tf>.+))?$", re.IGNORECASE)


# --------------------------------------------------------------------------- public entry


def read_trajectory(src: str | os.PathLike[str], *, role: str | None = None) -> Trajectory:
    """The trajectory in `src` (see module doc), sorted by stamp.

    role: "gt" or "est" picks the file of an rpg result folder. Unsorted stamps are sorted (the
    trajectory's meta gets a `warnings` entry saying so); non-finite values are an InputError.
    """
    s = os.fspath(src)
    m = _BAG_SRC.match(s)
    r = _RRD_SRC.match(s)
    if m is not None:
        traj = read_bag_topic(m["path"], m["topic"], m["tf"])
    elif r is not None:
        traj = read_stream_trajectory(check_input(r["path"], (".rrd",)), r["stream"])
    else:
        p = Path(s)
        if p.suffix.lower() in (".mcap", ".bag"):
            raise InputError(f"{s}: name the topic, e.g. {s}:/pose_ground_truth ({_topic_hint(p)})")
        if p.suffix.lower() == ".rrd":
            raise InputError(f"{s}: name the stream, e.g. {s}:/follower/node2")
        if p.is_dir():
            p = _rpg_file(p, role)
        traj = read_tum(p)
    return _checked(traj, s)


def _rpg_file(folder: Path, role: str | None) -> Path:
    names = {"gt": RPG_GT_NAME, "est": RPG_EST_NAME}
    if role in names:
        f = folder / names[role]
        if not f.is_file():
            raise InputError(f"{folder}: rpg result folder without {names[role]}")
        return f
    found = [folder / n for n in names.values() if (folder / n).is_file()]
    if len(found) == 1:
        return found[0]
    raise InputError(f"{folder} is a folder; name the file in it ({RPG_GT_NAME} or {RPG_EST_NAME})")


def _checked(traj: Trajectory, src: str) -> Trajectory:
    if len(traj) == 0:
        raise InputError(f"{src}: no poses")
    bad = ~(np.isfinite(traj.p).all(axis=1) & np.isfinite(traj.q).all(axis=1))
    if bad.any():
        raise InputError(f"{src}: non-finite value at pose {int(np.flatnonzero(bad)[0])} ({int(bad.sum())} such poses)")
    norm = np.linalg.norm(traj.q, axis=1)
    if np.any(norm < 1e-6):
        i = int(np.flatnonzero(norm < 1e-6)[0])
        text = traj.meta.get("tum_text")
        where = f"line {_data_lines(text)[i][0]}" if text is not None else f"pose {i}"
        raise InputError(f"{src}: zero quaternion at {where}")
    q = traj.q / norm[:, None]
    warnings = list(traj.meta.get("warnings", ()))
    meta = {k: v for k, v in traj.meta.items() if k not in ("tum_text", "warnings")}
    meta["source"] = src
    out = Trajectory(traj.t_ns, traj.p, q, traj.cov, traj.frame, traj.child_frame, meta)
    if not out.is_sorted():
        n_back = int(np.sum(np.diff(out.t_ns) < 0))
        out = out.sorted()
        warnings.append(f"{src}: stamps not in order ({n_back} steps back in time); sorted them")
    dup = int(np.sum(np.diff(out.t_ns) == 0))
    if dup:
        warnings.append(f"{src}: {dup} repeated stamps")
    out.meta["warnings"] = warnings
    return out


# --------------------------------------------------------------------------- TUM text


# the int64 nanosecond clock ends in 2262: larger seconds (or nanoseconds beyond int64) are refused
MAX_STAMP_S = 9_223_372_035
_INT64_MAX_TEXT = str(np.iinfo(np.int64).max)


class _StampOutOfRange(ValueError):
    """A stamp beyond the int64 nanosecond clock, at data line `index`."""

    def __init__(self, index: int, token: str) -> None:
        super().__init__(token)
        self.index, self.token = index, token


def _stamp_ns(tok: str) -> int:
    """Exact seconds-text to int64 ns (no float rounding for the common `123.456789` form)."""
    neg = tok.startswith("-")
    body = tok[1:] if neg or tok.startswith("+") else tok
    whole, _dot, frac = body.partition(".")
    if whole.isdigit() or (whole == "" and frac.isdigit()):
        if frac == "" or frac.isdigit():
            ns = int(whole or "0") * 1_000_000_000 + int((frac + "000000000")[:9])
            if len(frac) > 9 and frac[9] >= "5":
                ns += 1
            if ns > MAX_STAMP_S * 1_000_000_000:
                raise _StampOutOfRange(-1, tok)
            return -ns if neg else ns
    d = Decimal(tok)  # exponent forms; raises InvalidOperation on junk
    if not d.is_finite():
        raise ValueError(tok)
    ns = int((d * 1_000_000_000).to_integral_value())
    if abs(ns) > MAX_STAMP_S * 1_000_000_000:
        raise _StampOutOfRange(-1, tok)
    return ns


def _data_lines(text: str) -> list[tuple[int, str]]:
    """(line number, stripped text) of every pose line (comments and blanks skipped)."""
    out = []
    for k, raw in enumerate(text.splitlines(), start=1):
        st = raw.strip()
        if st and st[0] not in "#%":
            out.append((k, st))
    return out


def _diagnose(p: Path, text: str) -> InputError:
    """The first bad line of a TUM text, as an InputError naming file and line (the slow path)."""
    lines = _data_lines(text)
    if not lines:
        return InputError(f"{p}: empty (no pose lines `t x y z qx qy qz qw`)")
    for k, st in lines:
        toks = st.split()
        if len(toks) != 8:
            return InputError(f"{p}:{k}: expected 8 values `t x y z qx qy qz qw`, found {len(toks)}: {st[:60]!r}")
        try:
            _stamp_ns(toks[0])
        except (ValueError, InvalidOperation, OverflowError):
            return InputError(f"{p}:{k}: bad timestamp {toks[0]!r}")
        for tok in toks[1:]:
            try:
                v = float(tok)
            except ValueError:
                return InputError(f"{p}:{k}: not a number: {tok!r}")
            if not np.isfinite(v):
                return InputError(f"{p}:{k}: non-finite value {tok!r}")
    return InputError(f"{p}: cannot parse as TUM `t x y z qx qy qz qw`")


def _stamps_ns_text(tokens: np.ndarray) -> np.ndarray:
    """Exact int64 ns of decimal-seconds strings, vectorized for the plain `123.456` form."""
    whole, _, frac = np.strings.partition(tokens, ".")
    plain = np.strings.isdigit(whole) & (np.strings.isdigit(frac) | (np.strings.str_len(frac) == 0))
    plain &= np.strings.str_len(frac) <= 9
    out = np.empty(len(tokens), dtype=np.int64)
    if plain.any():
        big = np.flatnonzero(plain & (np.strings.str_len(np.strings.lstrip(whole, "0")) > 10))
        big = big if len(big) else np.flatnonzero(plain)[whole[plain].astype(np.float64) > MAX_STAMP_S]
        if len(big):
            raise _StampOutOfRange(int(big[0]), str(tokens[big[0]]))
        w = whole[plain].astype(np.int64)
        f = np.strings.ljust(frac[plain], 9, "0").astype(np.int64)
        out[plain] = w * 1_000_000_000 + f
    for i in np.flatnonzero(~plain):
        try:
            out[i] = _stamp_ns(str(tokens[i]))  # exponents, signs, > 9 decimals; raises on junk
        except _StampOutOfRange:
            raise _StampOutOfRange(int(i), str(tokens[i])) from None
    return out


def _stamps_ns(tokens: np.ndarray) -> tuple[np.ndarray, bool]:
    """(int64 ns, True when read as nanoseconds) of a TUM file's stamp column.

    Stamps are seconds (TUM); a column of plain integers of which one is beyond the seconds range
    (MAX_STAMP_S, year 2262) can only be nanoseconds and is read as such."""
    if len(tokens) and np.strings.isdigit(tokens).all():
        digits = np.strings.lstrip(tokens, "0")
        n_digits = np.strings.str_len(digits)
        if (n_digits > 10).any() or (tokens.astype(np.float64) > MAX_STAMP_S).any():
            over = np.flatnonzero((n_digits > 19) | ((n_digits == 19) & (digits > _INT64_MAX_TEXT)))
            if len(over):
                raise _StampOutOfRange(int(over[0]), str(tokens[over[0]]))
            return tokens.astype(np.int64), True
    return _stamps_ns_text(tokens), False


def read_tum(path: str | os.PathLike[str]) -> Trajectory:
    """A TUM text file (`t x y z qx qy qz qw`); errors name the file and the line."""
    import io
    import warnings

    p = check_input(path, (), "trajectory file")
    try:
        text = p.read_text(encoding="utf-8", errors="strict")
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"{p}: cannot read as text ({err})") from None
    if "," in text:
        text = text.replace(",", " ")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            vals = np.loadtxt(io.StringIO(text), comments=("#", "%"), ndmin=2, dtype=np.float64)
            stamps = np.loadtxt(io.StringIO(text), comments=("#", "%"), usecols=[0], dtype=str, ndmin=1)
        if vals.shape[0] == 0 or vals.shape[1] != 8:
            raise ValueError("shape")
        t, as_ns = _stamps_ns(stamps)
    except _StampOutOfRange as err:
        k = _data_lines(text)[err.index][0]
        raise InputError(
            f"{p}:{k}: timestamp {err.token!r} is beyond the int64 nanosecond clock (year 2262); give seconds "
            "(TUM) or integer nanoseconds on every line"
        ) from None
    except (ValueError, InvalidOperation, OverflowError):
        raise _diagnose(p, text) from None
    bad = ~np.isfinite(vals).all(axis=1)
    if bad.any():
        k = _data_lines(text)[int(np.flatnonzero(bad)[0])][0]
        raise InputError(f"{p}:{k}: non-finite value ({int(bad.sum())} such lines)")
    meta: dict = {"tum_text": text}
    if as_ns:
        meta["warnings"] = [f"{p}: integer stamps beyond the seconds range; read them as nanoseconds"]
    return Trajectory(t, vals[:, 1:4], vals[:, 4:8], meta=meta)


def write_tum(traj: Trajectory, path: str | os.PathLike[str]) -> Path:
    """`traj` as TUM text (stamps exact to the ns: read_tum gives them back), written atomically."""
    from toolkit.io.atomic import write_text

    sec, nsec = np.divmod(traj.t_ns, 1_000_000_000)
    rows = np.char.mod("%.9f", np.concatenate([traj.p, traj.q], axis=1))
    lines = [f"{s}.{n:09d} {' '.join(r)}\n" for s, n, r in zip(sec.tolist(), nsec.tolist(), rows, strict=True)]
    return write_text(path, "# timestamp tx ty tz qx qy qz qw\n" + "".join(lines))


# --------------------------------------------------------------------------- bags and MCAP


def _topic_hint(path: Path) -> str:
    from toolkit.io.topics import POSE_TYPES, open_topics  # the bag/MCAP reader: not loaded for TUM files

    try:
        with open_topics(path) as src:
            return "pose topics: " + src.present(POSE_TYPES)
    except InputError as err:
        return str(err)


def _strip(frame: str) -> str:
    return frame.lstrip("/")


def _last_set(values: list[str], default: str) -> str:
    """The last non-empty (stripped) value, else `default` (frames given by some messages only)."""
    return next((_strip(v) for v in reversed(values) if _strip(v)), default)


def read_bag_topic(path: str | os.PathLike[str], topic: str, tf_pair: str | None = None) -> Trajectory:
    """Poses of `topic` in a bag or MCAP (stamps from the message headers)."""
    from toolkit.io.topics import POSE_TYPES, norm_topic, open_topics, pose_columns  # not loaded for TUM files

    p = Path(path)
    parent = child = None
    if tf_pair is not None:
        if "->" not in tf_pair:
            raise InputError(f"{p}:{topic}:{tf_pair}: give the transform as parent->child, e.g. map->body")
        parent, child = (_strip(s.strip()) for s in tf_pair.split("->", 1))
    with open_topics(p) as src:
        try:
            src.require([topic])
        except MissingTopicError as err:
            hint = "pose topics: " + src.present(POSE_TYPES)
            raise MissingTopicError(f"{p}: no topic {topic} ({hint})", err.missing, err.present) from None
        msgtype = src.topics[norm_topic(topic)]
        if msgtype not in POSE_TYPES:
            raise InputError(f"{p}:{topic} carries {msgtype}, not a pose type ({', '.join(POSE_TYPES)})")
        if msgtype == "tf2_msgs/msg/TFMessage" and tf_pair is None:
            raise InputError(f"{p}:{topic} is a tf topic; name the transform: {p}:{topic}:parent->child")
        td = src.read([topic], {topic: frozenset({"twist", "twist_cov"})}).get(norm_topic(topic))
    if td is None:
        if tf_pair is not None:
            raise InputError(f"{p}:{topic}: no transform {parent}->{child}")
        raise InputError(f"{p}:{topic}: no messages")
    t, pos, quat, cov = pose_columns(td)
    frame, child_frame = _last_set(td.values("frame"), "map"), "base_link"
    if "child" in td.strings:
        child_frame = _last_set(td.values("child"), child_frame)
    if tf_pair is not None:
        sel = np.array([_strip(f) == parent for f in td.values("frame")], bool)
        sel &= np.array([_strip(c) == child for c in td.values("child")], bool)
        if not sel.any():
            raise InputError(f"{p}:{topic}: no transform {parent}->{child}")
        t, pos, quat = t[sel], pos[sel], quat[sel]
        frame, child_frame = parent, child
    if cov is not None and not np.any(cov):
        cov = None  # all-zero covariance means "not given"
    return Trajectory(
        t, pos, quat, cov, frame=frame, child_frame=child_frame, meta={"topic": topic, "msgtype": msgtype}
    )
