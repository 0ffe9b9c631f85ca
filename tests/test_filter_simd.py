"""The vectorized pieces of the EKF kernel: bit-exact against scalar loops, and the flat measurement packing."""

import numpy as np
from kernelcalls import correct
from numba import njit

from toolkit.filter import kernel as K
from toolkit.filter.simd import comb16, comb16x4, mirror16_lower, mirror16_upper, transpose16


@njit(cache=False)
def _comb_both(dst1, dst4, base, src, rows, coef, k):
    for i in range(4):
        comb16(dst1, i * 16, base, i * 16, src, 16, rows, 1, coef, i * 16, k)
    comb16x4(dst4, 0, base, 0, src, 16, rows, 1, coef, 0, k)


def test_comb16_is_bit_identical_to_the_scalar_loop():
    rng = np.random.default_rng(11)
    base = rng.normal(size=(4, 16)) * 10.0 ** rng.integers(-8, 8, (4, 16))
    src = rng.normal(size=(17, 16)) * 10.0 ** rng.integers(-8, 8, (17, 16))
    coef = rng.normal(size=(4, 16))
    rows = np.array([99, 3, 0, 7, 7, 12, 15, 1, 2, 5, 9, 4, 8, 6, 10, 11, 13], np.int64)  # rows[0] unused (r = 1)
    for k in (0, 1, 6, 15):
        d1, d4 = np.full((4, 16), np.nan), np.full((4, 16), np.nan)
        _comb_both(d1, d4, base, src, rows, coef, k)
        want = np.empty((4, 16))
        for i in range(4):
            for j in range(16):
                s = float(base[i, j])
                for a in range(k):
                    s += float(coef[i, a]) * float(src[1 + rows[1 + a], j])  # src offset 16 = one row
                want[i, j] = s
        assert d1.tobytes() == want.tobytes(), k
        assert d4.tobytes() == want.tobytes(), k


def _scalar_correct(x, P, z, mask, R):
    """The Joseph update exactly as the former scalar kernel ordered it (upper triangle, then mirrored)."""
    idx = [i for i in range(15) if mask[i] and np.isfinite(z[i])]
    k = len(idx)
    S = P[np.ix_(idx, idx)] + R[np.ix_(idx, idx)]
    Si = np.linalg.inv(S)
    Kt = Si @ P[idx]
    y = z[idx] - x[idx]
    x2 = x + Kt.T @ y
    P2 = P.copy()
    D = P[idx] - S.T @ Kt
    for i in range(15):
        for j in range(i, 15):
            s = P[i, j]
            for a in range(k):
                s -= Kt[a, i] * P[idx[a], j]
            for b in range(k):
                s -= D[b, i] * Kt[b, j]
            P2[i, j] = P2[j, i] = s
    return x2, P2


def test_correct_matches_the_scalar_joseph_update():
    rng = np.random.default_rng(5)
    for trial in range(20):
        m = rng.normal(size=(15, 15))
        P = m @ m.T * 0.1 + np.eye(15) * 0.01
        x = rng.normal(size=15) * 0.1
        mask = rng.random(15) < 0.5
        mask[rng.integers(15)] = True
        off = (0, 6, 9)[trial % 3]
        c = rng.normal(size=(6, 6)) * 0.1
        cov6 = c @ c.T + np.eye(6) * 0.05
        dex = np.full(15, 0.02)
        R = np.diag(dex)
        R[off : off + 6, off : off + 6] = cov6
        z = x + rng.normal(size=15) * 0.05
        z[3:6] = x[3:6] + rng.normal(size=3) * 0.05  # no wrap involved
        want_x, want_P = _scalar_correct(x, P, z, mask, R)
        xx, PP = x.copy(), P.copy()
        st, _ = correct(xx, PP, z, mask, cov6, off, dex, np.inf, np.zeros(15))
        assert st == K.ST_FUSED
        np.testing.assert_allclose(xx, want_x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(PP, want_P, rtol=0, atol=1e-12)
        assert np.array_equal(PP, PP.T)  # exact symmetry


def test_flatten_streams_keeps_one_block_for_constant_covariances():
    rng = np.random.default_rng(2)
    z = [rng.normal(size=(4, 15)), rng.normal(size=(3, 15))]
    mask = [np.ones((4, 15), bool), np.zeros((3, 15), bool)]
    varying = rng.normal(size=(4, 6, 6))
    constant = np.broadcast_to(rng.normal(size=(6, 6)), (3, 6, 6))
    flags = [np.zeros(4, np.int64), np.ones(3, np.int64)]
    stream = np.array([1, 0, 0, 1, 0, 1, 0])
    row = np.array([2, 0, 3, 0, 1, 1, 2])
    zf, mf, cf, ff, g, cg = K.flatten_streams(z, mask, [varying, constant], flags, stream, row)
    assert cf.shape == (5, 6, 6)  # 4 varying blocks + 1 shared
    for m in range(len(stream)):
        s, r = stream[m], row[m]
        np.testing.assert_array_equal(zf[g[m]], z[s][r])
        np.testing.assert_array_equal(mf[g[m]], mask[s][r])
        assert ff[g[m]] == flags[s][r]
        np.testing.assert_array_equal(cf[cg[m]], (varying, constant)[s][r])


@njit(cache=False)
def _shuffles(a, t, up, lo):
    transpose16(t, 256, a, 0)  # into the second plane
    mirror16_upper(up, 0)
    mirror16_lower(lo, 0)


def test_transpose_and_mirrors_move_every_entry_exactly():
    rng = np.random.default_rng(5)
    a = rng.normal(size=(16, 16))
    a[3, 4] = -0.0
    a[7, 2] = np.nan
    t = np.full((2, 16, 16), 7.0)
    up, lo = a.copy(), a.copy()
    _shuffles(a, t, up, lo)
    assert t[1].tobytes() == np.ascontiguousarray(a.T).tobytes() and np.all(t[0] == 7.0)
    for got, tri in ((up, np.triu(np.ones((16, 16), bool))), (lo, np.tril(np.ones((16, 16), bool)))):
        want = np.where(tri, a, a.T)  # the kept triangle, mirrored
        want[15, :] = 0.0
        want[:, 15] = 0.0
        assert got.tobytes() == want.tobytes()


def test_blocked_gemm_is_bit_identical_to_one_gemm():
    from toolkit.filter.sensors import _rows_matmul

    rng = np.random.default_rng(9)
    sizes = (1, 1000, 14_563, 14_564, 29_127, 43_690, 43_691, 150_001, *rng.integers(14_000, 200_000, 25))
    for n in sizes:  # one block, and several with every kind of remainder
        a = rng.normal(size=(n, 3)) * 10.0 ** rng.uniform(-6, 6, (n, 1))
        r = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        assert _rows_matmul(a, r.T).tobytes() == (a @ r.T).tobytes()
