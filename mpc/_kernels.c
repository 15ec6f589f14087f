/* mpc._kernels: the certificate and the QP rows of Algorithm 1, compiled.
 *
 * The same maths as the pure-Python kernels in mpc/certificate.py and mpc/problem.py (their
 * docstrings hold the derivations); this file only does it without the interpreter and numpy's
 * per-call dispatch, which were ~75 % of a tick's instructions (docs/performance.md). The
 * constant matrices are built once by Python (CertificateKernel) and copied in, so both paths
 * use the same numbers. Plain C99 and the CPython API with the buffer protocol: no numpy
 * headers, nothing to build but this file (a Cortex-A9 board compiles it in seconds).
 *
 * Floating point: built with -ffp-contract=off (setup.py) so no compiler fuses a*b+c on one
 * architecture and not on another; results then differ from numpy's (BLAS, SIMD) only by the
 * order of a few additions, ~1e-16 relative (tests/mpc/test_kernels.py).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <float.h>
#include <limits.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif

#define MAX_S 16 /* basis size s; more is refused at construction */
#define MAX_E 16 /* exponential degree n_e */

/* ---------------------------------------------------------------- buffers ------------ */

typedef struct {
    Py_buffer view;
    int held;
} Buf;

static void release(Buf *b) {
    if (b->held) {
        PyBuffer_Release(&b->view);
        b->held = 0;
    }
}

/* A C-contiguous buffer of `n` items (n < 0: any) of one kind: 'd' double, 'b' one byte,
 * 'i' integer (4 or 8 bytes). Without PyBUF_FORMAT (numpy formats a string for it on every
 * call, ~40 % of the cost of a small call): only the item size is checked, so the Python side
 * passes float64 where a double is expected (mpc/problem.py, mpc/certificate.py do). */
static int get(PyObject *obj, Buf *b, char kind, Py_ssize_t n, int writable, const char *name) {
    int flags = PyBUF_C_CONTIGUOUS | (writable ? PyBUF_WRITABLE : 0);
    b->held = 0;
    if (PyObject_GetBuffer(obj, &b->view, flags) < 0) {
        PyErr_Format(PyExc_TypeError, "%s: a C-contiguous%s array", name,
                     writable ? " writable" : "");
        return -1;
    }
    b->held = 1;
    Py_ssize_t size = b->view.itemsize;
    int ok = kind == 'd' ? size == 8 : (kind == 'b' ? size == 1 : (size == 4 || size == 8));
    if (!ok) {
        PyErr_Format(PyExc_TypeError, "%s: wrong item size %zd", name, size);
        release(b);
        return -1;
    }
    Py_ssize_t items = b->view.len / size;
    if (n >= 0 && items != n) {
        PyErr_Format(PyExc_ValueError, "%s: %zd items, expected %zd", name, items, n);
        release(b);
        return -1;
    }
    return 0;
}

static inline double *D(Buf *b) { return (double *)b->view.buf; }
static inline Py_ssize_t N(Buf *b) { return b->view.len / b->view.itemsize; }
static inline Py_ssize_t IX(Buf *b, Py_ssize_t k) {
    return b->view.itemsize == 8 ? (Py_ssize_t)((long long *)b->view.buf)[k]
                                 : (Py_ssize_t)((int *)b->view.buf)[k];
}

/* ---------------------------------------------------------------- the kernel --------- */

typedef struct {
    PyObject_HEAD
    int s, ne, nh;       /* basis size, n_e, hull points s + n_e */
    int max_ref;
    double lam, horizon, ratio;
    double *mem;         /* one allocation for every matrix below */
    double *fast;        /* (s, nh + s): hull points on [0, T], then tail terms */
    double *poly;        /* (s, s): monomial coefficients of τ̂ */
    double *deriv;       /* (s, s): h·P' in Bernstein form */
    double *coll;        /* (s, s): Bernstein coefficients from values at the nodes */
    double *nodes;       /* (s,) */
    double *left, *right;             /* (s, s): de Casteljau at the split ratio */
    double *tail_peak;   /* (s,) */
    double *binom;       /* (s, s): C(j, k), j ≥ k */
    double *beta0, *taylor0, *tail_shift, *tail_to_bern; /* (s, s) */
    double *product;     /* (s (n_e + 1), nh) */
    double *exp_nodes;   /* (n_e + 1,) */
    double *to_bern;     /* (s, s): power basis on [0, 1] to Bernstein */
    /* The last stationary points found for each constraint row (check's rows), the next
     * check's starting guesses: between iterations and ticks a row changes little. */
    double *warm_re, *warm_im;
    unsigned char *warm_ok;
    Py_ssize_t warm_rows;
} Kernel;

static void Kernel_dealloc(Kernel *self) {
    free(self->mem);
    free(self->warm_re), free(self->warm_im), free(self->warm_ok);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int copy_in(PyObject *obj, double *dst, Py_ssize_t n, const char *name) {
    Buf b;
    if (get(obj, &b, 'd', n, 0, name) < 0) return -1;
    memcpy(dst, D(&b), (size_t)n * sizeof(double));
    release(&b);
    return 0;
}

static int Kernel_init(Kernel *self, PyObject *args, PyObject *kw) {
    static char *names[] = {"size", "exp_degree", "decay", "horizon", "split_ratio",
                            "max_refinements", "fast", "poly", "derivative", "collocation",
                            "nodes", "left", "right", "tail_peak", "binom", "beta0", "taylor0",
                            "tail_shift", "tail_to_bern", "product", "exp_nodes", "to_bern", NULL};
    int s, ne, max_ref;
    double lam, horizon, ratio;
    PyObject *m[16];
    if (!PyArg_ParseTupleAndKeywords(args, kw, "iidddiOOOOOOOOOOOOOOOO", names, &s, &ne, &lam,
                                     &horizon, &ratio, &max_ref, &m[0], &m[1], &m[2], &m[3],
                                     &m[4], &m[5], &m[6], &m[7], &m[8], &m[9], &m[10], &m[11],
                                     &m[12], &m[13], &m[14], &m[15]))
        return -1;
    if (s < 1 || s > MAX_S || ne < 1 || ne > MAX_E || max_ref < 0) {
        PyErr_Format(PyExc_ValueError, "size 1..%d and exp_degree 1..%d", MAX_S, MAX_E);
        return -1;
    }
    int nh = s + ne, e1 = ne + 1;
    Py_ssize_t sizes[16] = {(Py_ssize_t)s * (nh + s), s * s, s * s, s * s, s, s * s, s * s, s,
                            s * s, s * s, s * s, s * s, s * s, (Py_ssize_t)s * e1 * nh, e1, s * s};
    Py_ssize_t total = 0;
    for (int k = 0; k < 16; k++) total += sizes[k];
    free(self->mem);
    self->mem = malloc((size_t)total * sizeof(double));
    if (!self->mem) {
        PyErr_NoMemory();
        return -1;
    }
    double **dst[16] = {&self->fast, &self->poly, &self->deriv, &self->coll, &self->nodes,
                        &self->left, &self->right, &self->tail_peak, &self->binom, &self->beta0,
                        &self->taylor0, &self->tail_shift, &self->tail_to_bern, &self->product,
                        &self->exp_nodes, &self->to_bern};
    double *p = self->mem;
    for (int k = 0; k < 16; k++) {
        *dst[k] = p;
        if (copy_in(m[k], p, sizes[k], names[6 + k]) < 0) return -1;
        p += sizes[k];
    }
    self->s = s, self->ne = ne, self->nh = nh, self->max_ref = max_ref;
    self->lam = lam, self->horizon = horizon, self->ratio = ratio;
    return 0;
}

/* y = x @ M for a row x (len k) and M (k, n) row-major. */
static inline void vecmat(const double *x, const double *M, int k, int n, double *y) {
    for (int j = 0; j < n; j++) y[j] = 0.0;
    for (int i = 0; i < k; i++) {
        double xi = x[i];
        const double *row = M + (Py_ssize_t)i * n;
        for (int j = 0; j < n; j++) y[j] += xi * row[j];
    }
}

/* P(t) by Horner for increasing-power coefficients mono[0..s-1]. */
static inline double horner(const double *mono, int s, double t) {
    double v = mono[s - 1];
    for (int k = s - 2; k >= 0; k--) v = v * t + mono[k];
    return v;
}

/* Taylor coefficients at `a` of Σ mono_j t^j: out_k = Σ_j mono_j C(j,k) a^(j-k). */
static void taylor_at(const Kernel *K, const double *mono, double a, double *out) {
    int s = K->s;
    double pw[MAX_S];
    pw[0] = 1.0;
    for (int k = 1; k < s; k++) pw[k] = pw[k - 1] * a; /* numpy's a ** lag, to ~1 ulp a step */
    for (int k = 0; k < s; k++) {
        double acc = 0.0;
        for (int j = k; j < s; j++) acc += mono[j] * (K->binom[j * s + k] * pw[j - k]);
        out[k] = acc;
    }
}

/* One row's unrefined hull over [0, T] and tail bound over [T, ∞). */
static inline int hull_row(const Kernel *K, const double *c, double lo, double hi) {
    int s = K->s, nh = K->nh, w = nh + s;
    double y[MAX_S + MAX_S + MAX_E];
    vecmat(c, K->fast, s, w, y);
    for (int j = 0; j < nh; j++)
        if (!(y[j] >= lo && y[j] <= hi)) return 0;
    double neg = 0.0, pos = 0.0;
    for (int j = nh; j < w; j++) {
        if (y[j] < 0.0) neg += y[j];
        else pos += y[j];
    }
    /* numpy sums min(tail, 0) and max(tail, 0): the same terms, zeros add nothing */
    return neg >= lo && pos <= hi;
}

/* hull(coefficients (R, s), lower (R,), upper (R,), ok (R,) bytes) -> rows not proven */
static PyObject *Kernel_hull(Kernel *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 4) return PyErr_Format(PyExc_TypeError, "hull: 4 arguments");
    Buf c, lo, hi, ok;
    if (get(args[0], &c, 'd', -1, 0, "coefficients") < 0) return NULL;
    Py_ssize_t R = N(&c) / self->s;
    if (get(args[1], &lo, 'd', R, 0, "lower") < 0) goto e1;
    if (get(args[2], &hi, 'd', R, 0, "upper") < 0) goto e2;
    if (get(args[3], &ok, 'b', R, 1, "ok") < 0) goto e3;
    Py_ssize_t open = 0;
    unsigned char *o = (unsigned char *)ok.view.buf;
    for (Py_ssize_t r = 0; r < R; r++) {
        o[r] = (unsigned char)hull_row(self, D(&c) + r * self->s, D(&lo)[r], D(&hi)[r]);
        open += !o[r];
    }
    release(&ok), release(&hi), release(&lo), release(&c);
    return PyLong_FromSsize_t(open);
e3:
    release(&hi);
e2:
    release(&lo);
e1:
    release(&c);
    return NULL;
}

/* ---------------------------------------------------------------- stationary points --- */

/* Roots of the monic z^d + a[d-1] z^(d-1) + … + a[0] (Aberth–Ehrlich), as (re, im) pairs.
 * Real arithmetic throughout: C99's complex division and cabs (Smith's algorithm, hypot) cost
 * several times more and their overflow care is not needed at these magnitudes.
 * Returns 0, or -1 when it did not converge (the caller then takes numpy's eigenvalues). */
static int monic_roots(const double *a, int d, double *zr, double *zi, int warm) {
    if (d == 1) {
        zr[0] = -a[0], zi[0] = 0.0;
        return 0;
    }
    /* Start from the given guesses (warm), moved off the real axis (real starts stay real: a
     * complex pair could not be found) and apart; else on a circle of the Cauchy radius's
     * scale, rotated off the real axis. */
    int zero = 1;
    for (int k = 0; k < d; k++) zero &= a[k] == 0.0;
    if (zero) {
        for (int k = 0; k < d; k++) zr[k] = zi[k] = 0.0;
        return 0;
    }
    double scale = 0.0;
    for (int k = 0; warm && k < d; k++) scale = fmax(scale, fabs(zr[k]) + fabs(zi[k]));
    if (warm && scale > 0.0 && isfinite(scale)) {
        for (int k = 0; k < d; k++) {
            double nudge = 1e-6 * (fabs(zr[k]) + fabs(zi[k]) + 1e-3 * scale);
            zi[k] += (k % 2 ? -nudge : nudge) * (1.0 + 0.1 * k);
        }
    } else {
        double radius = 0.0;
        for (int k = 0; k < d; k++) {
            double r = pow(fabs(a[k]), 1.0 / (double)(d - k));
            if (r > radius) radius = r;
        }
        for (int k = 0; k < d; k++) {
            double angle = 2.0 * M_PI * k / d + 0.4;
            zr[k] = radius * cos(angle), zi[k] = radius * sin(angle);
        }
    }
    /* A root is done when p(z) is at the rounding level of its own evaluation (backward
     * error ≤ 8 eps Σ|a_k||z|^k) or its step is below eps |z|. */
    int done[MAX_S] = {0}, left = d;
    const double eps2 = DBL_EPSILON * DBL_EPSILON;
    for (int it = 0; it < 500 && left; it++) {
        for (int i = 0; i < d; i++) {
            if (done[i]) continue;
            double xr = zr[i], xi = zi[i];
            double pr = 1.0, pi = 0.0, dr = 0.0, di = 0.0, bound = 1.0;
            double az = sqrt(xr * xr + xi * xi);
            for (int k = d - 1; k >= 0; k--) {
                double t = dr * xr - di * xi + pr; /* dp = dp z + p */
                di = dr * xi + di * xr + pi, dr = t;
                t = pr * xr - pi * xi + a[k]; /* p = p z + a_k */
                pi = pr * xi + pi * xr, pr = t;
                bound = bound * az + fabs(a[k]);
            }
            double bnd = 8.0 * DBL_EPSILON * bound;
            if (pr * pr + pi * pi <= bnd * bnd) {
                done[i] = 1, left--;
                continue;
            }
            double den = dr * dr + di * di; /* ratio = p / dp */
            if (den == 0.0) return -1;
            double rr = (pr * dr + pi * di) / den, ri = (pi * dr - pr * di) / den;
            double sr = 0.0, si = 0.0; /* sum = Σ 1 / (z_i − z_j) */
            for (int j = 0; j < d; j++) {
                if (j == i) continue;
                double ur = xr - zr[j], ui = xi - zi[j], uu = ur * ur + ui * ui;
                if (uu == 0.0) return -1;
                sr += ur / uu, si -= ui / uu;
            }
            double qr = 1.0 - (rr * sr - ri * si), qi = -(rr * si + ri * sr);
            double qq = qr * qr + qi * qi; /* w = ratio / (1 − ratio·sum) */
            if (qq == 0.0) return -1;
            double wr = (rr * qr + ri * qi) / qq, wi = (ri * qr - rr * qi) / qq;
            zr[i] = xr - wr, zi[i] = xi - wi;
            if (wr * wr + wi * wi <= eps2 * (zr[i] * zr[i] + zi[i] * zi[i])) done[i] = 1, left--;
        }
    }
    if (left) return -1;
    for (int i = 0; i < d; i++) {
        for (int step = 0; step < 2; step++) { /* Newton's polish, z -= p / p' */
            double xr = zr[i], xi = zi[i], pr = 1.0, pi = 0.0, dr = 0.0, di = 0.0;
            for (int k = d - 1; k >= 0; k--) {
                double t = dr * xr - di * xi + pr;
                di = dr * xi + di * xr + pi, dr = t;
                t = pr * xr - pi * xi + a[k];
                pi = pr * xi + pi * xr, pr = t;
            }
            double den = dr * dr + di * di;
            if (den == 0.0 || (pr == 0.0 && pi == 0.0)) break;
            zr[i] = xr - (pr * dr + pi * di) / den, zi[i] = xi - (pi * dr - pr * di) / den;
        }
        if (!isfinite(zr[i]) || !isfinite(zi[i])) return -1;
    }
    return 0;
}

/* Candidates of one row (t[0] = 0, then the real parts of the roots of P' − λP, clipped at 0;
 * none past 700/λ) and the row's values there; mono gets P's power coefficients.
 * Returns -1 for a row whose leading coefficient is negligible (numpy decides it). */
static int candidates_row(Kernel *K, const double *c, double *mono, double *t, double *f,
                          Py_ssize_t row) {
    int s = K->s;
    double lam = K->lam;
    vecmat(c, K->poly, s, s, mono);
    t[0] = 0.0;
    if (s > 1) {
        double q[MAX_S], scale = 0.0;
        for (int k = 0; k < s; k++) q[k] = -lam * mono[k];
        for (int k = 0; k < s - 1; k++) q[k] += mono[k + 1] * (double)(k + 1);
        for (int k = 0; k < s; k++)
            if (fabs(q[k]) > scale) scale = fabs(q[k]);
        double lead = q[s - 1];
        if (!(fabs(lead) > 1e-12 * scale)) return -1;
        double a[MAX_S], zr[MAX_S], zi[MAX_S];
        for (int k = 0; k < s - 1; k++) a[k] = q[k] / lead;
        int warm = row >= 0 && row < K->warm_rows && K->warm_ok[row];
        if (warm) {
            memcpy(zr, K->warm_re + row * MAX_S, sizeof(double) * (size_t)(s - 1));
            memcpy(zi, K->warm_im + row * MAX_S, sizeof(double) * (size_t)(s - 1));
        }
        if (monic_roots(a, s - 1, zr, zi, warm) < 0 && (!warm || monic_roots(a, s - 1, zr, zi, 0) < 0))
            return -1;
        if (row >= 0 && row < K->warm_rows) {
            memcpy(K->warm_re + row * MAX_S, zr, sizeof(double) * (size_t)(s - 1));
            memcpy(K->warm_im + row * MAX_S, zi, sizeof(double) * (size_t)(s - 1));
            K->warm_ok[row] = 1;
        }
        double limit = 700.0 / lam;
        for (int k = 1; k < s; k++) {
            double r = zr[k - 1];
            r = r > 0.0 ? r : 0.0;
            t[k] = r <= limit ? r : 0.0;
        }
    }
    for (int k = 0; k < s; k++) f[k] = horner(mono, s, t[k]) * exp(-lam * t[k]);
    return 0;
}

/* candidates(coefficients (R, s), t out (R, s), f out (R, s)) -> True, or False when a row
 * needs numpy's general root finder (nothing useful is written then) */
static PyObject *Kernel_candidates(Kernel *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 3) return PyErr_Format(PyExc_TypeError, "candidates: 3 arguments");
    Buf c, t, f;
    if (get(args[0], &c, 'd', -1, 0, "coefficients") < 0) return NULL;
    Py_ssize_t n = N(&c);
    if (get(args[1], &t, 'd', n, 1, "t") < 0) goto e1;
    if (get(args[2], &f, 'd', n, 1, "f") < 0) goto e2;
    int s = self->s, ok = 1;
    double mono[MAX_S];
    for (Py_ssize_t r = 0; r < n / s && ok; r++)
        ok = candidates_row(self, D(&c) + r * s, mono, D(&t) + r * s, D(&f) + r * s, -1) == 0;
    release(&f), release(&t), release(&c);
    return PyBool_FromLong(ok);
e2:
    release(&t);
e1:
    release(&c);
    return NULL;
}

/* ---------------------------------------------------------------- monotone test ------- */

static int monotone_row(const Kernel *K, const double *c, const double *times,
                        const double *values, double lo, double hi) {
    int s = K->s;
    double lam = K->lam;
    double kt[MAX_S] = {0}, kf[MAX_S] = {0};
    for (int k = 0; k < s; k++) kt[k] = times[k], kf[k] = values[k];
    for (int i = 1; i < s; i++) { /* insertion sort by time (ties have equal values) */
        double vt = kt[i], vf = kf[i];
        int j = i - 1;
        for (; j >= 0 && kt[j] > vt; j--) kt[j + 1] = kt[j], kf[j + 1] = kf[j];
        kt[j + 1] = vt, kf[j + 1] = vf;
    }
    double end = kt[s - 1] > K->horizon ? kt[s - 1] : K->horizon;
    double mono[MAX_S] = {0}, taylor[MAX_S] = {0};
    vecmat(c, K->poly, s, s, mono);
    taylor_at(K, mono, end, taylor);
    double f_end = taylor[0] * exp(-lam * end);
    int ok = 1;
    for (int p = 0; p < s; p++) {
        double a = kt[p], b = p + 1 < s ? kt[p + 1] : end;
        double fa = kf[p], fb = p + 1 < s ? kf[p + 1] : f_end;
        double h = b - a, vals[MAX_S], beta[MAX_S], hq[MAX_S];
        for (int k = 0; k < s; k++) vals[k] = horner(mono, s, a + h * K->nodes[k]);
        vecmat(vals, K->coll, s, s, beta);
        vecmat(beta, K->deriv, s, s, hq);
        double mx = -INFINITY, mn = INFINITY;
        for (int k = 0; k < s; k++) {
            hq[k] -= (lam * h) * beta[k];
            if (hq[k] > mx) mx = hq[k];
            if (hq[k] < mn) mn = hq[k];
        }
        double decay = exp(-lam * a);
        double rise = (mx > 0.0 ? mx : 0.0) * decay, fall = (-mn > 0.0 ? -mn : 0.0) * decay;
        double top = fmin(fa + rise, fb + fall), bottom = fmax(fa - fall, fb - rise);
        if (!(top <= hi && bottom >= lo)) ok = 0;
    }
    if (!(f_end <= hi && f_end >= lo)) ok = 0;
    if (!ok) return 0;
    int nonneg = 1, nonpos = 1;
    for (int k = 0; k < s; k++) {
        double d = -lam * taylor[k] + (k + 1 < s ? taylor[k + 1] * (double)(k + 1) : 0.0);
        if (!(d >= 0.0)) nonneg = 0;
        if (!(d <= 0.0)) nonpos = 0;
    }
    if (nonneg || nonpos) return 1;
    double neg = 0.0, pos = 0.0, decay = exp(-lam * end);
    for (int k = 0; k < s; k++) {
        double v = taylor[k] * K->tail_peak[k] * decay;
        if (v < 0.0) neg += v;
        else pos += v;
    }
    return neg >= lo && pos <= hi;
}

/* monotone(coefficients, times, values (R, s), lower, upper (R,), ok out (R,) bytes) */
static PyObject *Kernel_monotone(Kernel *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 6) return PyErr_Format(PyExc_TypeError, "monotone: 6 arguments");
    Buf b[6];
    const char *names[6] = {"coefficients", "times", "values", "lower", "upper", "ok"};
    int got = 0, s = self->s;
    Py_ssize_t R = -1;
    for (; got < 6; got++) {
        Py_ssize_t n = got == 0 ? -1 : (got < 3 ? R * s : R);
        if (get(args[got], &b[got], got == 5 ? 'b' : 'd', n, got == 5, names[got]) < 0) break;
        if (got == 0) R = N(&b[0]) / s;
    }
    if (got < 6) {
        while (got-- > 0) release(&b[got]);
        return NULL;
    }
    unsigned char *ok = (unsigned char *)b[5].view.buf;
    for (Py_ssize_t r = 0; r < R; r++)
        ok[r] = (unsigned char)monotone_row(self, D(&b[0]) + r * s, D(&b[1]) + r * s,
                                            D(&b[2]) + r * s, D(&b[3])[r], D(&b[4])[r]);
    for (int k = 5; k >= 0; k--) release(&b[k]);
    Py_RETURN_NONE;
}

/* ---------------------------------------------------------------- the exact check ----- */

/* check(coefficients (n_c, s), lower, upper, qp_lower, qp_upper (n_c,), new out (n_c s),
 *       breakpoints out (n_c, s)) -> (code, n_new, found)
 * Problem._check up to the refinement: code 0 proven by the hull; 1 a row passes a true
 * bound at a stationary point (found: ((row, t), …) at each bad row's worst excess); 2 proven
 * by the monotone test; 3 refinement needed (found: the open rows; breakpoints holds the
 * candidates of the rows the hull did not prove, 0 elsewhere); -1 a row needs numpy's root
 * finder (nothing else done). new[:n_new]: the candidates, increasing, at which a row passes
 * the QP's bounds, one of each run closer than 1e-9 s. */
static PyObject *check_core(Kernel *self, const double *c, Py_ssize_t R, const double *lo,
                            const double *hi, const double *qlo, const double *qhi, double *nw,
                            double *bp);

static PyObject *Kernel_check(Kernel *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 7) return PyErr_Format(PyExc_TypeError, "check: 7 arguments");
    Buf b[7];
    const char *names[7] = {"coefficients", "lower", "upper", "qp_lower", "qp_upper", "new",
                            "breakpoints"};
    int got = 0, s = self->s;
    Py_ssize_t R = -1;
    for (; got < 7; got++) {
        Py_ssize_t n = got == 0 ? -1 : (got < 5 ? R : R * s);
        if (get(args[got], &b[got], 'd', n, got >= 5, names[got]) < 0) break;
        if (got == 0) R = N(&b[0]) / s;
    }
    if (got < 7) {
        while (got-- > 0) release(&b[got]);
        return NULL;
    }
    PyObject *result = check_core(self, D(&b[0]), R, D(&b[1]), D(&b[2]), D(&b[3]), D(&b[4]),
                                  D(&b[5]), D(&b[6]));
    for (int k = 6; k >= 0; k--) release(&b[k]);
    return result;
}

/* Kernel_check's work on rows c (R, s): the same (code, n_new, found). */
static PyObject *check_core(Kernel *self, const double *c, Py_ssize_t R, const double *lo,
                            const double *hi, const double *qlo, const double *qhi, double *nw,
                            double *bp) {
    int s = self->s;
    PyObject *found = NULL, *result = NULL;
    unsigned char *state = calloc((size_t)R + 1, 1); /* 1 hull-open, 2 bad, 3 monotone-open */
    double *t = malloc(sizeof(double) * (size_t)(R * s + 1));
    double *f = malloc(sizeof(double) * (size_t)(R * s + 1));
    if (!state || !t || !f) {
        PyErr_NoMemory();
        goto done;
    }
    memset(bp, 0, sizeof(double) * (size_t)(R * s));
    if (R > self->warm_rows) { /* the rows' warm starts, kept for the kernel's life */
        free(self->warm_re), free(self->warm_im), free(self->warm_ok);
        self->warm_re = malloc(sizeof(double) * (size_t)(R * MAX_S));
        self->warm_im = malloc(sizeof(double) * (size_t)(R * MAX_S));
        self->warm_ok = calloc((size_t)R, 1);
        self->warm_rows = self->warm_re && self->warm_im && self->warm_ok ? R : 0;
    }
    Py_ssize_t n_open = 0, n_new = 0, n_bad = 0, n_mono_open = 0;
    double mono[MAX_S];
    for (Py_ssize_t r = 0; r < R; r++)
        if (!hull_row(self, c + r * s, lo[r], hi[r])) state[r] = 1, n_open++;
    int code = 0;
    if (n_open) {
        for (Py_ssize_t r = 0; r < R; r++) {
            if (!state[r]) continue;
            if (candidates_row(self, c + r * s, mono, t + r * s, f + r * s, r) < 0) {
                code = -1;
                break;
            }
        }
    }
    if (code == 0 && n_open) {
        for (Py_ssize_t r = 0; r < R; r++) {
            if (!state[r]) continue;
            double worst = -INFINITY;
            for (int k = 0; k < s; k++) {
                double v = f[r * s + k];
                if (v > qhi[r] || v < qlo[r]) { /* insertion into the sorted list */
                    double x = t[r * s + k];
                    Py_ssize_t j = n_new;
                    for (; j > 0 && nw[j - 1] > x; j--) nw[j] = nw[j - 1];
                    nw[j] = x, n_new++;
                }
                double excess = fmax(v - hi[r], lo[r] - v);
                if (excess > worst) worst = excess;
            }
            if (worst > 0.0) state[r] = 2, n_bad++;
        }
        if (n_bad) {
            code = 1;
            found = PyTuple_New(n_bad);
            if (!found) goto done;
            Py_ssize_t i = 0;
            for (Py_ssize_t r = 0; r < R; r++) {
                if (state[r] != 2) continue;
                int arg = 0;
                double best = -INFINITY;
                for (int k = 0; k < s; k++) {
                    double v = f[r * s + k], excess = fmax(v - hi[r], lo[r] - v);
                    if (excess > best) best = excess, arg = k; /* first maximum, as argmax */
                }
                PyObject *pair = Py_BuildValue("(nd)", r, t[r * s + arg]);
                if (!pair) goto done;
                PyTuple_SET_ITEM(found, i++, pair);
            }
        } else {
            for (Py_ssize_t r = 0; r < R; r++) {
                if (!state[r]) continue;
                memcpy(bp + r * s, t + r * s, sizeof(double) * (size_t)s);
                if (!monotone_row(self, c + r * s, t + r * s, f + r * s, lo[r], hi[r]))
                    state[r] = 3, n_mono_open++;
            }
            code = n_mono_open ? 3 : 2;
            if (code == 3) {
                found = PyTuple_New(n_mono_open);
                if (!found) goto done;
                Py_ssize_t i = 0;
                for (Py_ssize_t r = 0; r < R; r++)
                    if (state[r] == 3) PyTuple_SET_ITEM(found, i++, PyLong_FromSsize_t(r));
            }
        }
    }
    if (n_new > 1) { /* one instant of each cluster closer than 1e-9 s, as Problem._check_py */
        Py_ssize_t kept = 1;
        for (Py_ssize_t i = 1; i < n_new; i++)
            if (nw[i] - nw[i - 1] > 1e-9) nw[kept++] = nw[i];
        n_new = kept;
    }
    if (!found) found = PyTuple_New(0);
    if (found) result = Py_BuildValue("(inO)", code, code < 0 ? 0 : n_new, found);
done:
    Py_XDECREF(found);
    free(state), free(t), free(f);
    return result;
}

/* ---------------------------------------------------------------- refinement ---------- */

typedef struct { /* a level's pieces: finite [a, b] with β, or tails [a, ∞) with Taylor */
    Py_ssize_t n, cap;
    Py_ssize_t *row;
    double *a, *b, *coef; /* coef: s per piece */
} Pieces;

static int reserve(Pieces *p, Py_ssize_t n, int s) {
    if (n <= p->cap) return 0;
    Py_ssize_t cap = n > 2 * p->cap ? n : 2 * p->cap;
    Py_ssize_t *row = realloc(p->row, sizeof(Py_ssize_t) * (size_t)cap);
    if (row) p->row = row;
    double *a = realloc(p->a, sizeof(double) * (size_t)cap);
    if (a) p->a = a;
    double *b = realloc(p->b, sizeof(double) * (size_t)cap);
    if (b) p->b = b;
    double *coef = realloc(p->coef, sizeof(double) * (size_t)(cap * s));
    if (coef) p->coef = coef;
    if (!row || !a || !b || !coef) return -1;
    p->cap = cap;
    return 0;
}

static void drop(Pieces *p) { free(p->row), free(p->a), free(p->b), free(p->coef); }

static int push(Pieces *p, int s, Py_ssize_t row, double a, double b, const double *coef) {
    if (reserve(p, p->n + 1, s) < 0) return -1;
    p->row[p->n] = row, p->a[p->n] = a, p->b[p->n] = b;
    memcpy(p->coef + p->n * s, coef, sizeof(double) * (size_t)s);
    p->n++;
    return 0;
}

static PyObject *sorted_pairs(const unsigned char *flag, const double *at, Py_ssize_t n) {
    Py_ssize_t k = 0;
    for (Py_ssize_t r = 0; r < n; r++) k += flag[r] != 0;
    PyObject *out = PyTuple_New(k);
    if (!out) return NULL;
    for (Py_ssize_t r = 0, i = 0; r < n; r++) {
        if (!flag[r]) continue;
        PyObject *item = at ? Py_BuildValue("(nd)", r, at[r]) : PyLong_FromSsize_t(r);
        if (!item) {
            Py_DECREF(out);
            return NULL;
        }
        PyTuple_SET_ITEM(out, i++, item);
    }
    return out;
}

/* refine(coefficients (R, s), lower, upper (R,), rows (k,) ints, breakpoints (R, s) or None)
 * -> (satisfied: 1 / 0 / -1 undecided, violations ((row, t), …), undecided (row, …), splits)
 * CertificateKernel.refine, level by level, the pieces of a level in the same order. */
static PyObject *Kernel_refine(Kernel *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 5) return PyErr_Format(PyExc_TypeError, "refine: 5 arguments");
    int s = self->s, ne = self->ne, nh = self->nh, e1 = ne + 1;
    double lam = self->lam, r_split = self->ratio, T = self->horizon;
    Buf c, lo, hi, rows, bp;
    PyObject *result = NULL;
    bp.held = 0;
    if (get(args[0], &c, 'd', -1, 0, "coefficients") < 0) return NULL;
    Py_ssize_t R = N(&c) / s;
    if (get(args[1], &lo, 'd', R, 0, "lower") < 0) goto e1;
    if (get(args[2], &hi, 'd', R, 0, "upper") < 0) goto e2;
    if (get(args[3], &rows, 'i', -1, 0, "rows") < 0) goto e3;
    if (args[4] != Py_None && get(args[4], &bp, 'd', R * s, 0, "breakpoints") < 0) goto e4;
    Pieces fin = {0}, tail = {0}, nfin = {0}, ntail = {0};
    unsigned char *violated = calloc((size_t)R + 1, 2);
    unsigned char *undecided = violated ? violated + R + 1 : NULL;
    double *vt = malloc(sizeof(double) * (size_t)(R + 1));
    unsigned char *open_f = NULL, *open_t = NULL;
    if (!violated || !vt) goto nomem;
    Py_ssize_t nrows = N(&rows), splits = 0, n_violated = 0;
    const double *lov = D(&lo), *hiv = D(&hi);
    double mono[MAX_S], tmp[MAX_S], tay[MAX_S];
    for (Py_ssize_t i = 0; i < nrows; i++) { /* the first partition */
        Py_ssize_t row = IX(&rows, i);
        if (row < 0 || row >= R) {
            PyErr_SetString(PyExc_IndexError, "refine: row out of range");
            goto fail;
        }
        const double *cr = D(&c) + row * s;
        if (!bp.held) {
            vecmat(cr, self->beta0, s, s, tmp);
            if (push(&fin, s, row, 0.0, T, tmp) < 0) goto nomem;
            vecmat(cr, self->taylor0, s, s, tmp);
            if (push(&tail, s, row, T, INFINITY, tmp) < 0) goto nomem;
            continue;
        }
        vecmat(cr, self->poly, s, s, mono);
        double knots[MAX_S + 2];
        const double *br = D(&bp) + row * s;
        double end = T;
        knots[0] = 0.0;
        for (int k = 0; k < s; k++) {
            knots[k + 1] = br[k] > 0.0 ? br[k] : 0.0;
            if (knots[k + 1] > end) end = knots[k + 1];
        }
        knots[s + 1] = end;
        for (int i2 = 1; i2 < s + 2; i2++) { /* sort */
            double v = knots[i2];
            int j = i2 - 1;
            for (; j >= 0 && knots[j] > v; j--) knots[j + 1] = knots[j];
            knots[j + 1] = v;
        }
        for (int p = 0; p < s + 1; p++) {
            double a = knots[p], b = knots[p + 1], h = b - a;
            taylor_at(self, mono, a, tay);
            double hk = 1.0;
            for (int k = 0; k < s; k++) tay[k] *= hk, hk *= h;
            double beta[MAX_S];
            vecmat(tay, self->to_bern, s, s, beta); /* (shifted · h^k) in Bernstein form */
            if (push(&fin, s, row, a, b, beta) < 0) goto nomem;
        }
        taylor_at(self, mono, end, tay);
        if (push(&tail, s, row, end, INFINITY, tay) < 0) goto nomem;
    }
    for (int depth = 0; depth <= self->max_ref; depth++) {
        if (fin.n == 0 && tail.n == 0) break;
        free(open_f), free(open_t);
        open_f = calloc((size_t)fin.n + 1, 1), open_t = calloc((size_t)tail.n + 1, 1);
        if (!open_f || !open_t) goto nomem;
        for (Py_ssize_t i = 0; i < fin.n; i++) {
            Py_ssize_t row = fin.row[i];
            double a = fin.a[i], b = fin.b[i], lo_r = lov[row], hi_r = hiv[row];
            const double *beta = fin.coef + i * s;
            double ex[MAX_E + 1], g[MAX_S * (MAX_E + 1)], gamma[MAX_S + MAX_E], hq[MAX_S];
            for (int j = 0; j < e1; j++) ex[j] = exp(-lam * (a + (b - a) * self->exp_nodes[j]));
            for (int k = 0; k < s; k++)
                for (int j = 0; j < e1; j++) g[k * e1 + j] = beta[k] * ex[j];
            vecmat(g, self->product, s * e1, nh, gamma);
            int any_out = 0;
            int out0 = !(gamma[0] >= lo_r && gamma[0] <= hi_r);
            int outl = !(gamma[nh - 1] >= lo_r && gamma[nh - 1] <= hi_r);
            for (int k = 0; k < nh; k++) any_out |= !(gamma[k] >= lo_r && gamma[k] <= hi_r);
            int bad = out0 || outl;
            vecmat(beta, self->deriv, s, s, hq);
            double mx = -INFINITY, mn = INFINITY;
            for (int k = 0; k < s; k++) {
                hq[k] -= (lam * (b - a)) * beta[k];
                if (hq[k] > mx) mx = hq[k];
                if (hq[k] < mn) mn = hq[k];
            }
            double rise = (mx > 0.0 ? mx : 0.0) * ex[0], fall = (-mn > 0.0 ? -mn : 0.0) * ex[0];
            double fa = gamma[0], fb = gamma[nh - 1];
            double top = fmin(fa + rise, fb + fall), bottom = fmax(fa - fall, fb - rise);
            int proven = top <= hi_r && bottom >= lo_r;
            open_f[i] = (unsigned char)(any_out && !bad && !proven);
            if (bad && !violated[row]) violated[row] = 1, vt[row] = out0 ? a : b, n_violated++;
        }
        for (Py_ssize_t i = 0; i < tail.n; i++) {
            Py_ssize_t row = tail.row[i];
            double lo_r = lov[row], hi_r = hiv[row], decay = exp(-lam * tail.a[i]);
            double neg = 0.0, pos = 0.0, ft = 0.0;
            for (int k = 0; k < s; k++) {
                double v = tail.coef[i * s + k] * self->tail_peak[k] * decay;
                if (k == 0) ft = v;
                if (v < 0.0) neg += v;
                else pos += v;
            }
            int bad = ft < lo_r || ft > hi_r;
            if (bad && !violated[row]) violated[row] = 1, vt[row] = tail.a[i], n_violated++;
            open_t[i] = (unsigned char)(!(neg >= lo_r && pos <= hi_r) && !bad);
        }
        if (n_violated) {
            for (Py_ssize_t i = 0; i < fin.n; i++) open_f[i] &= !violated[fin.row[i]];
            for (Py_ssize_t i = 0; i < tail.n; i++) open_t[i] &= !violated[tail.row[i]];
        }
        if (depth == self->max_ref) {
            for (Py_ssize_t i = 0; i < fin.n; i++)
                if (open_f[i]) undecided[fin.row[i]] = 1;
            for (Py_ssize_t i = 0; i < tail.n; i++)
                if (open_t[i]) undecided[tail.row[i]] = 1;
            break;
        }
        nfin.n = ntail.n = 0;
        for (int side = 0; side < 2; side++) { /* all left halves, then all right halves */
            for (Py_ssize_t i = 0; i < fin.n; i++) {
                if (!open_f[i]) continue;
                if (side == 0) splits++;
                double a = fin.a[i], b = fin.b[i], mid = a + r_split * (b - a);
                vecmat(fin.coef + i * s, side ? self->right : self->left, s, s, tmp);
                if (push(&nfin, s, fin.row[i], side ? mid : a, side ? b : mid, tmp) < 0)
                    goto nomem;
            }
        }
        for (Py_ssize_t i = 0; i < tail.n; i++) {
            if (!open_t[i]) continue;
            splits++;
            const double *ty = tail.coef + i * s;
            double a = tail.a[i];
            vecmat(ty, self->tail_to_bern, s, s, tmp);
            if (push(&nfin, s, tail.row[i], a, a + T, tmp) < 0) goto nomem;
            vecmat(ty, self->tail_shift, s, s, tmp);
            if (push(&ntail, s, tail.row[i], a + T, INFINITY, tmp) < 0) goto nomem;
        }
        Pieces swap = fin;
        fin = nfin, nfin = swap;
        swap = tail, tail = ntail, ntail = swap;
    }
    {
        int any_undecided = 0;
        for (Py_ssize_t r = 0; r < R; r++) any_undecided |= undecided[r];
        int satisfied = n_violated ? 0 : (any_undecided ? -1 : 1);
        PyObject *v = sorted_pairs(violated, vt, R);
        PyObject *u = v ? sorted_pairs(undecided, NULL, R) : NULL;
        if (v && u) result = Py_BuildValue("(iOOn)", satisfied, v, u, splits);
        Py_XDECREF(v);
        Py_XDECREF(u);
    }
    goto fail;
nomem:
    PyErr_NoMemory();
fail:
    drop(&fin), drop(&tail), drop(&nfin), drop(&ntail);
    free(open_f), free(open_t), free(violated), free(vt);
    release(&bp);
e4:
    release(&rows);
e3:
    release(&hi);
e2:
    release(&lo);
e1:
    release(&c);
    return result;
}

static PyMethodDef Kernel_methods[] = {
    {"hull", (PyCFunction)(void (*)(void))Kernel_hull, METH_FASTCALL, "unrefined hull test"},
    {"candidates", (PyCFunction)(void (*)(void))Kernel_candidates, METH_FASTCALL,
     "stationary points and values"},
    {"monotone", (PyCFunction)(void (*)(void))Kernel_monotone, METH_FASTCALL,
     "derivative test on the stationary partition"},
    {"check", (PyCFunction)(void (*)(void))Kernel_check, METH_FASTCALL,
     "Problem._check up to the refinement"},
    {"refine", (PyCFunction)(void (*)(void))Kernel_refine, METH_FASTCALL,
     "de Casteljau refinement"},
    {NULL, NULL, 0, NULL}};

static PyTypeObject KernelType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "mpc._kernels.Kernel",
    .tp_basicsize = sizeof(Kernel),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The certificate's matrices for one basis (built by mpc.CertificateKernel)",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Kernel_init,
    .tp_dealloc = (destructor)Kernel_dealloc,
    .tp_methods = Kernel_methods,
};

/* ---------------------------------------------------------------- the problem's maps --- */

/* Problem (6)'s constant maps, transposed so that every product is a sum of scaled rows
 * (each output's terms are still added in index order, and the compiler can vectorise). */
typedef struct {
    PyObject_HEAD
    int n, m, nc, s, nf;  /* states, inputs, constraint rows, basis size, free unknowns */
    double lam;
    double *mem;
    double *KFt;          /* (n, nc s): the unconstrained trajectory's rows, per state */
    double *KNt;          /* (nf, nc s): their change per free unknown */
    double *KNbt;         /* (s, nc nf): K N by τ-coefficient, for the QP rows */
    double *Ft, *Nt;      /* (n, ne), (nf, ne): η = F x + N ξ, ne = (n + m) s */
    double *P;            /* (n, n): P_s */
    double *tau_mono;     /* (s, s) */
    double *tau0;         /* (s,) */
    Py_ssize_t ne;
} Solver;

static void Solver_dealloc(Solver *self) {
    free(self->mem);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* Solver(KF (nc s, n), KN (nc s, nf), KN_by_tau (s, nc nf), F (ne, n), N (ne, nf), P_s (n, n),
 *        tau_mono (s, s), tau0 (s,), decay, n_states, n_inputs, n_constraints, s, n_free) */
static int Solver_init(Solver *self, PyObject *args, PyObject *kw) {
    PyObject *KF, *KN, *KNb, *F, *Nn, *P, *mono, *tau0;
    double lam;
    int n, m, nc, s, nf;
    if (!PyArg_ParseTuple(args, "OOOOOOOOdiiiii", &KF, &KN, &KNb, &F, &Nn, &P, &mono, &tau0,
                          &lam, &n, &m, &nc, &s, &nf))
        return -1;
    if (n < 1 || m < 1 || nc < 0 || s < 1 || s > MAX_S || nf < 0) {
        PyErr_SetString(PyExc_ValueError, "Solver: bad dimensions");
        return -1;
    }
    Py_ssize_t rows = (Py_ssize_t)nc * s, ne = (Py_ssize_t)(n + m) * s;
    Py_ssize_t total = n * rows + nf * rows + s * (Py_ssize_t)nc * nf + n * ne + nf * ne +
                       (Py_ssize_t)n * n + s * s + s;
    free(self->mem);
    self->mem = malloc(sizeof(double) * (size_t)(total + 1));
    if (!self->mem) {
        PyErr_NoMemory();
        return -1;
    }
    double *q = self->mem;
    self->KFt = q, q += n * rows;
    self->KNt = q, q += nf * rows;
    self->KNbt = q, q += s * (Py_ssize_t)nc * nf;
    self->Ft = q, q += n * ne;
    self->Nt = q, q += nf * ne;
    self->P = q, q += (Py_ssize_t)n * n;
    self->tau_mono = q, q += s * s;
    self->tau0 = q;
    Buf b;
    /* transposed copies of KF, KN, F, N */
    struct { PyObject *o; double *dst; Py_ssize_t r, c; const char *name; } tr[4] = {
        {KF, self->KFt, rows, n, "KF"}, {KN, self->KNt, rows, nf, "KN"},
        {F, self->Ft, ne, n, "F"}, {Nn, self->Nt, ne, nf, "N"}};
    for (int k = 0; k < 4; k++) {
        if (get(tr[k].o, &b, 'd', tr[k].r * tr[k].c, 0, tr[k].name) < 0) return -1;
        for (Py_ssize_t i = 0; i < tr[k].r; i++)
            for (Py_ssize_t j = 0; j < tr[k].c; j++)
                tr[k].dst[j * tr[k].r + i] = D(&b)[i * tr[k].c + j];
        release(&b);
    }
    if (copy_in(KNb, self->KNbt, s * (Py_ssize_t)nc * nf, "KN_by_tau") < 0) return -1;
    if (copy_in(P, self->P, (Py_ssize_t)n * n, "P_s") < 0) return -1;
    if (copy_in(mono, self->tau_mono, s * s, "tau_mono") < 0) return -1;
    if (copy_in(tau0, self->tau0, s, "tau0") < 0) return -1;
    self->n = n, self->m = m, self->nc = nc, self->s = s, self->nf = nf, self->lam = lam;
    self->ne = ne;
    return 0;
}

/* x86-64 with GCC: a second, AVX2 build of the row combinations, chosen at load time by the
 * CPU (an ifunc). The same operations in the same order, two times wider: the same results. */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
#define WIDE __attribute__((target_clones("avx2", "default")))
#else
#define WIDE
#endif

/* y (r,) = Σ_j x_j Mt[j, :] (+ y's own values when accumulate). The first term is assigned,
 * not added to zeros: GCC turns a zeroing loop into memset, whose `rep stosb` callgrind counts
 * byte by byte (19 k "instructions" for one tick's rows). */
WIDE static void combine(const double *Mt, const double *x, Py_ssize_t k, Py_ssize_t r,
                         double *y, int accumulate) {
    Py_ssize_t j = 0;
    if (!accumulate) {
        if (k == 0) {
            for (Py_ssize_t i = 0; i < r; i++) y[i] = 0.0;
            return;
        }
        const double x0 = x[0];
        for (Py_ssize_t i = 0; i < r; i++) y[i] = x0 * Mt[i];
        j = 1;
    }
    for (; j < k; j++) {
        const double xj = x[j], *row = Mt + j * r;
        for (Py_ssize_t i = 0; i < r; i++) y[i] += xj * row[i];
    }
}

/* base_hull(kernel, x (n,), base out (nc, s), lower, upper (nc,)) -> every row proven by the
 * unrefined hull: the hover tick's whole certificate. */
static PyObject *Solver_base_hull(Solver *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 5) return PyErr_Format(PyExc_TypeError, "base_hull: 5 arguments");
    if (!PyObject_TypeCheck(args[0], &KernelType))
        return PyErr_Format(PyExc_TypeError, "base_hull: a Kernel first");
    Kernel *K = (Kernel *)args[0];
    if (K->s != self->s) return PyErr_Format(PyExc_ValueError, "base_hull: kernel basis size");
    Buf x, base, lo, hi;
    Py_ssize_t rows = (Py_ssize_t)self->nc * self->s;
    if (get(args[1], &x, 'd', self->n, 0, "x") < 0) return NULL;
    if (get(args[2], &base, 'd', rows, 1, "base") < 0) goto h1;
    if (get(args[3], &lo, 'd', self->nc, 0, "lower") < 0) goto h2;
    if (get(args[4], &hi, 'd', self->nc, 0, "upper") < 0) goto h3;
    double *b = D(&base);
    combine(self->KFt, D(&x), self->n, rows, b, 0);
    int all = 1;
    for (Py_ssize_t r = 0; r < self->nc && all; r++)
        all = hull_row(K, b + r * self->s, D(&lo)[r], D(&hi)[r]);
    release(&hi), release(&lo), release(&base), release(&x);
    return PyBool_FromLong(all);
h3:
    release(&lo);
h2:
    release(&base);
h1:
    release(&x);
    return NULL;
}

/* eta(x (n,), xi (nf,) or None, out (ne,)): η = F x + N ξ */
static PyObject *Solver_eta(Solver *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 3) return PyErr_Format(PyExc_TypeError, "eta: 3 arguments");
    Buf x, xi, out;
    xi.held = 0;
    if (get(args[0], &x, 'd', self->n, 0, "x") < 0) return NULL;
    if (get(args[2], &out, 'd', self->ne, 1, "out") < 0) goto t1;
    if (args[1] != Py_None && get(args[1], &xi, 'd', self->nf, 0, "xi") < 0) goto t2;
    combine(self->Ft, D(&x), self->n, self->ne, D(&out), 0);
    if (xi.held) combine(self->Nt, D(&xi), self->nf, self->ne, D(&out), 1);
    release(&xi), release(&out), release(&x);
    Py_RETURN_NONE;
t2:
    release(&out);
t1:
    release(&x);
    return NULL;
}

/* out (nc s,) = base + K N ξ: the rows of the plan. */
static void plan_rows(const Solver *self, const double *base, const double *xi, double *out) {
    const Py_ssize_t rows = (Py_ssize_t)self->nc * self->s;
    combine(self->KNt, xi, self->nf, rows, out, 0);
    for (Py_ssize_t i = 0; i < rows; i++) out[i] = base[i] + out[i];
}

/* ½ xᵀ P_s x (+ ½ ξᵀ ξ when xi is not NULL): the plan's cost. */
static double plan_cost(const Solver *self, const double *x, const double *xi) {
    const int n = self->n;
    double total = 0.0;
    for (int i = 0; i < n; i++) {
        double acc = 0.0;
        for (int j = 0; j < n; j++) acc += self->P[i * n + j] * x[j];
        total += x[i] * acc;
    }
    double cost = 0.5 * total;
    if (xi) {
        double ss = 0.0;
        for (Py_ssize_t j = 0; j < self->nf; j++) ss += xi[j] * xi[j];
        cost = cost + 0.5 * ss;
    }
    return cost;
}

/* coeffs(base (nc, s), xi (nf,), out (nc, s)): the rows of the plan, base + K N ξ */
static PyObject *Solver_coeffs(Solver *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 3) return PyErr_Format(PyExc_TypeError, "coeffs: 3 arguments");
    Py_ssize_t rows = (Py_ssize_t)self->nc * self->s;
    Buf base, xi, out;
    if (get(args[0], &base, 'd', rows, 0, "base") < 0) return NULL;
    if (get(args[1], &xi, 'd', self->nf, 0, "xi") < 0) goto c1;
    if (get(args[2], &out, 'd', rows, 1, "out") < 0) goto c2;
    plan_rows(self, D(&base), D(&xi), D(&out));
    release(&out), release(&xi), release(&base);
    Py_RETURN_NONE;
c2:
    release(&xi);
c1:
    release(&base);
    return NULL;
}

/* cost(x (n,), xi (nf,) or None) -> ½ xᵀ P_s x (+ ½ ξᵀ ξ) */
static PyObject *Solver_cost(Solver *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2) return PyErr_Format(PyExc_TypeError, "cost: 2 arguments");
    Buf x, xi;
    xi.held = 0;
    if (get(args[0], &x, 'd', self->n, 0, "x") < 0) return NULL;
    if (args[1] != Py_None && get(args[1], &xi, 'd', self->nf, 0, "xi") < 0) {
        release(&x);
        return NULL;
    }
    double cost = plan_cost(self, D(&x), xi.held ? D(&xi) : NULL);
    release(&xi), release(&x);
    return PyFloat_FromDouble(cost);
}

/* first_input(eta (ne,), trim (m,), out (m,)): trim + ũ(0), ũ(0)_i = τ(0)ᵀ η_u,i */
static PyObject *Solver_first_input(Solver *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 3) return PyErr_Format(PyExc_TypeError, "first_input: 3 arguments");
    Buf eta, trim, out;
    if (get(args[0], &eta, 'd', self->ne, 0, "eta") < 0) return NULL;
    if (get(args[1], &trim, 'd', self->m, 0, "trim") < 0) goto f1;
    if (get(args[2], &out, 'd', self->m, 1, "out") < 0) goto f2;
    int s = self->s;
    const double *eu = D(&eta) + (Py_ssize_t)self->n * s;
    for (int i = 0; i < self->m; i++) {
        double acc = 0.0;
        for (int j = 0; j < s; j++) acc += eu[i * s + j] * self->tau0[j];
        D(&out)[i] = D(&trim)[i] + acc;
    }
    release(&out), release(&trim), release(&eta);
    Py_RETURN_NONE;
f2:
    release(&trim);
f1:
    release(&eta);
    return NULL;
}

/* rows(times (N,), base (nc, s), lower, upper (nc,), G out (N nc, nf), qlo, qhi out (N nc,))
 * rows_governed(times, base, per_unit (nc, s), lower, upper, box_lo, box_hi,
 *               G out (N nc + 1, nf + 1), qlo, qhi out (N nc + 1,))
 * [, start]) -> whether ξ = 0 satisfies every row. Problem._sampled_rows: τ at each instant
 * from its monomial form, G = τᵀ K N, the bounds less the unconstrained trajectory's value;
 * with the governor one more column (the rows per unit κ̂) and the box row. With start, the
 * outputs are buffers of at least start + rows rows, written from row start (the earlier
 * instants' rows stay: Algorithm 1's next iteration only adds instants). */
/* The ungoverned rows of instants tv[0..Nt) into G (Nt nc, nf), qlo, qhi (Nt nc,): τ at each
 * instant from its monomial form, G = τᵀ K N, the bounds less the unconstrained trajectory's
 * value. Returns whether ξ = 0 satisfies every row. */
static int rows_plain(const Solver *self, const double *tv, Py_ssize_t Nt, const double *bv,
                      const double *lo, const double *hi, double *gm, double *l, double *u) {
    const int s = self->s;
    const Py_ssize_t nc = self->nc, nf = self->nf;
    const double *P = self->tau_mono;
    int feasible = 1;
    for (Py_ssize_t k = 0; k < Nt; k++) {
        double t = tv[k], tau[MAX_S], pw[MAX_S], e = exp(-self->lam * t);
        pw[0] = 1.0;
        for (int j = 1; j < s; j++) pw[j] = pw[j - 1] * t; /* numpy's times ** powers */
        for (int i = 0; i < s; i++) {
            double acc = 0.0;
            for (int j = 0; j < s; j++) acc += P[i * s + j] * pw[j];
            tau[i] = acc * e;
        }
        /* the instant's block of G is contiguous, like a row of KN_by_tau */
        combine(self->KNbt, tau, s, nc * nf, gm + k * nc * nf, 0);
        for (Py_ssize_t r = 0; r < nc; r++) {
            double off = 0.0;
            for (int i = 0; i < s; i++) off += bv[r * s + i] * tau[i];
            double lr = lo[r] - off, ur = hi[r] - off;
            l[k * nc + r] = lr, u[k * nc + r] = ur;
            feasible &= lr <= 0.0 && ur >= 0.0;
        }
    }
    return feasible;
}

static PyObject *rows_impl(Solver *self, PyObject *const *args, Py_ssize_t nargs, int gov) {
    int want = gov ? 10 : 7;
    if (nargs != want && nargs != want + 1)
        return PyErr_Format(PyExc_TypeError, "rows: %d or %d arguments", want, want + 1);
    Py_ssize_t start = 0; /* the first row written: G, qlo, qhi may be larger buffers */
    if (nargs == want + 1) {
        start = PyLong_AsSsize_t(args[want]);
        if (start < 0) {
            if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "rows: start < 0");
            return NULL;
        }
    }
    int s = self->s, g = gov ? 1 : 0;
    Py_ssize_t nc = self->nc, nf = self->nf;
    double box_lo = 0.0, box_hi = 0.0;
    if (gov) {
        box_lo = PyFloat_AsDouble(args[5]), box_hi = PyFloat_AsDouble(args[6]);
        if (PyErr_Occurred()) return NULL;
    }
    const int iG = gov ? 7 : 4, iL = gov ? 3 : 2;
    Buf times, base, lo, hi, G, qlo, qhi, per;
    per.held = 0;
    PyObject *result = NULL;
    if (get(args[0], &times, 'd', -1, 0, "times") < 0) return NULL;
    Py_ssize_t Nt = N(&times), nrows = Nt * nc + g, cols = nf + g;
    if (get(args[1], &base, 'd', nc * s, 0, "base") < 0) goto r1;
    if (get(args[iL], &lo, 'd', nc, 0, "lower") < 0) goto r2;
    if (get(args[iL + 1], &hi, 'd', nc, 0, "upper") < 0) goto r3;
    Py_ssize_t exact = nargs == want ? 1 : 0; /* without start: the arrays are the rows */
    if (get(args[iG], &G, 'd', exact ? nrows * cols : -1, 1, "G") < 0) goto r4;
    if (get(args[iG + 1], &qlo, 'd', exact ? nrows : -1, 1, "qlo") < 0) goto r5;
    if (get(args[iG + 2], &qhi, 'd', exact ? nrows : -1, 1, "qhi") < 0) goto r6;
    if (N(&G) < (start + nrows) * cols || N(&qlo) < start + nrows || N(&qhi) < start + nrows) {
        PyErr_SetString(PyExc_ValueError, "rows: buffers too small");
        goto r7;
    }
    if (gov && get(args[2], &per, 'd', nc * s, 0, "per_unit") < 0) goto r7;
    {
        const double *tv = D(&times), *P = self->tau_mono, *bv = D(&base);
        double *gm = D(&G) + start * cols, *l = D(&qlo) + start, *u = D(&qhi) + start;
        int feasible = 1;
        if (!gov) {
            result = PyBool_FromLong(rows_plain(self, tv, Nt, bv, D(&lo), D(&hi), gm, l, u));
            goto r8;
        }
        for (Py_ssize_t k = 0; k < Nt; k++) {
            double t = tv[k], tau[MAX_S], pw[MAX_S], e = exp(-self->lam * t);
            pw[0] = 1.0;
            for (int j = 1; j < s; j++) pw[j] = pw[j - 1] * t; /* numpy's times ** powers */
            for (int i = 0; i < s; i++) {
                double acc = 0.0;
                for (int j = 0; j < s; j++) acc += P[i * s + j] * pw[j];
                tau[i] = acc * e;
            }
            for (Py_ssize_t r = 0; r < nc; r++) {
                double *gr = gm + (k * nc + r) * cols, per_r = 0.0;
                for (Py_ssize_t j = 0; j < nf; j++) gr[j] = 0.0;
                for (int i = 0; i < s; i++) {
                    const double ti = tau[i], *kr = self->KNbt + i * nc * nf + r * nf;
                    for (Py_ssize_t j = 0; j < nf; j++) gr[j] += ti * kr[j];
                    per_r += D(&per)[r * s + i] * ti;
                }
                gr[nf] = per_r;
            }
            for (Py_ssize_t r = 0; r < nc; r++) {
                double off = 0.0;
                for (int i = 0; i < s; i++) off += bv[r * s + i] * tau[i];
                double lr = D(&lo)[r] - off, ur = D(&hi)[r] - off;
                l[k * nc + r] = lr, u[k * nc + r] = ur;
                feasible &= lr <= 0.0 && ur >= 0.0;
            }
        }
        {
            double *gr = gm + (nrows - 1) * cols;
            for (Py_ssize_t j = 0; j < nf; j++) gr[j] = 0.0;
            gr[nf] = 1.0;
            l[nrows - 1] = box_lo, u[nrows - 1] = box_hi;
            feasible &= box_lo <= 0.0 && box_hi >= 0.0;
        }
        result = PyBool_FromLong(feasible);
    }
r8:
    release(&per);
r7:
    release(&qhi);
r6:
    release(&qlo);
r5:
    release(&G);
r4:
    release(&hi);
r3:
    release(&lo);
r2:
    release(&base);
r1:
    release(&times);
    return result;
}

static PyObject *Solver_rows(Solver *self, PyObject *const *a, Py_ssize_t n) {
    return rows_impl(self, a, n, 0);
}
static PyObject *Solver_rows_governed(Solver *self, PyObject *const *a, Py_ssize_t n) {
    return rows_impl(self, a, n, 1);
}

#define FAST(name, doc) {#name, (PyCFunction)(void (*)(void))Solver_##name, METH_FASTCALL, doc}
static PyMethodDef Solver_methods[] = {
    FAST(base_hull, "K F x and the hull test of every row"),
    FAST(eta, "η = F x + N ξ"),
    FAST(coeffs, "base + K N ξ"),
    FAST(cost, "½ xᵀ P_s x + ½ ξᵀ ξ"),
    FAST(first_input, "trim + ũ(0)"),
    FAST(rows, "QP rows at instants"),
    FAST(rows_governed, "QP rows with the governor's column and box"),
    {NULL, NULL, 0, NULL}};

static PyTypeObject SolverType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "mpc._kernels.Solver",
    .tp_basicsize = sizeof(Solver),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Problem (6)'s constant maps (built by mpc.Problem)",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Solver_init,
    .tp_dealloc = (destructor)Solver_dealloc,
    .tp_methods = Solver_methods,
};

/* ---------------------------------------------------------------- small helpers ------- */

/* Every v[i] finite. */
static int all_finite(const double *v, Py_ssize_t n) {
    double acc = 0.0;
    for (Py_ssize_t i = 0; i < n; i++) acc += v[i] * 0.0; /* NaN or ±inf make NaN */
    return acc == 0.0;
}

/* finite(a, b, …) -> every element of every array is finite */
static PyObject *k_finite(PyObject *m, PyObject *const *args, Py_ssize_t nargs) {
    for (Py_ssize_t k = 0; k < nargs; k++) {
        Buf b;
        if (get(args[k], &b, 'd', -1, 0, "array") < 0) return NULL;
        int finite = all_finite(D(&b), N(&b));
        release(&b);
        if (!finite) Py_RETURN_FALSE;
    }
    Py_RETURN_TRUE;
}

/* equal(a, b) -> same length and every element equal (NaN is not equal) */
static PyObject *k_equal(PyObject *m, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2) return PyErr_Format(PyExc_TypeError, "equal: 2 arguments");
    Buf a, b;
    if (get(args[0], &a, 'd', -1, 0, "a") < 0) return NULL;
    if (get(args[1], &b, 'd', -1, 0, "b") < 0) {
        release(&a);
        return NULL;
    }
    int same = N(&a) == N(&b);
    for (Py_ssize_t i = 0; same && i < N(&a); i++) same = D(&a)[i] == D(&b)[i];
    release(&b), release(&a);
    return PyBool_FromLong(same);
}

/* deviation(x (n,), reference (n,), frame (n, n) or None, out (n,)): out = frame (x − ref) */
static PyObject *k_deviation(PyObject *m, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 4) return PyErr_Format(PyExc_TypeError, "deviation: 4 arguments");
    Buf x, ref, T, out;
    T.held = 0;
    if (get(args[0], &x, 'd', -1, 0, "x") < 0) return NULL;
    Py_ssize_t n = N(&x);
    if (n > 64) {
        release(&x);
        return PyErr_Format(PyExc_ValueError, "deviation: at most 64 states");
    }
    if (get(args[1], &ref, 'd', n, 0, "reference") < 0) goto c1;
    if (get(args[3], &out, 'd', n, 1, "out") < 0) goto c2;
    if (args[2] != Py_None && get(args[2], &T, 'd', n * n, 0, "frame") < 0) goto c3;
    double d[64];
    for (Py_ssize_t i = 0; i < n; i++) d[i] = D(&x)[i] - D(&ref)[i];
    for (Py_ssize_t i = 0; i < n; i++) {
        if (!T.held) {
            D(&out)[i] = d[i];
            continue;
        }
        double acc = 0.0;
        for (Py_ssize_t j = 0; j < n; j++) acc += D(&T)[i * n + j] * d[j];
        D(&out)[i] = acc;
    }
    release(&T), release(&out), release(&ref), release(&x);
    Py_RETURN_NONE;
c3:
    release(&out);
c2:
    release(&ref);
c1:
    release(&x);
    return NULL;
}

/* Keep, in order, the values of nw[:k] more than tol from every times[:n]; how many. */
static Py_ssize_t distinct(double *nw, Py_ssize_t k, const double *times, Py_ssize_t n,
                           double tol) {
    Py_ssize_t kept = 0;
    for (Py_ssize_t i = 0; i < k; i++) {
        double v = nw[i], gap = INFINITY;
        for (Py_ssize_t j = 0; j < n; j++) gap = fmin(gap, fabs(v - times[j]));
        if (gap > tol) nw[kept++] = v;
    }
    return kept;
}

/* distinct(new (k,), times (N,), tol) -> m: new[:m] holds, in order, the values of new at
 * more than tol from every one of times */
static PyObject *k_distinct(PyObject *m, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 3) return PyErr_Format(PyExc_TypeError, "distinct: 3 arguments");
    double tol = PyFloat_AsDouble(args[2]);
    if (tol == -1.0 && PyErr_Occurred()) return NULL;
    Buf nw, tv;
    if (get(args[0], &nw, 'd', -1, 1, "new") < 0) return NULL;
    if (get(args[1], &tv, 'd', -1, 0, "times") < 0) {
        release(&nw);
        return NULL;
    }
    Py_ssize_t kept = distinct(D(&nw), N(&nw), D(&tv), N(&tv), tol);
    release(&tv), release(&nw);
    return PyLong_FromSsize_t(kept);
}

/* ---------------------------------------------------------------- active sets ---------- */

/* active_set(times (N,), signs int8 (N nc,), out_times (N,), out_signs int8 (N, nc),
 *            sorted_times out (N,)) -> k: the instants with an active row, increasing, with
 * their signs, in out_*[:k]; every instant, increasing, in sorted_times. (Instants are
 * distinct: the order of equal ones does not arise.) */
static PyObject *k_active_set(PyObject *mod, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 5) return PyErr_Format(PyExc_TypeError, "active_set: 5 arguments");
    Buf t, sg, ot, os, st;
    if (get(args[0], &t, 'd', -1, 0, "times") < 0) return NULL;
    Py_ssize_t n = N(&t);
    if (get(args[1], &sg, 'b', -1, 0, "signs") < 0) goto a1;
    Py_ssize_t nc = n ? N(&sg) / n : 0;
    if (nc * n != N(&sg)) {
        PyErr_SetString(PyExc_ValueError, "active_set: signs not (N, n_c)");
        goto a2;
    }
    if (get(args[2], &ot, 'd', n, 1, "out_times") < 0) goto a2;
    if (get(args[3], &os, 'b', n * nc, 1, "out_signs") < 0) goto a3;
    if (get(args[4], &st, 'd', n, 1, "sorted_times") < 0) goto a4;
    {
        const double *tv = D(&t);
        const signed char *sv = (const signed char *)sg.view.buf;
        double *o = D(&ot), *srt = D(&st);
        signed char *osv = (signed char *)os.view.buf;
        Py_ssize_t k = 0;
        for (Py_ssize_t i = 0; i < n; i++) { /* insertion sort of every instant */
            double v = tv[i];
            Py_ssize_t j = i;
            for (; j > 0 && srt[j - 1] > v; j--) srt[j] = srt[j - 1];
            srt[j] = v;
        }
        for (Py_ssize_t i = 0; i < n; i++) {
            int any = 0;
            for (Py_ssize_t r = 0; r < nc; r++) any |= sv[i * nc + r] != 0;
            if (!any) continue;
            Py_ssize_t j = k; /* insertion by time, rows along */
            for (; j > 0 && o[j - 1] > tv[i]; j--) {
                o[j] = o[j - 1];
                memcpy(osv + j * nc, osv + (j - 1) * nc, (size_t)nc);
            }
            o[j] = tv[i];
            memcpy(osv + j * nc, sv + i * nc, (size_t)nc);
            k++;
        }
        release(&st), release(&os), release(&ot), release(&sg), release(&t);
        return PyLong_FromSsize_t(k);
    }
a4:
    release(&os);
a3:
    release(&ot);
a2:
    release(&sg);
a1:
    release(&t);
    return NULL;
}

/* seed(active_times (k,), active_signs int8 (k, nc), period, initial (I,),
 *      out_times (I + k,), out_signs int8 ((I + k), nc)) -> count
 * The next tick's instants: the initial ones (no active sign), then the active instants
 * shifted by −period that stay > 0 and ≥ 1e-9 from every initial one, with their signs. */
static PyObject *k_seed(PyObject *mod, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 6) return PyErr_Format(PyExc_TypeError, "seed: 6 arguments");
    double period = PyFloat_AsDouble(args[2]);
    if (period == -1.0 && PyErr_Occurred()) return NULL;
    Buf at, as, in, ot, os;
    if (get(args[0], &at, 'd', -1, 0, "active_times") < 0) return NULL;
    Py_ssize_t k = N(&at);
    if (get(args[1], &as, 'b', -1, 0, "active_signs") < 0) goto s1;
    Py_ssize_t nc = k ? N(&as) / k : 0;
    if (get(args[3], &in, 'd', -1, 0, "initial") < 0) goto s2;
    Py_ssize_t ni = N(&in);
    if (get(args[4], &ot, 'd', ni + k, 1, "out_times") < 0) goto s3;
    if (get(args[5], &os, 'b', -1, 1, "out_signs") < 0) goto s4;
    {
        Py_ssize_t width = (ni + k) ? N(&os) / (ni + k) : 0;
        if (k && width != nc) {
            PyErr_SetString(PyExc_ValueError, "seed: out_signs not (I + k, n_c)");
            release(&os);
            goto s4;
        }
        double *o = D(&ot);
        signed char *osv = (signed char *)os.view.buf;
        const signed char *asv = (const signed char *)as.view.buf;
        memcpy(o, D(&in), sizeof(double) * (size_t)ni);
        memset(osv, 0, (size_t)N(&os));
        Py_ssize_t count = ni;
        for (Py_ssize_t i = 0; i < k; i++) {
            double v = D(&at)[i] - period;
            if (!(v > 0.0)) continue;
            double gap = INFINITY;
            for (Py_ssize_t j = 0; j < ni; j++) gap = fmin(gap, fabs(v - D(&in)[j]));
            if (!(gap > 1e-9)) continue; /* a duplicate QP row */
            o[count] = v;
            memcpy(osv + count * width, asv + i * nc, (size_t)nc);
            count++;
        }
        release(&os), release(&ot), release(&in), release(&as), release(&at);
        return PyLong_FromSsize_t(count);
    }
s4:
    release(&ot);
s3:
    release(&in);
s2:
    release(&as);
s1:
    release(&at);
    return NULL;
}

/* qp_signs(duals (k,), out int8 (k,)) -> active rows: the sign of each multiplier */
static PyObject *k_qp_signs(PyObject *mod, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2) return PyErr_Format(PyExc_TypeError, "qp_signs: 2 arguments");
    Buf d, o;
    if (get(args[0], &d, 'd', -1, 0, "duals") < 0) return NULL;
    if (get(args[1], &o, 'b', N(&d), 1, "out") < 0) {
        release(&d);
        return NULL;
    }
    Py_ssize_t active = 0;
    signed char *ov = (signed char *)o.view.buf;
    for (Py_ssize_t i = 0; i < N(&d); i++) {
        double v = D(&d)[i];
        ov[i] = (signed char)(v > 0.0 ? 1 : (v < 0.0 ? -1 : 0));
        active += ov[i] != 0;
    }
    release(&o), release(&d);
    return PyLong_FromSsize_t(active);
}

/* daqp_sense(warm int8 (k,), out int32 (k,)): −1 → 3 (lower active), 0 → 0, +1 → 1 */
static PyObject *k_daqp_sense(PyObject *mod, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2) return PyErr_Format(PyExc_TypeError, "daqp_sense: 2 arguments");
    Buf w, o;
    if (get(args[0], &w, 'b', -1, 0, "warm") < 0) return NULL;
    if (get(args[1], &o, 'i', N(&w), 1, "out") < 0) {
        release(&w);
        return NULL;
    }
    const signed char *wv = (const signed char *)w.view.buf;
    for (Py_ssize_t i = 0; i < N(&w); i++) {
        int v = wv[i] > 0 ? 1 : (wv[i] < 0 ? 3 : 0);
        if (o.view.itemsize == 4) ((int *)o.view.buf)[i] = v;
        else ((long long *)o.view.buf)[i] = v;
    }
    release(&o), release(&w);
    Py_RETURN_NONE;
}

/* ---------------------------------------------------------------- DAQP, called directly --
 *
 * daqp.solve's C entry (daqp_quadprog) taken from the daqp extension already loaded in the
 * process (its symbols are exported): the same compiled solver, so the same iterates and
 * results bit for bit, without the Cython wrapper's per-call memoryviews, arrays and dict
 * (~5 µs a call). The structs are DAQP 0.11's (csrc/include/types.h and api.h of its sdist,
 * MIT licence); mpc/_native.py binds only a daqp whose version it knows to have them. */
#include <dlfcn.h>

typedef struct {
    int n, m, ms;
    double *H, *f, *A, *bupper, *blower;
    int *sense, *break_points;
    int nh, problem_type;
} DaqpProblem;

typedef struct {
    double primal_tol, dual_tol, zero_tol, pivot_tol, progress_tol;
    int cycle_tol, iter_limit;
    double fval_bound, eps_prox, eta_prox, rho_soft, rel_subopt, abs_subopt, sing_tol,
        refactor_tol, time_limit, w_soft;
    int eq_reduction, presolve;
} DaqpSettings;

typedef struct {
    double *x, *lam, fval, soft_slack;
    int exitflag, iter, nodes;
    double solve_time, setup_time;
} DaqpResult;

static void (*daqp_quadprog_fn)(DaqpResult *, DaqpProblem *, DaqpSettings *);
static void (*daqp_defaults_fn)(DaqpSettings *);

/* daqp_bind(path of the loaded daqp extension) -> True when both entries were found */
static PyObject *k_daqp_bind(PyObject *mod, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 1 || !PyUnicode_Check(args[0]))
        return PyErr_Format(PyExc_TypeError, "daqp_bind: the extension's path");
    const char *path = PyUnicode_AsUTF8(args[0]);
    if (!path) return NULL;
    void *lib = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (!lib) return PyErr_Format(PyExc_ImportError, "daqp_bind: %s", dlerror());
    void *solve = dlsym(lib, "daqp_quadprog"), *defaults = dlsym(lib, "daqp_default_settings");
    if (!solve || !defaults) {
        dlclose(lib);
        Py_RETURN_FALSE;
    }
    /* The handle stays open: the functions are used for the process's life. */
    *(void **)&daqp_quadprog_fn = solve;
    *(void **)&daqp_defaults_fn = defaults;
    Py_RETURN_TRUE;
}

/* The least-distance QP min ½‖x‖² s.t. lower ≤ G x ≤ upper by DAQP: warm signs (or NULL) as
 * sense flags (−1 → 3 lower active, +1 → 1) in `sense` (m ints of scratch), x (n,) and the
 * multipliers lam (m,) out, and their signs (an active-set solver's inactive multipliers are
 * exactly 0; `signs` may be `warm`). Returns DAQP's exit flag; releases the GIL meanwhile,
 * as daqp.solve does. */
static int daqp_core(const double *G, Py_ssize_t m, Py_ssize_t n, const double *upper,
                     const double *lower, const signed char *warm, double tol, double *x,
                     double *lam, signed char *signs, int *sense, int *iterations) {
    for (Py_ssize_t i = 0; i < m; i++)
        sense[i] = warm ? (warm[i] > 0 ? 1 : (warm[i] < 0 ? 3 : 0)) : 0;
    DaqpProblem qp = {(int)n,  (int)m, 0, NULL, NULL, m ? (double *)G : NULL,
                      m ? (double *)upper : NULL, m ? (double *)lower : NULL,
                      m ? sense : NULL, NULL, 0, 0};
    DaqpSettings settings;
    daqp_defaults_fn(&settings);
    settings.primal_tol = tol;
    DaqpResult res = {x, m ? lam : NULL, 0.0, 0.0, 0, 0, 0, 0.0, 0.0};
    Py_BEGIN_ALLOW_THREADS
    daqp_quadprog_fn(&res, &qp, &settings);
    Py_END_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < m; i++) {
        double v = lam[i];
        signs[i] = (signed char)(v > 0.0 ? 1 : (v < 0.0 ? -1 : 0));
    }
    *iterations = res.iter;
    return res.exitflag;
}

/* daqp_solve(G (m, n), upper (m,), lower (m,), warm int8 (m,) | None, primal_tol,
 *            x out (n,), lam out (m,), signs out int8 (m,)) -> (exitflag, iterations)
 * As daqp.solve(None, None, G, upper, lower, sense, primal_tol=primal_tol): the
 * least-distance problem, warm signs as sense flags (−1 → 3 lower active, +1 → 1), the
 * multipliers' signs out (an active-set solver's inactive multipliers are exactly 0). */
static PyObject *k_daqp_solve(PyObject *mod, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 8) return PyErr_Format(PyExc_TypeError, "daqp_solve: 8 arguments");
    if (!daqp_quadprog_fn) return PyErr_Format(PyExc_RuntimeError, "daqp_solve: not bound");
    double tol = PyFloat_AsDouble(args[4]);
    if (tol == -1.0 && PyErr_Occurred()) return NULL;
    Buf g, up, lo, w, x, lam, sg;
    if (get(args[5], &x, 'd', -1, 1, "x") < 0) return NULL;
    Py_ssize_t n = N(&x);
    if (get(args[1], &up, 'd', -1, 0, "upper") < 0) goto s1;
    Py_ssize_t m = N(&up);
    if (get(args[0], &g, 'd', m * n, 0, "G") < 0) goto s2;
    if (get(args[2], &lo, 'd', m, 0, "lower") < 0) goto s3;
    w.held = 0;
    if (args[3] != Py_None && get(args[3], &w, 'b', m, 0, "warm") < 0) goto s4;
    if (get(args[6], &lam, 'd', m, 1, "lam") < 0) goto s5;
    if (get(args[7], &sg, 'b', m, 1, "signs") < 0) goto s6;
    if (n > INT_MAX || m > INT_MAX) {
        PyErr_Format(PyExc_ValueError, "daqp_solve: %zd x %zd is too large", m, n);
        goto s7;
    }
    int *sense = (int *)calloc(m > 0 ? (size_t)m : 1, sizeof(int));
    if (!sense) {
        PyErr_NoMemory();
        goto s7;
    }
    int iterations = 0;
    int exitflag = daqp_core(D(&g), m, n, D(&up), D(&lo),
                             w.held ? (const signed char *)w.view.buf : NULL, tol, D(&x),
                             D(&lam), (signed char *)sg.view.buf, sense, &iterations);
    free(sense);
    release(&sg), release(&lam), release(&w), release(&lo), release(&g), release(&up);
    release(&x);
    return Py_BuildValue("(ii)", exitflag, iterations);
s7:
    release(&sg);
s6:
    release(&lam);
s5:
    release(&w);
s4:
    release(&lo);
s3:
    release(&g);
s2:
    release(&up);
s1:
    release(&x);
    return NULL;
}

/* ---------------------------------------------------------------- Algorithm 1's loop ---
 *
 * Problem._solve's iterations without the governor, in one call: the QP rows of the new
 * instants, DAQP, the plan's rows, its cost, the check, the next instants. The same kernels
 * in the same order as the Python loop (mpc/problem.py), so the same plans bit for bit
 * (tests/mpc/test_kernels.py); only the interpreter and numpy's per-call work between them go
 * (~45 % of a two-iteration tick, docs/performance.md). Python keeps the rare paths: the
 * refinement and the root finder of a row of lower degree are called back. */

/* Whether x satisfies, exactly, every row i < upto of lower ≤ G x ≤ upper whose sign is 0
 * (the rows a relaxed QP left out; NaN fails). */
static int rows_hold(const double *G, Py_ssize_t nf, const double *x, const double *lower,
                     const double *upper, const signed char *signs, Py_ssize_t upto) {
    for (Py_ssize_t i = 0; i < upto; i++) {
        if (signs[i] != 0) continue;
        double v = 0.0;
        for (Py_ssize_t j = 0; j < nf; j++) v += G[i * nf + j] * x[j];
        if (!(v >= lower[i] && v <= upper[i])) return 0;
    }
    return 1;
}

/* rows_hold(G (m, nf), x (nf,), lower, upper (m,), signs int8 (m,), upto) -> bool */
static PyObject *k_rows_hold(PyObject *mod, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 6) return PyErr_Format(PyExc_TypeError, "rows_hold: 6 arguments");
    Py_ssize_t upto = PyLong_AsSsize_t(args[5]);
    if (upto == -1 && PyErr_Occurred()) return NULL;
    Buf g, x, lo, hi, sg;
    if (get(args[1], &x, 'd', -1, 0, "x") < 0) return NULL;
    if (get(args[2], &lo, 'd', -1, 0, "lower") < 0) goto h1;
    Py_ssize_t m = N(&lo);
    if (get(args[0], &g, 'd', m * N(&x), 0, "G") < 0) goto h2;
    if (get(args[3], &hi, 'd', m, 0, "upper") < 0) goto h3;
    if (get(args[4], &sg, 'b', m, 0, "signs") < 0) goto h4;
    if (upto < 0 || upto > m) {
        PyErr_Format(PyExc_ValueError, "rows_hold: upto %zd outside [0, %zd]", upto, m);
        release(&sg);
        goto h4;
    }
    int holds = rows_hold(D(&g), N(&x), D(&x), D(&lo), D(&hi),
                          (const signed char *)sg.view.buf, upto);
    release(&sg), release(&hi), release(&g), release(&lo), release(&x);
    return PyBool_FromLong(holds);
h4:
    release(&hi);
h3:
    release(&g);
h2:
    release(&lo);
h1:
    release(&x);
    return NULL;
}

enum { LOOP_BOUNDS = 8 }; /* lower, upper, res_lower, res_upper, qp_lo, qp_hi, gov_lo, gov_hi */

typedef struct {
    PyObject_HEAD
    Solver *solver;
    Kernel *kernel;
    PyObject *proven, *certificate, *rare, *clock;
    Py_buffer base, times, signs, xi, coeffs, breakpoints; /* held for the object's life */
    int held;
    Py_ssize_t cap; /* instants */
    double tol;
    double *mem, *bounds, *G, *qlo, *qhi, *lam, *nw, *G2, *q2lo, *q2hi;
    int *sense;
    signed char *sg2;
    Py_ssize_t *idx;
    long relaxed, relaxed_held; /* relaxed QPs solved, and those whose solution was (9)'s */
} Loop;

static void Loop_clear(Loop *self) {
    if (self->held) {
        PyBuffer_Release(&self->base), PyBuffer_Release(&self->times);
        PyBuffer_Release(&self->signs), PyBuffer_Release(&self->xi);
        PyBuffer_Release(&self->coeffs), PyBuffer_Release(&self->breakpoints);
        self->held = 0;
    }
    Py_CLEAR(self->solver);
    Py_CLEAR(self->kernel);
    Py_CLEAR(self->proven);
    Py_CLEAR(self->certificate);
    Py_CLEAR(self->rare);
    Py_CLEAR(self->clock);
    free(self->mem), free(self->sense), free(self->sg2), free(self->idx);
    self->mem = NULL, self->sense = NULL, self->sg2 = NULL, self->idx = NULL;
}

static void Loop_dealloc(Loop *self) {
    Loop_clear(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int hold(PyObject *obj, Py_buffer *view, Py_ssize_t n, Py_ssize_t itemsize,
                const char *name) {
    if (PyObject_GetBuffer(obj, view, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) {
        PyErr_Format(PyExc_TypeError, "Loop: %s must be a C-contiguous writable array", name);
        return -1;
    }
    if (view->itemsize != itemsize || view->len != n * itemsize) {
        PyErr_Format(PyExc_ValueError, "Loop: %s must hold %zd items of %zd bytes", name, n,
                     itemsize);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

/* Loop(solver, kernel, base (nc, s), times (cap,), signs int8 (cap nc,), xi (nf,),
 *      coeffs (nc, s), breakpoints (nc, s), bounds (8, nc), tolerance, proven, certificate,
 *      rare, clock): the arrays are the Problem's, written in place by run(); bounds are the
 * true, reserve, QP and governed QP bounds; certificate(False, found) makes a violation's
 * Certificate; rare(code, found, reserve) -> (certificate, new or None) does the refinement
 * (code 3) or numpy's check (code < 0) on coeffs; clock() is time.perf_counter_ns. */
static int Loop_init(Loop *self, PyObject *args, PyObject *kw) {
    PyObject *solver, *kernel, *base, *times, *signs, *xi, *coeffs, *bp, *bounds, *proven,
        *certificate, *rare, *clock;
    double tol;
    if (!PyArg_ParseTuple(args, "O!O!OOOOOOOdOOOO", &SolverType, &solver, &KernelType, &kernel,
                          &base, &times, &signs, &xi, &coeffs, &bp, &bounds, &tol, &proven,
                          &certificate, &rare, &clock))
        return -1;
    Loop_clear(self);
    Solver *S = (Solver *)solver;
    if (((Kernel *)kernel)->s != S->s) {
        PyErr_SetString(PyExc_ValueError, "Loop: kernel and solver basis sizes differ");
        return -1;
    }
    Py_buffer tv;
    if (PyObject_GetBuffer(times, &tv, PyBUF_C_CONTIGUOUS) < 0) return -1;
    Py_ssize_t cap = tv.len / (tv.itemsize ? tv.itemsize : 1);
    PyBuffer_Release(&tv);
    Py_ssize_t nc = S->nc, rows = nc * S->s;
    if (hold(base, &self->base, rows, 8, "base") < 0) return -1;
    if (hold(times, &self->times, cap, 8, "times") < 0) goto b1;
    if (hold(signs, &self->signs, cap * nc, 1, "signs") < 0) goto b2;
    if (hold(xi, &self->xi, S->nf, 8, "xi") < 0) goto b3;
    if (hold(coeffs, &self->coeffs, rows, 8, "coeffs") < 0) goto b4;
    if (hold(bp, &self->breakpoints, rows, 8, "breakpoints") < 0) goto b5;
    self->held = 1;
    Py_ssize_t total = LOOP_BOUNDS * nc + 2 * cap * nc * S->nf + 5 * cap * nc + rows + 1;
    self->mem = malloc(sizeof(double) * (size_t)total);
    self->sense = malloc(sizeof(int) * (size_t)(cap * nc + 1));
    self->sg2 = malloc((size_t)(cap * nc + 1));
    self->idx = malloc(sizeof(Py_ssize_t) * (size_t)(cap * nc + 1));
    if (!self->mem || !self->sense || !self->sg2 || !self->idx) {
        PyErr_NoMemory();
        return -1;
    }
    double *q = self->mem;
    self->bounds = q, q += LOOP_BOUNDS * nc;
    self->G = q, q += cap * nc * S->nf;
    self->qlo = q, q += cap * nc;
    self->qhi = q, q += cap * nc;
    self->lam = q, q += cap * nc;
    self->G2 = q, q += cap * nc * S->nf;
    self->q2lo = q, q += cap * nc;
    self->q2hi = q, q += cap * nc;
    self->nw = q;
    if (copy_in(bounds, self->bounds, LOOP_BOUNDS * nc, "bounds") < 0) return -1;
    self->cap = cap, self->tol = tol;
    Py_INCREF(solver), Py_INCREF(kernel), Py_INCREF(proven), Py_INCREF(certificate);
    Py_INCREF(rare), Py_INCREF(clock);
    self->solver = S, self->kernel = (Kernel *)kernel, self->proven = proven;
    self->certificate = certificate, self->rare = rare, self->clock = clock;
    return 0;
b5:
    PyBuffer_Release(&self->coeffs);
b4:
    PyBuffer_Release(&self->xi);
b3:
    PyBuffer_Release(&self->signs);
b2:
    PyBuffer_Release(&self->times);
b1:
    PyBuffer_Release(&self->base);
    return -1;
}

/* run(x (n,), times (N0,), warm int8 (≥ min(N0, n_max) nc,) | None, max_iterations, n_max,
 *     deadline_ns | None, reserve) -> (status, converged, iterations, N, history, certificate)
 * status 0 certified, 1 uncertified, 2 time budget, 3 infeasible, 4 solver error (then
 * certificate is None); the instants are times[:N], their signs signs[:N nc], the plan's
 * free unknowns xi and rows coeffs. The caller has filled base (Solver.base_hull, x's
 * unconstrained rows, not all proven). */
static PyObject *Loop_run(Loop *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 7) return PyErr_Format(PyExc_TypeError, "run: 7 arguments");
    if (!self->held || !daqp_quadprog_fn)
        return PyErr_Format(PyExc_RuntimeError, "run: not initialised or DAQP not bound");
    Solver *S = self->solver;
    const Py_ssize_t nc = S->nc, nf = S->nf, rows = nc * S->s;
    long max_iterations = PyLong_AsLong(args[3]);
    Py_ssize_t n_max = PyLong_AsSsize_t(args[4]);
    int has_deadline = args[5] != Py_None;
    long long deadline = has_deadline ? PyLong_AsLongLong(args[5]) : 0;
    int reserve = PyObject_IsTrue(args[6]);
    if (PyErr_Occurred() || reserve < 0) return NULL;
    if (n_max < 0 || n_max > self->cap)
        return PyErr_Format(PyExc_ValueError, "run: n_max %zd outside [0, %zd]", n_max,
                            self->cap);
    Buf x, tin, warm;
    warm.held = 0;
    if (get(args[0], &x, 'd', S->n, 0, "x") < 0) return NULL;
    if (get(args[1], &tin, 'd', -1, 0, "times") < 0) {
        release(&x);
        return NULL;
    }
    Py_ssize_t n_t = N(&tin) < n_max ? N(&tin) : n_max;
    if (args[2] != Py_None && get(args[2], &warm, 'b', -1, 0, "warm") < 0) goto fail_args;
    if (warm.held && N(&warm) < n_t * nc) {
        PyErr_Format(PyExc_ValueError, "run: warm has %zd signs for %zd rows", N(&warm),
                     n_t * nc);
        goto fail_args;
    }
    double *T = (double *)self->times.buf, *xi = (double *)self->xi.buf;
    double *coeffs = (double *)self->coeffs.buf, *bp = (double *)self->breakpoints.buf;
    const double *base = (const double *)self->base.buf, *xv = D(&x);
    signed char *sg = (signed char *)self->signs.buf;
    const double *bd = self->bounds;
    const double *lo = bd + (reserve ? 2 : 0) * nc, *hi = bd + (reserve ? 3 : 1) * nc;
    const double *qlo_b = bd + (reserve ? 6 : 4) * nc, *qhi_b = bd + (reserve ? 7 : 5) * nc;
    double *nw = self->nw;
    memcpy(T, D(&tin), sizeof(double) * (size_t)n_t);
    for (Py_ssize_t i = 0; i < n_t * nc; i++)
        sg[i] = warm.held ? ((const signed char *)warm.view.buf)[i] : 0;
    release(&warm), release(&tin);

    PyObject *history = PyList_New(0), *certificate = NULL;
    if (!history) goto fail_x;
    int status = 1, converged = 0;
    long iterations = 0;
    Py_ssize_t rebuilt = 0; /* instants whose rows are built (the rest are appended) */
    Py_ssize_t relax_from = 0; /* rows of the last QP, when this one only adds rows */
    for (;;) {
        iterations++;
        int origin_feasible = rows_plain(S, T + rebuilt, n_t - rebuilt, base, qlo_b, qhi_b,
                                         self->G + rebuilt * nc * nf, self->qlo + rebuilt * nc,
                                         self->qhi + rebuilt * nc);
        if (rebuilt) origin_feasible = 0; /* only read on the first iteration */
        rebuilt = n_t;
        const Py_ssize_t m = n_t * nc;
        if (iterations == 1 && origin_feasible) {
            /* the unconstrained minimiser is feasible: it solves (9) exactly */
            for (Py_ssize_t j = 0; j < nf; j++) xi[j] = 0.0;
            for (Py_ssize_t i = 0; i < m; i++) sg[i] = 0;
            memcpy(coeffs, base, sizeof(double) * (size_t)rows);
        } else {
            int qp_iterations = 0, exitflag = 0, solved = 0;
            if (relax_from > 0) {
                /* (9) on the last QP's active rows and the new instants' rows only: a
                 * relaxation, whose optimum is (9)'s when it holds every row left out. */
                const double *G = self->G, *ql = self->qlo, *qh = self->qhi;
                Py_ssize_t k = 0;
                for (Py_ssize_t i = 0; i < m; i++) {
                    if (i < relax_from && sg[i] == 0) continue;
                    self->idx[k] = i;
                    memcpy(self->G2 + k * nf, G + i * nf, sizeof(double) * (size_t)nf);
                    self->q2lo[k] = ql[i], self->q2hi[k] = qh[i], self->sg2[k] = sg[i];
                    k++;
                }
                if (k < m) { /* else nothing is left out: the QP itself */
                    self->relaxed++;
                    exitflag = daqp_core(self->G2, k, nf, self->q2hi, self->q2lo, self->sg2,
                                         self->tol, xi, self->lam, self->sg2, self->sense,
                                         &qp_iterations);
                    if (exitflag >= 1 && all_finite(xi, nf) &&
                        rows_hold(G, nf, xi, ql, qh, sg, relax_from)) {
                        for (Py_ssize_t j = 0; j < k; j++) sg[self->idx[j]] = self->sg2[j];
                        self->relaxed_held++;
                        solved = 1;
                    }
                }
            }
            if (!solved)
                exitflag = daqp_core(self->G, m, nf, self->qhi, self->qlo, sg, self->tol, xi,
                                     self->lam, sg, self->sense, &qp_iterations);
            if (exitflag < 1) {
                status = exitflag == -1 ? 3 : 4;
                break;
            }
            if (!all_finite(xi, nf)) {
                status = 4;
                break;
            }
            plan_rows(S, base, xi, coeffs);
        }
        PyObject *cost = PyFloat_FromDouble(plan_cost(S, xv, xi));
        if (!cost || PyList_Append(history, cost) < 0) {
            Py_XDECREF(cost);
            goto fail;
        }
        Py_DECREF(cost);
        PyObject *checked = check_core(self->kernel, coeffs, nc, lo, hi, qlo_b, qhi_b, nw, bp);
        if (!checked) goto fail;
        int code = (int)PyLong_AsLong(PyTuple_GET_ITEM(checked, 0));
        Py_ssize_t n_new = PyLong_AsSsize_t(PyTuple_GET_ITEM(checked, 1));
        PyObject *found = PyTuple_GET_ITEM(checked, 2), *verdict = NULL;
        if (code == 0 || code == 2) {
            verdict = self->proven;
            Py_INCREF(verdict);
            if (code == 0) n_new = 0;
        } else if (code == 1) {
            verdict = PyObject_CallFunctionObjArgs(self->certificate, Py_False, found, NULL);
        } else { /* 3: the refinement; < 0: numpy's check of a row of lower degree */
            PyObject *pair = PyObject_CallFunction(self->rare, "iOi", code, found, reserve);
            if (pair && (!PyTuple_Check(pair) || PyTuple_GET_SIZE(pair) != 2)) {
                PyErr_SetString(PyExc_TypeError, "run: rare() must return a pair");
                Py_CLEAR(pair);
            }
            if (pair) {
                verdict = PyTuple_GET_ITEM(pair, 0);
                Py_INCREF(verdict);
                PyObject *more = PyTuple_GET_ITEM(pair, 1);
                if (code < 0) { /* numpy's candidates replace the compiled ones */
                    Buf b;
                    if (get(more, &b, 'd', -1, 0, "new") < 0 || N(&b) > rows) {
                        if (b.held) {
                            release(&b);
                            PyErr_SetString(PyExc_ValueError, "run: too many new instants");
                        }
                        Py_CLEAR(verdict);
                    } else {
                        n_new = N(&b);
                        memcpy(nw, D(&b), sizeof(double) * (size_t)n_new);
                        release(&b);
                    }
                }
                Py_DECREF(pair);
            }
        }
        Py_DECREF(checked);
        if (!verdict) goto fail;
        Py_XSETREF(certificate, verdict);
        PyObject *satisfied = PyObject_GetAttrString(verdict, "satisfied");
        if (!satisfied) goto fail;
        int proven = satisfied == Py_True;
        Py_DECREF(satisfied);
        if (proven) {
            status = 0, converged = 1;
            break;
        }
        if (n_new == 0) { /* within the backed-off bounds, yet not proven by Bézier */
            status = 1, converged = 1;
            break;
        }
        if (iterations >= max_iterations) {
            status = 1;
            break;
        }
        if (has_deadline) {
            PyObject *now = PyObject_CallNoArgs(self->clock);
            if (!now) goto fail;
            long long ns = PyLong_AsLongLong(now);
            Py_DECREF(now);
            if (ns == -1 && PyErr_Occurred()) goto fail;
            if (ns >= deadline) {
                status = 2;
                break;
            }
        }
        if (n_t) n_new = distinct(nw, n_new, T, n_t, 1e-9); /* not sampled yet */
        if (n_new == 0) {
            status = 1;
            break;
        }
        if (n_t + n_new > n_max) { /* drop the inactive instants; the rows are built anew */
            Py_ssize_t kept = 0;
            for (Py_ssize_t k = 0; k < n_t; k++) {
                int any = 0;
                for (Py_ssize_t r = 0; r < nc; r++) any |= sg[k * nc + r] != 0;
                if (!any) continue;
                T[kept] = T[k];
                memmove(sg + kept * nc, sg + k * nc, (size_t)nc);
                kept++;
            }
            n_t = kept;
            if (n_new > n_max - n_t) n_new = n_max - n_t > 0 ? n_max - n_t : 0;
            rebuilt = 0;
            if (n_new == 0) { /* every instant active at N_max: the same QP again */
                status = 1;
                break;
            }
        }
        /* new instants go last, so the active set carries over as the next warm start */
        relax_from = rebuilt ? n_t * nc : 0;
        for (Py_ssize_t i = 0; i < n_new; i++) T[n_t + i] = nw[i];
        for (Py_ssize_t i = n_t * nc; i < (n_t + n_new) * nc; i++) sg[i] = 0;
        n_t += n_new;
    }
    release(&x);
    if (status >= 3) Py_CLEAR(certificate);
    PyObject *out = Py_BuildValue("(iilnNO)", status, converged, iterations, n_t, history,
                                  certificate ? certificate : Py_None);
    Py_XDECREF(certificate);
    return out;
fail:
    Py_XDECREF(certificate);
    Py_DECREF(history);
fail_x:
    release(&x);
    return NULL;
fail_args:
    release(&warm), release(&tin), release(&x);
    return NULL;
}

static PyObject *Loop_counts(Loop *self, PyObject *unused) {
    return Py_BuildValue("(ll)", self->relaxed, self->relaxed_held);
}

static PyMethodDef Loop_methods[] = {
    {"run", (PyCFunction)(void (*)(void))Loop_run, METH_FASTCALL,
     "Algorithm 1's iterations without the governor"},
    {"counts", (PyCFunction)Loop_counts, METH_NOARGS,
     "(relaxed QPs solved, those whose solution held every row left out)"},
    {NULL, NULL, 0, NULL}};

static PyTypeObject LoopType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "mpc._kernels.Loop",
    .tp_basicsize = sizeof(Loop),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Algorithm 1's loop over a Problem's buffers (built by mpc.Problem)",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Loop_init,
    .tp_dealloc = (destructor)Loop_dealloc,
    .tp_methods = Loop_methods,
};

static PyMethodDef module_methods[] = {
    {"daqp_bind", (PyCFunction)(void (*)(void))k_daqp_bind, METH_FASTCALL,
     "find DAQP's C entry in its loaded extension"},
    {"daqp_solve", (PyCFunction)(void (*)(void))k_daqp_solve, METH_FASTCALL,
     "daqp.solve's least-distance call, directly"},
    {"finite", (PyCFunction)(void (*)(void))k_finite, METH_FASTCALL, "all finite"},
    {"equal", (PyCFunction)(void (*)(void))k_equal, METH_FASTCALL, "element-wise equal"},
    {"active_set", (PyCFunction)(void (*)(void))k_active_set, METH_FASTCALL,
     "active instants, increasing"},
    {"seed", (PyCFunction)(void (*)(void))k_seed, METH_FASTCALL, "the next tick's instants"},
    {"qp_signs", (PyCFunction)(void (*)(void))k_qp_signs, METH_FASTCALL, "multipliers' signs"},
    {"daqp_sense", (PyCFunction)(void (*)(void))k_daqp_sense, METH_FASTCALL,
     "warm signs as DAQP's sense flags"},
    {"rows_hold", (PyCFunction)(void (*)(void))k_rows_hold, METH_FASTCALL,
     "the rows a relaxed QP left out hold"},
    {"distinct", (PyCFunction)(void (*)(void))k_distinct, METH_FASTCALL,
     "the new instants not yet sampled"},
    {"deviation", (PyCFunction)(void (*)(void))k_deviation, METH_FASTCALL, "frame (x − ref)"},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "mpc._kernels",
                                    "Compiled kernels of the certificate and Algorithm 1", -1,
                                    module_methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__kernels(void) {
    if (PyType_Ready(&KernelType) < 0 || PyType_Ready(&SolverType) < 0 ||
        PyType_Ready(&LoopType) < 0)
        return NULL;
    PyObject *m = PyModule_Create(&module);
    if (!m) return NULL;
    Py_INCREF(&KernelType);
    if (PyModule_AddObject(m, "Kernel", (PyObject *)&KernelType) < 0) {
        Py_DECREF(&KernelType);
        Py_DECREF(m);
        return NULL;
    }
    Py_INCREF(&SolverType);
    if (PyModule_AddObject(m, "Solver", (PyObject *)&SolverType) < 0) {
        Py_DECREF(&SolverType);
        Py_DECREF(m);
        return NULL;
    }
    Py_INCREF(&LoopType);
    if (PyModule_AddObject(m, "Loop", (PyObject *)&LoopType) < 0) {
        Py_DECREF(&LoopType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
