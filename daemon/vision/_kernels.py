"""Compiled kernels for the circle pipeline's hot loops, and the switch between them and numpy.

Each stage of the circle pipeline is a few dozen numpy calls on arrays of a few thousand values,
so its time is the calls' overhead, not arithmetic. With numba installed the stages below run
as compiled loops instead (the same arithmetic, in the same order where the order decides a
rounding that matters); without it, or with the environment variable ``NANOALIGN_NO_JIT=1``,
the numpy implementations next to their callers run. The choice is made once, at import
(``ENABLED``); the results of the two agree to far below the estimator's noise (the tests run
both on the same frames).

Compiled with ``cache=True``: the first call of each kernel in a fresh checkout compiles it
(seconds) and stores it under ``__pycache__``; later processes load it. ``warmup.warm()`` calls
every kernel once on synthetic frames, so that a process (the daemon, at start-up) pays that
cost before its loop runs rather than on its first frame.

Kernels never raise for a frame's values: they return a status the caller turns into the same
``FitError`` or reason as the numpy path.
"""

from __future__ import annotations

import math
import os

import numpy as np

#: True when the compiled kernels are used (numba imported, ``NANOALIGN_NO_JIT`` not set).
ENABLED = False
#: why not, when not
WHY_NOT = ""

if os.environ.get("NANOALIGN_NO_JIT", "").strip() not in ("", "0"):
    WHY_NOT = "NANOALIGN_NO_JIT is set"
else:
    try:
        import numba

        ENABLED = True
    except Exception as exc:  # noqa: BLE001 - any failure to import means: numpy
        WHY_NOT = f"numba cannot be imported ({type(exc).__name__}: {exc})"


def _compile(fn, **options):  # noqa: ANN001, ANN003, ANN202
    """``numba.njit`` with the on-disk cache; without it where no cache directory is writable
    (then each process compiles: set ``NUMBA_CACHE_DIR``, as the systemd unit does)."""
    try:
        return numba.njit(cache=True, nogil=True, error_model="numpy", **options)(fn)
    except RuntimeError:  # "cannot cache function ...: no locator available"
        return numba.njit(cache=False, nogil=True, error_model="numpy", **options)(fn)


def _njit(fn):  # noqa: ANN001, ANN202
    return _compile(fn) if ENABLED else fn


def _njit_sums(fn):  # noqa: ANN001, ANN202
    """``_njit`` for kernels dominated by long sums: they may be reassociated (vectorised) and
    fused; no other fast-math liberty (NaN and infinity keep their meaning)."""
    return _compile(fn, fastmath={"reassoc", "contract"}) if ENABLED else fn


_MAD_TO_SD = 1.4826


# -- small helpers -------------------------------------------------------------------------


@_njit
def _kth(values, k):  # noqa: ANN001, ANN202
    """The k-th smallest of ``values`` (1-D, modified in place): quickselect."""
    lo, hi = 0, values.size - 1
    while lo < hi:
        pivot = values[(lo + hi) >> 1]
        i, j = lo, hi
        while i <= j:
            while values[i] < pivot:
                i += 1
            while values[j] > pivot:
                j -= 1
            if i <= j:
                t = values[i]
                values[i] = values[j]
                values[j] = t
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    return values[k]


@_njit
def _median_of(values, mask):  # noqa: ANN001, ANN202
    """``robust.median(values[mask])``: the upper median; NaN when nothing is selected."""
    n = 0
    for i in range(values.size):
        if mask[i]:
            n += 1
    if n == 0:
        return np.nan
    buf = np.empty(n)
    n = 0
    for i in range(values.size):
        if mask[i]:
            buf[n] = values[i]
            n += 1
    return _kth(buf, n // 2)


@_njit
def _cholesky(a):  # noqa: ANN001, ANN202
    """Lower Cholesky factor of a (k, k) SPD matrix; ok False when it is not SPD."""
    k = a.shape[0]
    lo = np.zeros((k, k))
    for j in range(k):
        s = a[j, j]
        for p in range(j):
            s -= lo[j, p] * lo[j, p]
        if not s > 0.0:
            return lo, False
        d = math.sqrt(s)
        lo[j, j] = d
        for i in range(j + 1, k):
            s = a[i, j]
            for p in range(j):
                s -= lo[i, p] * lo[j, p]
            lo[i, j] = s / d
    return lo, True


@_njit
def _solve_general(a, b):  # noqa: ANN001, ANN202
    """Gaussian elimination with partial pivoting (a (k, k), b (k,)); ok False when singular."""
    k = a.shape[0]
    m = a.copy()
    x = b.copy()
    for c in range(k):
        p = c
        for r in range(c + 1, k):
            if abs(m[r, c]) > abs(m[p, c]):
                p = r
        if m[p, c] == 0.0:
            return x, False
        if p != c:
            for j in range(k):
                t = m[c, j]
                m[c, j] = m[p, j]
                m[p, j] = t
            t = x[c]
            x[c] = x[p]
            x[p] = t
        for r in range(c + 1, k):
            f = m[r, c] / m[c, c]
            for j in range(c, k):
                m[r, j] -= f * m[c, j]
            x[r] -= f * x[c]
    for c in range(k - 1, -1, -1):
        s = x[c]
        for j in range(c + 1, k):
            s -= m[c, j] * x[j]
        x[c] = s / m[c, c]
    return x, True


@_njit
def _solve_spd(a, b):  # noqa: ANN001, ANN202
    """``_linalg.solve_spd`` for b (k,): Cholesky, else elimination; ok False when singular."""
    lo, ok = _cholesky(a)
    if not ok:
        return _solve_general(a, b)
    k = a.shape[0]
    y = np.empty(k)
    for i in range(k):
        s = b[i]
        for p in range(i):
            s -= lo[i, p] * y[p]
        y[i] = s / lo[i, i]
    x = np.empty(k)
    for i in range(k - 1, -1, -1):
        s = y[i]
        for p in range(i + 1, k):
            s -= lo[p, i] * x[p]
        x[i] = s / lo[i, i]
    return x, True


@_njit
def _inv_spd(a):  # noqa: ANN001, ANN202
    """``_linalg.inv_spd``: the inverse column by column; ok False when singular."""
    k = a.shape[0]
    out = np.empty((k, k))
    e = np.zeros(k)
    for j in range(k):
        e[:] = 0.0
        e[j] = 1.0
        x, ok = _solve_spd(a, e)
        if not ok:
            return out, False
        out[:, j] = x
    return out, True


# -- spokes ----------------------------------------------------------------------------------


@_njit
def spoke_maps(cx, cy, cos, sin, radii, x0, y0, x1, y1, w, h):  # noqa: ANN001, ANN201
    """``edges.sample_spoke_window``'s sample positions in the box [x0, x1) x [y0, y1), as
    ``cv2.remap`` takes them ((n, m) float32 x and y), and which spokes lie inside an (h, w)
    frame (both ends, the extremes of a straight spoke). The positions of a spoke that leaves
    the frame are clamped into the box, where the interpolation needs no border (twice as
    fast): its profile is never used."""
    n, m = cos.size, radii.size
    xs = np.empty((n, m), np.float32)
    ys = np.empty((n, m), np.float32)
    inside = np.empty(n, np.bool_)
    bx, by = cx - x0, cy - y0
    # the largest position whose right and lower neighbours are still in the box
    x_hi = max(np.float32(x1 - x0 - 1) - np.float32(1.0 / 64.0), np.float32(0.0))
    y_hi = max(np.float32(y1 - y0 - 1) - np.float32(1.0 / 64.0), np.float32(0.0))
    zero = np.float32(0.0)
    r_first, r_last = radii[0], radii[m - 1]
    for i in range(n):
        c, s = cos[i], sin[i]
        xa, xb = c * r_first + cx, c * r_last + cx
        ya, yb = s * r_first + cy, s * r_last + cy
        inside[i] = (0.0 <= xa <= w - 1.0) and (0.0 <= xb <= w - 1.0) and (0.0 <= ya <= h - 1.0) and (0.0 <= yb <= h - 1.0)
        for j in range(m):
            xs[i, j] = c * radii[j] + bx
            ys[i, j] = s * radii[j] + by
        if not inside[i]:
            for j in range(m):
                xs[i, j] = min(max(xs[i, j], zero), x_hi)
                ys[i, j] = min(max(ys[i, j], zero), y_hi)
    return xs, ys, inside


@_njit_sums
def edges_area(p, r_first, r_last, dt, end_samples, inside):  # noqa: ANN001, ANN201
    """``edges.edges_by_area`` per spoke: radius, contrast, sigma, ok, inner level."""
    n, m = p.shape
    radius = np.empty(n)
    contrast = np.empty(n)
    sigma = np.empty(n)
    inner = np.empty(n)
    ok = np.empty(n, np.bool_)
    wt = 1.0 / end_samples
    for i in range(n):
        a = 0.0
        b = 0.0
        t = 0.0
        for j in range(m):
            v = np.float64(p[i, j])
            t += v
            if j < end_samples:
                a += v * wt
            if j >= m - end_samples:
                b += v * wt
        c = b - a
        r = (r_last + 0.5 * dt) - (t - m * a) * dt / c
        mid = np.float32(a + 0.5 * c)
        half = np.float32(0.34 * abs(c))
        cnt = 0
        for j in range(m):
            if abs(p[i, j] - mid) < half:
                cnt += 1
        radius[i] = r
        contrast[i] = c
        inner[i] = a
        sigma[i] = (0.5 * dt) * cnt
        ok[i] = inside[i] and r > r_first and r < r_last
    return radius, contrast, sigma, ok, inner


@_njit
def first_select(ok, contrast, sigma, inside, coarse_contrast):  # noqa: ANN001, ANN201
    """``fiducial._first_pass``'s edge points (ok and of the mark's polarity), their count, the
    count of spokes inside the frame and the median edge width over the points (NaN: none)."""
    n = ok.size
    ok1 = np.empty(n, np.bool_)
    n_ok = 0
    n_inside = 0
    for i in range(n):
        ok1[i] = ok[i] and contrast[i] * coarse_contrast < 0
        if ok1[i]:
            n_ok += 1
        if inside[i]:
            n_inside += 1
    return ok1, n_ok, n_inside, _median_of(sigma, ok1)


@_njit
def ratio_median(contrast, inner, inliers, min_count):  # noqa: ANN001, ANN201
    """``fiducial._relative_step``'s median of contrast / inner level over the inliers whose
    inner level exceeds 1 (``robust.median``: the upper median), and their count; NaN when
    fewer than ``min_count``."""
    n = 0
    for i in range(inliers.size):
        if inliers[i] and inner[i] > 1.0:
            n += 1
    if n < min_count:
        return np.nan, n
    buf = np.empty(n)
    n = 0
    for i in range(inliers.size):
        if inliers[i] and inner[i] > 1.0:
            buf[n] = contrast[i] / inner[i]
            n += 1
    return _kth(buf, n // 2), n


@_njit
def _design_rows(t, s, k, kk):  # noqa: ANN001, ANN202
    m = t.size
    rows = np.empty((5, m))
    for j in range(m):
        th = math.tanh(t[j] * (kk / s))
        step = th * 0.5 + 0.5
        dstep = (th * th) * (-0.5 * kk) + 0.5 * kk
        rows[0, j] = 1.0
        rows[1, j] = (step * k + 1.0) * t[j]
        rows[2, j] = step
        rows[3, j] = dstep
        rows[4, j] = (dstep * t[j]) * (1.0 / s)
    return rows


@_njit
def _gram(rows):  # noqa: ANN001, ANN202
    q, m = rows.shape
    g = np.empty((q, q))
    for a in range(q):
        for b in range(a, q):
            s = 0.0
            for j in range(m):
                s += rows[a, j] * rows[b, j]
            g[a, b] = s
            g[b, a] = s
    return g


@_njit_sums
def edges_lin(profiles, t, sigma, k, inside, width_iterations, kk):  # noqa: ANN001, ANN201
    """``edges.edges_linearised``: (coefficients (5, n), t0 (n,), final width, misfit (n,),
    design rows (5, m), normal inverse (5, 5), ok) - ok False when a normal matrix was singular."""
    n, m = profiles.shape
    s = sigma
    coef = np.empty((5, n))
    t0 = np.empty(n)
    misfit = np.empty(n)
    rows = _design_rows(t, s, k, kk)
    inv, ok = _inv_spd(_gram(rows))
    if not ok:
        return coef, t0, s, misfit, rows, inv, False
    a = np.empty((5, m))
    ratio1 = np.empty(n)
    good = np.empty(n, np.bool_)
    it = 0
    while it < width_iterations:
        # only (gamma, eps, zeta) for the width: g = p (rows' inv[:, 2:])
        for j in range(m):
            for c in range(3):
                acc = 0.0
                for q in range(5):
                    acc += rows[q, j] * inv[q, c + 2]
                a[c, j] = acc
        any_good = False
        a0, a1, a2 = a[0], a[1], a[2]
        for i in range(n):
            g0 = 0.0
            g1 = 0.0
            g2 = 0.0
            for j in range(m):
                v = np.float64(profiles[i, j])
                g0 += v * a0[j]
                g1 += v * a1[j]
                g2 += v * a2[j]
            r0 = g1 / g0
            r1 = g2 / g0
            ratio1[i] = -r1
            good[i] = inside[i] and abs(r0) < 1.0 and math.isfinite(r1)
            any_good = any_good or good[i]
        if not any_good:
            break
        s = min(max(s + s * _median_of(ratio1, good), 0.7 * s), 1.5 * s)
        rows = _design_rows(t, s, k, kk)
        inv, ok = _inv_spd(_gram(rows))
        if not ok:
            return coef, t0, s, misfit, rows, inv, False
        it += 1
    a[:, :] = rows
    a0, a1, a2, a3, a4 = a[0], a[1], a[2], a[3], a[4]
    for i in range(n):
        pp = 0.0
        d0 = 0.0
        d1 = 0.0
        d2 = 0.0
        d3 = 0.0
        d4 = 0.0
        for j in range(m):
            v = np.float64(profiles[i, j])
            pp += v * v
            d0 += v * a0[j]
            d1 += v * a1[j]
            d2 += v * a2[j]
            d3 += v * a3[j]
            d4 += v * a4[j]
        dot = 0.0
        for c in range(5):
            acc = d0 * inv[0, c] + d1 * inv[1, c] + d2 * inv[2, c] + d3 * inv[3, c] + d4 * inv[4, c]
            coef[c, i] = acc
        dot = coef[0, i] * d0 + coef[1, i] * d1 + coef[2, i] * d2 + coef[3, i] * d3 + coef[4, i] * d4
        v0 = coef[3, i] * (-s / coef[2, i])
        t0[i] = v0 if math.isfinite(v0) else np.nan
        misfit[i] = math.sqrt(max(pp - dot, 0.0) / m)
    return coef, t0, s, misfit, rows, inv, True


# -- circle fit along spokes -----------------------------------------------------------------


@_njit
def spoke_fit(cos_all, sin_all, radius, ok, outlier_sd, max_iterations, polish):  # noqa: ANN001, ANN201, C901
    """``fiducial.fit_spoke_circle``: status (0 fine, 1 fewer than 4 points, 2 fewer than 4
    after rejection, 3 diverged, 4 singular), (x offset, y offset, radius), 3x3 covariance
    (NaN without ``polish``), the inliers' residuals, the (n,) inlier mask."""
    n_all = ok.size
    mask = np.zeros(n_all, np.bool_)
    cov = np.full((3, 3), np.nan)
    sol = np.zeros(3)
    idx = np.flatnonzero(ok)
    n = idx.size
    if n < 4:
        return 1, sol, cov, np.empty(0), mask
    ci = np.empty(n)
    si = np.empty(n)
    rho = np.empty(n)
    for a in range(n):
        ci[a] = cos_all[idx[a]]
        si[a] = sin_all[idx[a]]
        rho[a] = radius[idx[a]]
    inl = np.ones(n, np.bool_)
    n_inl = n
    res = np.empty(n)
    dev = np.empty(n)
    normal = np.empty((3, 3))
    rhs = np.empty(3)
    for _ in range(max_iterations):
        s00 = s01 = s02 = s11 = s12 = s22 = r0 = r1 = r2 = 0.0
        for a in range(n):
            if inl[a]:
                c, s, r = ci[a], si[a], rho[a]
                s00 += 1.0
                s01 += c
                s02 += s
                s11 += c * c
                s12 += c * s
                s22 += s * s
                r0 += r
                r1 += c * r
                r2 += s * r
        normal[0, 0], normal[0, 1], normal[0, 2] = s00, s01, s02
        normal[1, 0], normal[1, 1], normal[1, 2] = s01, s11, s12
        normal[2, 0], normal[2, 1], normal[2, 2] = s02, s12, s22
        rhs[0], rhs[1], rhs[2] = r0, r1, r2
        sol, solved = _solve_spd(normal, rhs)
        if not solved:
            return 4, sol, cov, np.empty(0), mask
        for a in range(n):
            res[a] = rho[a] - (sol[0] + sol[1] * ci[a] + sol[2] * si[a])
        med = _median_of(res, inl)
        for a in range(n):
            dev[a] = abs(res[a] - med)
        scale = max(_MAD_TO_SD * _median_of(dev, inl), 1e-4)
        n_new = 0
        same = True
        for a in range(n):
            nw = dev[a] <= outlier_sd * scale
            if nw:
                n_new += 1
            if nw != inl[a]:
                same = False
        if n_new < 4:
            return 2, sol, cov, np.empty(0), mask
        if same:
            break
        for a in range(n):
            inl[a] = dev[a] <= outlier_sd * scale
        n_inl = n_new
    for a in range(n):
        if inl[a]:
            mask[idx[a]] = True
    dx, dy, r = sol[1], sol[2], sol[0]
    out_res = np.empty(n_inl)
    if not polish:
        b = 0
        for a in range(n):
            if inl[a]:
                out_res[b] = res[a]
                b += 1
        if not (r > 0 and math.isfinite(dx) and math.isfinite(dy)):
            return 3, sol, cov, out_res, mask
        return 0, sol, cov, out_res, mask
    # one geometric Gauss-Newton step from the linear solution
    j = np.empty((n_inl, 3))
    d = np.empty(n_inl)
    b = 0
    for a in range(n):
        if inl[a]:
            px = rho[a] * ci[a] - dx
            py = rho[a] * si[a] - dy
            dd = math.hypot(px, py)
            j[b, 0] = px / dd
            j[b, 1] = py / dd
            j[b, 2] = 1.0
            d[b] = dd - r
            b += 1
    jtj = np.zeros((3, 3))
    jtd = np.zeros(3)
    for b in range(n_inl):
        for p in range(3):
            jtd[p] += j[b, p] * d[b]
            for q in range(3):
                jtj[p, q] += j[b, p] * j[b, q]
    step, solved = _solve_spd(jtj, jtd)
    if not solved:
        return 4, sol, cov, out_res, mask
    cost = 0.0
    for b in range(n_inl):
        v = d[b] - (j[b, 0] * step[0] + j[b, 1] * step[1] + j[b, 2] * step[2])
        out_res[b] = v
        cost += v * v
    inv, solved = _inv_spd(jtj)
    if not solved:
        return 4, sol, cov, out_res, mask
    f = cost / max(n_inl - 3, 1)
    for p in range(3):
        for q in range(3):
            cov[p, q] = f * inv[p, q]
    sol[1] = dx + step[0]
    sol[2] = dy + step[1]
    sol[0] = r + step[2]
    if not (sol[0] > 0 and math.isfinite(sol[1]) and math.isfinite(sol[2])):
        return 3, sol, cov, out_res, mask
    return 0, sol, cov, out_res, mask


# -- the model pass's choice of spokes -------------------------------------------------------


@_njit
def _count(mask):  # noqa: ANN001, ANN202
    c = 0
    for i in range(mask.size):
        if mask[i]:
            c += 1
    return c


@_njit
def guard_band(ok, inside, radius_px, arc_px, min_run_px):  # noqa: ANN001, ANN201
    """``fiducial._guard_band``."""
    n = ok.size
    spacing = max(2.0 * math.pi * radius_px / n, 1e-9)
    length = max(math.ceil(min_run_px / spacing), 3)
    out = ok.copy()
    if length >= n:
        return out
    k = math.ceil(arc_px / spacing)
    bad = np.empty(n, np.int64)
    for i in range(n):
        bad[i] = 1 if (inside[i] and not ok[i]) else 0
    near = np.zeros(n, np.bool_)
    run = 0
    for i in range(length):
        run += bad[i % n]
    for start in range(n):
        if start > 0:
            run += bad[(start + length - 1) % n] - bad[start - 1]
        if run == length:
            for lag in range(-k, length + k):
                near[(start + lag) % n] = True
    for i in range(n):
        if near[i]:
            out[i] = False
    return out


@_njit
def model_select(inside, gamma, t0, misfit, sigma, coarse_contrast, half_window, min_points, outlier_sd, radius,
                 lo_factor, hi_factor, misfit_factor):  # noqa: ANN001, ANN201
    """``fiducial._model_pass``'s rejection of spokes: (ok, stage) with stage 0 when at least
    ``min_points`` remain, else the step (1, 2, 3) after which too few did."""
    n = inside.size
    ok = np.empty(n, np.bool_)
    lim = half_window - sigma
    for i in range(n):
        ok[i] = inside[i] and gamma[i] * coarse_contrast < 0 and abs(t0[i]) < lim
    if _count(ok) < min_points:
        return ok, 1
    height = np.abs(gamma)
    typical = _median_of(height, ok)
    for i in range(n):
        ok[i] = ok[i] and height[i] >= lo_factor * typical and height[i] <= hi_factor * typical
    lim = misfit_factor * max(_median_of(misfit, ok), 1e-3)
    for i in range(n):
        ok[i] = ok[i] and misfit[i] <= lim
    if _count(ok) < min_points:
        return ok, 2
    centre_t = _median_of(t0, ok)
    dev = np.abs(t0 - centre_t)
    spread = _MAD_TO_SD * _median_of(dev, ok)
    lim = 2.0 * outlier_sd * spread + 0.3
    for i in range(n):
        ok[i] = ok[i] and dev[i] <= lim
    ok = guard_band(ok, inside, radius, 1.0 + 2.0 * sigma, 12.0)
    if _count(ok) < min_points:
        return ok, 3
    return ok, 0


@_njit
def edge_coverage(h, w, x, y, r, cos, sin):  # noqa: ANN001, ANN201
    """``fiducial._edge_coverage``."""
    n = cos.size
    c = 0
    for i in range(n):
        px = r * cos[i] + x
        py = r * sin[i] + y
        if abs(px - 0.5 * (w - 1)) <= 0.5 * w and abs(py - 0.5 * (h - 1)) <= 0.5 * h:
            c += 1
    return c / n


# -- the covariance --------------------------------------------------------------------------


@_njit_sums
def centre_cov(profiles, rows, inv, mats, gamma, misfit, inliers, sigma_px, residuals, cos, sin, sample_variance):  # noqa: ANN001, ANN201
    """``fiducial._centre_covariance``: the 2x2 covariance (ok False when singular)."""
    n, m = profiles.shape
    lags = mats.shape[0]
    c = inv[:, 3].copy()
    g = np.zeros(m)  # D' c
    for j in range(m):
        for q in range(5):
            g[j] += rows[q, j] * c[q]
    qs = np.zeros(lags)
    for lag in range(lags):
        acc = 0.0
        for a in range(m):
            row = 0.0
            for b in range(m):
                row += mats[lag, a, b] * g[b]
            acc += g[a] * row
        qs[lag] = acc
    # sum(inv * (D M_0 D'))
    dm = np.zeros((5, m))
    for q in range(5):
        for b in range(m):
            acc = 0.0
            for a in range(m):
                acc += rows[q, a] * mats[0, a, b]
            dm[q, b] = acc
    tr = 0.0
    for q in range(5):
        for p in range(5):
            acc = 0.0
            for b in range(m):
                acc += dm[q, b] * rows[p, b]
            tr += inv[q, p] * acc
    e_rss = m * sample_variance - tr
    k = 0
    gg = 0.0
    mm = 0.0
    v = np.zeros(m)
    for i in range(n):
        if inliers[i]:
            k += 1
            gi = np.float64(np.float32(gamma[i]))
            gg += gi * gi
            mm += misfit[i] * misfit[i]
            for j in range(m):
                v[j] += np.float64(profiles[i, j]) * gi
    # (I - H) v
    dv = np.zeros(5)
    for q in range(5):
        for j in range(m):
            dv[q] += rows[q, j] * v[j]
    idv = np.zeros(5)
    for q in range(5):
        for p in range(5):
            idv[q] += inv[q, p] * dv[p]
    cc = 0.0
    for j in range(m):
        hv = 0.0
        for q in range(5):
            hv += rows[q, j] * idv[q]
        e = v[j] - hv
        cc += e * e
    rss = m * mm - cc / max(gg, 1e-300)
    sigma2 = max(rss, 0.0) / max((k - 1) * e_rss, 1e-12)
    b = np.zeros((3, 3))
    a = np.zeros((3, 3))
    var_sum = 0.0
    u = np.empty(3)
    for i in range(n):
        if inliers[i]:
            var = (sigma2 * qs[0] * sigma_px**2) / (gamma[i] * gamma[i])
            var_sum += var
            u[0], u[1], u[2] = cos[i], sin[i], 1.0
            for p in range(3):
                for q in range(3):
                    b[p, q] += var * u[p] * u[q]
                    a[p, q] += u[p] * u[q]
    corr = 0.0
    for lag in range(1, lags):
        corr += qs[lag]
    b *= 1.0 + 2.0 * corr / qs[0]
    a_inv, ok = _inv_spd(a)
    out = np.full((2, 2), np.nan)
    if not ok:
        return out, False
    t = a_inv @ b @ a_inv
    expected = var_sum * max(k - 3, 1) / max(k, 1)
    excess = 0.0
    for i in range(residuals.size):
        excess += residuals[i] * residuals[i]
    excess /= max(expected, 1e-300)
    f = max(excess, 1.0)
    for p in range(2):
        for q in range(2):
            out[p, q] = t[p, q] * f
    return out, True


# -- the coarse search -----------------------------------------------------------------------


@_njit_sums
def background_fit(values, basis, ring, has_ring, iterations, background_sd, min_sd):  # noqa: ANN001, ANN201
    """``pipeline.estimate_background``'s robust fit on the block means: the 6 coefficients
    (ok False when an empty selection or a singular system made the numpy path fail)."""
    nv = values.size
    coef = np.zeros(6)
    if has_ring:
        start = np.empty(_count(ring))
        c = 0
        for i in range(nv):
            if ring[i]:
                start[c] = values[i]
                c += 1
    else:
        start = values.copy()
    ns = start.size
    if ns == 0:
        return coef, False
    k_lo, k_hi = ns // 10, ns - 1 - ns // 10
    buf = start.copy()
    lo = _kth(buf, k_lo)
    hi = _kth(buf, k_hi)
    keep = np.empty(nv, np.bool_)
    for i in range(nv):
        keep[i] = values[i] >= lo and values[i] <= hi
    if has_ring:
        buf = start.copy()
        mid = _kth(buf, ns // 2)
        for i in range(ns):
            buf[i] = abs(start[i] - mid)
        lim = 3.0 * max(_MAD_TO_SD * _kth(buf, ns // 2), min_sd)
        for i in range(nv):
            keep[i] = keep[i] and ring[i] and abs(values[i] - mid) <= lim
    normal = np.empty((6, 6))
    rhs = np.empty(6)
    res = np.empty(nv)
    dev = np.empty(nv)
    for it in range(iterations):
        normal[:, :] = 0.0
        rhs[:] = 0.0
        for i in range(nv):
            if keep[i]:
                for p in range(6):
                    bp = basis[i, p]
                    rhs[p] += bp * values[i]
                    for q in range(p, 6):
                        normal[p, q] += bp * basis[i, q]
        for p in range(6):
            for q in range(p):
                normal[p, q] = normal[q, p]
            normal[p, p] += 1e-9
        coef, ok = _solve_spd(normal, rhs)
        if not ok:
            return coef, False
        if it == iterations - 1:
            break
        for i in range(nv):
            acc = 0.0
            for p in range(6):
                acc += basis[i, p] * coef[p]
            res[i] = values[i] - acc
        if _count(keep) == 0:
            return coef, False
        med = _median_of(res, keep)
        for i in range(nv):
            dev[i] = abs(res[i] - med)
        sd = _MAD_TO_SD * _median_of(dev, keep)
        lim = background_sd * max(sd, min_sd)
        n_keep = 0
        for i in range(nv):
            keep[i] = dev[i] <= lim
            if keep[i]:
                n_keep += 1
        if n_keep < 6:
            break
    return coef, True


@_njit
def noise_u8(image):  # noqa: ANN001, ANN201
    """``pipeline.noise_sd``'s median |difference| of horizontal neighbours, every third row,
    for a uint8 image (a histogram)."""
    h, w = image.shape
    hist = np.zeros(256, np.int64)
    size = 0
    for i in range(0, h, 3):
        for j in range(w - 1):
            a = np.int64(image[i, j + 1])
            b = np.int64(image[i, j])
            hist[abs(a - b)] += 1
            size += 1
    k = size // 2
    c = 0
    for v in range(256):
        c += hist[v]
        if c > k:
            return float(v)
    return 256.0


@_njit
def noise_float(image):  # noqa: ANN001, ANN201
    """``pipeline.noise_sd``'s median for a float32 image: the (c // 2)-th smallest of the
    float32 |differences| (``_kth_nonnegative_f32``; a NaN difference: the quickselect, as
    before)."""
    h, w = image.shape
    rows = (h + 2) // 3
    if w < 2 or rows == 0:
        return np.nan
    buf = np.empty(rows * (w - 1), np.float32)
    c = 0
    nan = False
    for i in range(0, h, 3):
        for j in range(w - 1):
            d = abs(image[i, j + 1] - image[i, j])
            nan = nan or math.isnan(d)
            buf[c] = d
            c += 1
    if nan:
        return _kth(buf.astype(np.float64), c // 2)
    return np.float64(_kth_nonnegative_f32(buf, c, c // 2))


@_njit
def _kth_nonnegative_f32(buf, n, k):  # noqa: ANN001, ANN202
    """The k-th smallest of ``buf[:n]``, float32 values >= 0 and not NaN, from their bit
    patterns (for such floats ordered as the values) by three histogram passes of 11, 11 and
    10 bits: the same value as the quickselect ``_kth``, without its data-dependent branches
    (several times faster on a frame the branch predictor has not seen)."""
    bits = buf.view(np.uint32)
    hist = np.empty(2048, np.int64)
    prefix = np.uint32(0)
    mask = np.uint32(0)
    for shift, width in ((21, 11), (10, 11), (0, 10)):
        hist[:] = 0
        digit_mask = np.uint32((1 << width) - 1)
        for a in range(n):
            b = bits[a]
            if (b & mask) == prefix:
                hist[(b >> np.uint32(shift)) & digit_mask] += 1
        below = 0
        digit = 0
        while below + hist[digit] <= k:
            below += hist[digit]
            digit += 1
        k -= below
        prefix |= np.uint32(digit) << np.uint32(shift)
        mask |= digit_mask << np.uint32(shift)
    out = np.empty(1, np.uint32)
    out[0] = prefix
    return out.view(np.float32)[0]


@_njit_sums
def _excess_energies(small, surface, g32):  # noqa: ANN001, ANN202
    """Sum of squares of the positive excesses on the dark and on the bright side."""
    h, w = small.shape
    e_dark = 0.0
    e_bright = 0.0
    zero = np.float32(0.0)
    for i in range(h):
        for j in range(w):
            a = small[i, j]
            b = surface[i, j]
            d = max(-a + (b + g32), zero)
            u = max(a + (-b + g32), zero)
            e_dark += np.float64(d) * np.float64(d)
            e_bright += np.float64(u) * np.float64(u)
    return e_dark, e_bright


@_njit
def standing_out(small, surface, level, polarity):  # noqa: ANN001, ANN201
    """``pipeline.coarse_search``'s excess over the level on the mark's side: the polarity
    (0 dark, 1 bright; ``polarity`` -1 = decide by the energies), the count of pixels beyond the
    level and the 90th percentile of their excess (float32 arithmetic as ``cv2.addWeighted``),
    and the flattened frame (``pipeline.flatten``, the same rounding)."""
    h, w = small.shape
    g32 = np.float32(-level)
    if polarity < 0:
        e_dark, e_bright = _excess_energies(small, surface, g32)
        polarity = 0 if e_dark >= e_bright else 1
    side = np.float32(-1.0) if polarity == 0 else np.float32(1.0)
    # pipeline.flatten: cv2.addWeighted(small, 0.5, surface, -0.5, 128), rounded half to even
    # and saturated to 8 bits (the same float32 arithmetic: bit-identical)
    flat = np.empty((h, w), np.uint8)
    half, offset = np.float32(0.5), np.float32(128.0)
    lo, hi = np.float32(0.0), np.float32(255.0)
    for i in range(h):
        for j in range(w):
            f = np.rint(small[i, j] * half + (surface[i, j] * (-half) + offset))
            flat[i, j] = np.uint8(min(max(f, lo), hi))
    buf = np.empty(h * w, np.float32)
    c = 0
    for i in range(h):
        for j in range(w):
            e = small[i, j] * side + (surface[i, j] * (-side) + g32)
            buf[c] = e  # kept when positive: the next one overwrites it otherwise
            c += 1 if e > 0 else 0
    if c == 0:
        return polarity, 0, np.float32(0.0), flat
    k90 = int(0.9 * (c - 1))
    return polarity, c, _kth_nonnegative_f32(buf, c, k90), flat  # the kept excesses are > 0


@_njit
def outline_kasa(pts, w, h, tolerance):  # noqa: ANN001, ANN201
    """The seed's outline without the frame's border pixels (``pipeline.region_outline``),
    its Kåsa circle (``fit.fit_circle_kasa``) and whether every point is within
    ``tolerance`` of it: (status, x, y, r, n points, all within) with status 0 fine, 1 too
    short (< 6 points), 2 not finite, 3 degenerate."""
    n_all = pts.shape[0]
    keep = np.empty(n_all, np.bool_)
    n = 0
    for i in range(n_all):
        x, y = pts[i, 0], pts[i, 1]
        keep[i] = x >= 1.0 and x <= w - 2.0 and y >= 1.0 and y <= h - 2.0
        if keep[i]:
            n += 1
    if n < 6:
        return 1, 0.0, 0.0, 0.0, n, False
    first = 0
    while not keep[first]:
        first += 1
    ox, oy = pts[first, 0], pts[first, 1]
    for i in range(n_all):
        if keep[i] and not (math.isfinite(pts[i, 0] - ox) and math.isfinite(pts[i, 1] - oy)):
            return 2, 0.0, 0.0, 0.0, n, False
    fine, x, y, r = _kasa_masked(pts, keep)
    if not fine:
        return 3, 0.0, 0.0, 0.0, n, False
    within = True
    for i in range(n_all):
        if keep[i] and abs(math.hypot(pts[i, 0] - x, pts[i, 1] - y) - r) > tolerance:
            within = False
            break
    return 0, x, y, r, n, within


@_njit
def _kasa_masked(p, mask):  # noqa: ANN001, ANN202
    """``fit.fit_circle_kasa(p[mask])``: (ok, x, y, r); ok False where it raises."""
    n = 0
    first = -1
    for i in range(mask.size):
        if mask[i]:
            if first < 0:
                first = i
            n += 1
    if n < 3:
        return False, 0.0, 0.0, 0.0
    ox, oy = p[first, 0], p[first, 1]
    sxx = sxy = sxz = sx = syy = syz = sy = sz = 0.0
    for i in range(mask.size):
        if mask[i]:
            qx, qy = p[i, 0] - ox, p[i, 1] - oy
            z = qx * qx + qy * qy
            sxx += qx * qx
            sxy += qx * qy
            sxz += qx * z
            sx += qx
            syy += qy * qy
            syz += qy * z
            sy += qy
            sz += z
    cxx, cxy, cyy = sxx - sx * sx / n, sxy - sx * sy / n, syy - sy * sy / n
    bx, by = sxz - sx * sz / n, syz - sy * sz / n
    det = cxx * cyy - cxy * cxy
    if not det > 1e-12 * (cxx + cyy) ** 2:
        return False, 0.0, 0.0, 0.0
    a = -(cyy * bx - cxy * by) / det
    b = -(cxx * by - cxy * bx) / det
    d = -(sz + a * sx + b * sy) / n
    r2 = 0.25 * (a * a + b * b) - d
    x, y = ox - 0.5 * a, oy - 0.5 * b
    if not (r2 > 0.0 and math.isfinite(x) and math.isfinite(y)):
        return False, 0.0, 0.0, 0.0
    return True, x, y, math.sqrt(r2)


@_njit
def ransac(p, idx, r_lo, r_hi, tolerance):  # noqa: ANN001, ANN201
    """``fit.fit_circle_ransac`` on finite points ``p`` (N, 2) with the triples' indices ``idx``
    (k, 3): (found, x, y, r, inlier mask, support); found False when no triple gives a circle
    of the expected size."""
    n = p.shape[0]
    mx = 0.0
    my = 0.0
    for i in range(n):
        mx += p[i, 0]
        my += p[i, 1]
    mx /= n
    my /= n
    qx = np.empty(n)
    qy = np.empty(n)
    for i in range(n):
        qx[i] = p[i, 0] - mx
        qy[i] = p[i, 1] - my
    best = -1
    best_count = -1
    bux = buy = br = 0.0
    for t in range(idx.shape[0]):
        ia, ib, ic = idx[t, 0], idx[t, 1], idx[t, 2]
        ax, ay, bx, by, cx, cy = qx[ia], qy[ia], qx[ib], qy[ib], qx[ic], qy[ic]
        d = 2.0 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
        a2, b2, c2 = ax * ax + ay * ay, bx * bx + by * by, cx * cx + cy * cy
        ux = (a2 * (by - cy) + b2 * (cy - ay) + c2 * (ay - by)) / d
        uy = (a2 * (cx - bx) + b2 * (ax - cx) + c2 * (bx - ax)) / d
        r = math.hypot(ax - ux, ay - uy)
        if not (math.isfinite(r) and r >= r_lo and r <= r_hi):
            continue
        count = 0
        for i in range(n):
            # sqrt of the sum of squares: hypot's value to an ulp (no overflow here), and
            # vectorised; a point exactly on the tolerance is a rounding either way
            ex, ey = qx[i] - ux, qy[i] - uy
            count += 1 if abs(math.sqrt(ex * ex + ey * ey) - r) <= tolerance else 0
        if count > best_count:
            best, best_count = t, count
            bux, buy, br = ux, uy, r
    inl = np.zeros(n, np.bool_)
    if best < 0:
        return False, 0.0, 0.0, 0.0, inl, 0.0
    n_inl = 0
    for i in range(n):
        inl[i] = abs(math.hypot(qx[i] - bux, qy[i] - buy) - br) <= tolerance
        if inl[i]:
            n_inl += 1
    x, y, r = bux + mx, buy + my, br
    new = np.empty(n, np.bool_)
    for _ in range(2):
        if n_inl < 3:
            break
        ok, rx, ry, rr = _kasa_masked(p, inl)
        if not ok:
            break
        n_new = 0
        for i in range(n):
            new[i] = abs(math.hypot(p[i, 0] - rx, p[i, 1] - ry) - rr) <= tolerance
            if new[i]:
                n_new += 1
        if n_new < n_inl // 2:
            break
        x, y, r = rx, ry, rr
        inl[:] = new
        n_inl = n_new
    support = n_inl / max(2.0 * math.pi * r, 1e-9)
    return True, x, y, r, inl, support


@_njit
def _interp_uniform(x, dk, kk, inv_step):  # noqa: ANN001, ANN202
    """``np.interp(x, dk, kk)`` for a table on an equally spaced grid from 0: the same bracket
    (dk[j] <= x < dk[j + 1]) and formula, found without a search."""
    last = dk.size - 1
    if x >= dk[last]:
        return kk[last]
    if x <= dk[0]:
        return kk[0]
    j = min(int(x * inv_step), last - 1)
    while j > 0 and dk[j] > x:
        j -= 1
    while j < last - 1 and dk[j + 1] <= x:
        j += 1
    slope = (kk[j + 1] - kk[j]) / (dk[j + 1] - dk[j])
    return slope * (x - dk[j]) + kk[j]


@_njit
def window_kernels(n, m, step_px, first_radius_px, dk, kk):  # noqa: ANN001, ANN201
    """``noise.spoke_window_kernels``: (L + 1, m, m) covariances of the samples of one spoke
    and of spokes L apart, per unit pixel variance."""
    radii = first_radius_px + step_px * np.arange(m)
    dth = 2.0 * math.pi / n
    inv_step = (dk.size - 1) / dk[dk.size - 1]
    lags = 1
    for lag in range(1, n // 2):
        if 2.0 * first_radius_px * math.sin(0.5 * lag * dth) >= dk[-1]:
            break
        lags += 1
    out = np.empty((lags, m, m))
    for a in range(m):
        for b in range(a, m):
            v = _interp_uniform(abs(radii[a] - radii[b]), dk, kk, inv_step)
            out[0, a, b] = v
            out[0, b, a] = v
    for lag in range(1, lags):
        c2 = 2.0 * math.cos(lag * dth)
        for a in range(m):
            for b in range(a, m):
                d2 = (radii[a] ** 2 + radii[b] ** 2) - c2 * (radii[a] * radii[b])
                v = _interp_uniform(math.sqrt(max(d2, 0.0)), dk, kk, inv_step)
                out[lag, a, b] = v
                out[lag, b, a] = v
    return out


@_njit
def int_max(image):  # noqa: ANN001, ANN201
    """``float(image.max())`` of a C-contiguous integer frame (one vectorised pass)."""
    flat = image.ravel()
    top = flat[0]
    for k in range(1, flat.size):
        top = max(top, flat[k])
    return float(top)


@_njit
def scale_to_f32(image, scale):  # noqa: ANN001, ANN201
    """``image.astype(np.float32) * np.float32(scale)`` of a C-contiguous frame in one
    vectorised pass (``frame.as_grey``)."""
    flat = image.ravel()
    out = np.empty(flat.size, np.float32)
    for k in range(flat.size):
        out[k] = np.float32(flat[k]) * scale
    return out.reshape(image.shape)


# -- the ROI tracker ---------------------------------------------------------------------------


@_njit
def track_maps(cx, cy, radius, cos, sin, dx, dy, bx0, by0):  # noqa: ANN001, ANN201
    """``track._sample``'s sample positions in the box from (bx0, by0): (n, k) float32 x, y."""
    n, k = dx.shape
    xs = np.empty((n, k), np.float32)
    ys = np.empty((n, k), np.float32)
    for i in range(n):
        x0 = np.float32(cx - bx0 + radius * cos[i])
        y0 = np.float32(cy - by0 + radius * sin[i])
        for j in range(k):
            xs[i, j] = dx[i, j] + x0
            ys[i, j] = dy[i, j] + y0
    return xs, ys


@_njit
def track_edges(prof, offsets, radius, sign, blur, step, basis, smoother, kk):  # noqa: ANN001, ANN201, C901
    """``track._edges``: edge radius per spoke (n,), which spokes gave one, the contrast."""
    n, k = prof.shape
    h = math.ceil((2.0 + 3.0 * blur) / step)
    g = 3
    r = np.full(n, np.nan)
    ok = np.zeros(n, np.bool_)
    lo = np.empty(n, np.int64)
    n_ok = 0
    for i in range(n):
        best = 0
        bd = np.float64(prof[i, 1]) - np.float64(prof[i, 0])
        for j in range(1, k - 1):
            d = np.float64(prof[i, j + 1]) - np.float64(prof[i, j])
            if (sign > 0 and d > bd) or (sign <= 0 and d < bd):
                best, bd = j, d
        lo[i] = best - h + 1
        ok[i] = lo[i] >= g and best + h + g < k
        if ok[i]:
            n_ok += 1
    if n_ok < 8:
        return r, np.zeros(n, np.bool_), 0.0
    size = 2 * h + 2 * g
    sums = np.zeros((n, 3))
    for i in range(n):
        if not ok[i]:
            lo[i] = g
        base = lo[i] - g
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        for q in range(g):
            s0 += np.float64(prof[i, base + q]) * (1.0 / g)
            s1 += np.float64(prof[i, base + size - g + q]) * (1.0 / g)
        for q in range(g, size - g):
            s2 += np.float64(prof[i, base + q])
        sums[i, 0], sums[i, 1], sums[i, 2] = s0, s1, s2
    # the two levels smoothed over angle: least squares on ``basis`` over the spokes used
    coef = np.zeros((5, 2))
    if n_ok == n:
        for c in range(5):
            for i in range(n):
                coef[c, 0] += smoother[c, i] * sums[i, 0]
                coef[c, 1] += smoother[c, i] * sums[i, 1]
    else:
        a5 = np.zeros((5, 5))
        rhs0 = np.zeros(5)
        rhs1 = np.zeros(5)
        for i in range(n):
            if ok[i]:
                for p in range(5):
                    rhs0[p] += basis[i, p] * sums[i, 0]
                    rhs1[p] += basis[i, p] * sums[i, 1]
                    for q in range(5):
                        a5[p, q] += basis[i, p] * basis[i, q]
        c0, ok0 = _solve_general(a5, rhs0)
        c1, ok1 = _solve_general(a5, rhs1)
        if not (ok0 and ok1):
            return r, np.zeros(n, np.bool_), -1.0  # singular: the numpy path says so
        coef[:, 0] = c0
        coef[:, 1] = c1
    s = max(blur, 0.3)
    total = 0.0
    for i in range(n):
        a = 0.0
        b = 0.0
        for c in range(5):
            a += basis[i, c] * coef[c, 0]
            b += basis[i, c] * coef[c, 1]
        ab = b - a
        if abs(ab) <= 1e-6:
            ab = 1e-6
        if ok[i]:
            total += abs(ab)
        r_lo = radius + offsets[lo[i]]
        ri = r_lo + step * ((2 * h) * b - sums[i, 2]) / ab - 0.5 * step
        # a Gauss-Newton step of the blurred step edge (its logistic approximation)
        u0 = (r_lo - ri) * (kk / s)
        du = kk * step / s
        num = 0.0
        den = 0.0
        base = lo[i]
        for q in range(2 * h):
            th = math.tanh(u0 + q * du)
            resid = np.float64(prof[i, base + q]) - (a + 0.5 * ab) - (0.5 * ab) * th
            slope = 1.0 - th * th
            num += slope * resid
            den += slope * slope
        ri = ri - num / (den * ab * (0.5 * kk / s))
        r[i] = ri
        ok[i] = ok[i] and math.isfinite(ri)
    return r, ok, total / n_ok


@_njit
def track_fit(r, design, use, outlier_sd):  # noqa: ANN001, ANN201
    """``track._fit``: ((R, dx, dy), 3x3 covariance, inlier mask, RMS residual, ok)."""
    n = r.size
    keep = use.copy()
    p = np.zeros(3)
    a = np.zeros((3, 3))
    res = np.empty(n)
    cov = np.full((3, 3), np.nan)
    for _ in range(2):
        a[:, :] = 0.0
        rhs = np.zeros(3)
        for i in range(n):
            if keep[i]:
                for u in range(3):
                    rhs[u] += design[i, u] * r[i]
                    for v in range(3):
                        a[u, v] += design[i, u] * design[i, v]
        p, ok = _solve_spd(a, rhs)
        if not ok:
            return p, cov, keep, np.nan, False
        for i in range(n):
            res[i] = r[i] - (design[i, 0] * p[0] + design[i, 1] * p[1] + design[i, 2] * p[2])
        dev = np.abs(res)
        mad = _MAD_TO_SD * _median_of(dev, keep)
        lim = outlier_sd * max(mad, 1e-3)
        changed = False
        new = np.empty(n, np.bool_)
        for i in range(n):
            new[i] = use[i] and abs(res[i]) <= lim
            if new[i] != keep[i]:
                changed = True
        if not changed:
            break
        keep = new
    ss = 0.0
    cnt = 0
    for i in range(n):
        if keep[i]:
            ss += res[i] * res[i]
            cnt += 1
    inv, ok = _inv_spd(a)
    if not ok:
        return p, cov, keep, np.nan, False
    f = ss / max(cnt - 3, 1)
    for u in range(3):
        for v in range(3):
            cov[u, v] = f * inv[u, v]
    return p, cov, keep, math.sqrt(ss / max(cnt, 1)), True
