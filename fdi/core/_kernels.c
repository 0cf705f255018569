/* Compiled kernels of fdi.core: the scalar paths for a single robot's small tables.
 *
 * Each kernel performs the operations of its Python reference in fdi/core in the same
 * order, in C doubles, so it gives the same bits (the build turns floating-point
 * contraction off: no fused multiply-add). The tests hold each kernel to its reference
 * and to the vectorised numpy path bit for bit.
 *
 * The module uses only the buffer protocol (no numpy headers): arrays come in as
 * strided buffers of float64 ("d") or int64 ("l"/"q"), and results are written into
 * float64 arrays the caller allocates.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

typedef struct {
    Py_buffer view;
    int held;
} buf_t;

static void release(buf_t *b, int n) {
    for (int i = 0; i < n; i++) {
        if (b[i].held) {
            PyBuffer_Release(&b[i].view);
            b[i].held = 0;
        }
    }
}

/* A buffer's struct format without its byte-order prefix. */
static const char *format_of(const Py_buffer *v) {
    const char *f = v->format ? v->format : "B";
    return (f[0] == '<' || f[0] == '=' || f[0] == '@') ? f + 1 : f;
}

/* Whether a buffer holds float64 (kind 1), int64 (kind 0) or bool (kind 2). */
static int is_kind(const Py_buffer *v, int kind) {
    const char *f = format_of(v);
    if (kind == 1) {
        return strcmp(f, "d") == 0;
    }
    if (kind == 0) {
        return (strcmp(f, "l") == 0 || strcmp(f, "q") == 0) && v->itemsize == 8;
    }
    return strcmp(f, "?") == 0 && v->itemsize == 1;
}

/* A buffer of ndim dimensions, the last of length last (or any if last < 0), of float64
 * (kind 1), int64 (kind 0) or bool (kind 2). */
static int get(PyObject *obj, buf_t *b, const char *name, int kind, int ndim,
               Py_ssize_t last, int writable) {
    int flags = PyBUF_RECORDS_RO;
    if (writable) {
        flags = PyBUF_RECORDS;
    }
    if (PyObject_GetBuffer(obj, &b->view, flags) < 0) {
        return -1;
    }
    b->held = 1;
    if (!is_kind(&b->view, kind)) {
        static const char *kinds[] = {"int64", "float64", "bool"};
        PyErr_Format(PyExc_TypeError, "%s: need a %s array, got format '%s'", name,
                     kinds[kind], format_of(&b->view));
        return -1;
    }
    if (b->view.ndim != ndim || (last >= 0 && b->view.shape[ndim - 1] != last)) {
        PyErr_Format(PyExc_ValueError, "%s: wrong shape", name);
        return -1;
    }
    return 0;
}

static int consts_of(PyObject *consts, double *c, int n) {
    if (!PyTuple_Check(consts) || PyTuple_GET_SIZE(consts) != n) {
        PyErr_Format(PyExc_TypeError, "consts: need a tuple of %d floats", n);
        return -1;
    }
    for (int i = 0; i < n; i++) {
        c[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(consts, i));
        if (c[i] == -1.0 && PyErr_Occurred()) {
            return -1;
        }
    }
    return 0;
}

#define AT2(b, i, k)                                                              \
    (*(double *)((char *)(b).view.buf + (i) * (b).view.strides[0] +               \
                 (k) * (b).view.strides[1]))
#define AT1(b, i) (*(double *)((char *)(b).view.buf + (i) * (b).view.strides[0]))
#define AT1I(b, i) (*(int64_t *)((char *)(b).view.buf + (i) * (b).view.strides[0]))
#define AT3(b, a, i, k)                                                           \
    (*(double *)((char *)(b).view.buf + (a) * (b).view.strides[0] +               \
                 (i) * (b).view.strides[1] + (k) * (b).view.strides[2]))
#define AT1B(b, i) (*(char *)((char *)(b).view.buf + (i) * (b).view.strides[0]))
#define AT2I(b, i, k)                                                             \
    (*(int64_t *)((char *)(b).view.buf + (i) * (b).view.strides[0] +              \
                  (k) * (b).view.strides[1]))
#define AT2B(b, i, k)                                                             \
    (*(char *)((char *)(b).view.buf + (i) * (b).view.strides[0] +                 \
               (k) * (b).view.strides[1]))

/* The planar vector of two floats, whatever its shape ((2,), (1, 2), a sequence). */
static int pair_of(PyObject *obj, const char *name, double *x, double *y) {
    Py_buffer v;
    if (PyObject_GetBuffer(obj, &v, PyBUF_ND | PyBUF_FORMAT | PyBUF_C_CONTIGUOUS) == 0) {
        const int ok = is_kind(&v, 1) && v.len == 2 * (Py_ssize_t)sizeof(double);
        if (ok) {
            *x = ((double *)v.buf)[0];
            *y = ((double *)v.buf)[1];
        }
        PyBuffer_Release(&v);
        if (ok) {
            return 0;
        }
    } else {
        PyErr_Clear();
    }
    PyObject *seq = PySequence_Fast(obj, name);
    if (seq == NULL) {
        return -1;
    }
    if (PySequence_Fast_GET_SIZE(seq) != 2) {
        Py_DECREF(seq);
        PyErr_Format(PyExc_ValueError, "%s: need two floats", name);
        return -1;
    }
    *x = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(seq, 0));
    *y = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(seq, 1));
    Py_DECREF(seq);
    return PyErr_Occurred() ? -1 : 0;
}

/* table_input(owner, p_nbr, v_nbr, p, v, p_gamma, v_gamma, out, consts) -> None
 *
 * Eq. (7) of the flocking law for a table of m pairs and q owners, written into out
 * (q, 2): fdi.core.flocking.table_input_python's operations in its order. consts is
 * FlockParams.kernel_consts: (eps, r^2, h, r_alpha, d_alpha, c, a + b, a - b, 1 - h,
 * c1_alpha, c2_alpha, c1_gamma, c2_gamma).
 */
static PyObject *table_input(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 9) {
        PyErr_SetString(PyExc_TypeError, "table_input takes 9 arguments");
        return NULL;
    }
    double c[13];
    if (consts_of(args[8], c, 13) < 0) {
        return NULL;
    }
    const double eps = c[0], r2 = c[1], h = c[2], r_alpha = c[3], d_alpha = c[4];
    const double cc = c[5], ab_sum = c[6], ab_diff = c[7], one_h = c[8];
    const double c1 = c[9], c2 = c[10], c1g = c[11], c2g = c[12];
    double gx, gy, ux, uy;
    if (pair_of(args[5], "p_gamma", &gx, &gy) < 0 || pair_of(args[6], "v_gamma", &ux, &uy) < 0) {
        return NULL;
    }
    buf_t b[6];
    memset(b, 0, sizeof b);
    if (get(args[0], &b[0], "owner", 0, 1, -1, 0) < 0 ||
        get(args[1], &b[1], "p_nbr", 1, 2, 2, 0) < 0 ||
        get(args[2], &b[2], "v_nbr", 1, 2, 2, 0) < 0 ||
        get(args[3], &b[3], "p", 1, 2, 2, 0) < 0 ||
        get(args[4], &b[4], "v", 1, 2, 2, 0) < 0 ||
        get(args[7], &b[5], "out", 1, 2, 2, 1) < 0) {
        release(b, 6);
        return NULL;
    }
    const Py_ssize_t m = b[0].view.shape[0], q = b[3].view.shape[0];
    if (b[1].view.shape[0] != m || b[2].view.shape[0] != m || b[4].view.shape[0] != q ||
        b[5].view.shape[0] != q) {
        release(b, 6);
        PyErr_SetString(PyExc_ValueError, "table_input: inconsistent lengths");
        return NULL;
    }
    for (Py_ssize_t i = 0; i < m; i++) {
        int64_t o = AT1I(b[0], i);
        if (o < 0 || o >= q) {
            release(b, 6);
            PyErr_Format(PyExc_ValueError, "owner %lld out of range [0, %zd)", (long long)o, q);
            return NULL;
        }
    }
    for (Py_ssize_t i = 0; i < q; i++) {
        AT2(b[5], i, 0) = 0.0;
        AT2(b[5], i, 1) = 0.0;
    }
    for (Py_ssize_t i = 0; i < m; i++) {
        const Py_ssize_t o = (Py_ssize_t)AT1I(b[0], i);
        const double dx = AT2(b[1], i, 0) - AT2(b[3], o, 0);
        const double dy = AT2(b[1], i, 1) - AT2(b[3], o, 1);
        const double sq = dx * dx + dy * dy;
        double tx, ty;
        if (sq < r2) {
            const double root = sqrt(1.0 + eps * sq);
            const double s_ = (root - 1.0) / eps;
            const double z = s_ / r_alpha;
            double rho;
            if (z < h) {
                rho = 1.0;
            } else if (z <= 1.0) {
                rho = 0.5 * (1.0 + cos(M_PI * (z - h) / one_h));
            } else {
                rho = 0.0;
            }
            rho = rho * (z >= 0 ? 1.0 : 0.0);
            const double zc = (s_ - d_alpha) + cc;
            const double phi_a = rho * (0.5 * (ab_sum * zc / sqrt(1.0 + zc * zc) + ab_diff));
            const double g = c1 * phi_a, k = c2 * rho;
            tx = g * (dx / root) + k * (AT2(b[2], i, 0) - AT2(b[4], o, 0));
            ty = g * (dy / root) + k * (AT2(b[2], i, 1) - AT2(b[4], o, 1));
        } else {
            tx = 0.0;
            ty = 0.0;
        }
        AT2(b[5], o, 0) += tx;
        AT2(b[5], o, 1) += ty;
    }
    for (Py_ssize_t i = 0; i < q; i++) {
        const double zx = AT2(b[3], i, 0) - gx, zy = AT2(b[3], i, 1) - gy;
        const double root = sqrt(1.0 + (zx * zx + zy * zy));
        AT2(b[5], i, 0) += -c1g * (zx / root) - c2g * (AT2(b[4], i, 0) - ux);
        AT2(b[5], i, 1) += -c1g * (zy / root) - c2g * (AT2(b[4], i, 1) - uy);
    }
    release(b, 6);
    Py_RETURN_NONE;
}



/* tracker_step(X, P, P_out, nis, nis_out, own_accel, z, meas_var, consts) -> None
 *
 * One tick of fdi.core.tracking.RelativeTracker.update for tracks whose keys did not
 * change: _predict_state on X (3, m, 2) in place, _predict_covariance of P (6, m) into
 * P_out, then the correction with the readings z (m, 2) of variance meas_var (m,);
 * nis (m,) smoothed into nis_out, or both None. consts: (T, q0..q5, min_meas_var,
 * nis_smoothing). The operations of the Python reference, in its order.
 */
static PyObject *tracker_step(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 9) {
        PyErr_SetString(PyExc_TypeError, "tracker_step takes 9 arguments");
        return NULL;
    }
    double c[9];
    if (consts_of(args[8], c, 9) < 0) {
        return NULL;
    }
    const double T = c[0], T2 = T * T, min_var = c[7], w = c[8], w_keep = 1.0 - w;
    const int with_nis = args[3] != Py_None;
    if (with_nis != (args[4] != Py_None)) {
        PyErr_SetString(PyExc_TypeError, "nis and nis_out: both arrays or both None");
        return NULL;
    }
    buf_t b[8];
    memset(b, 0, sizeof b);
    if (get(args[0], &b[0], "X", 1, 3, 2, 1) < 0 || get(args[1], &b[1], "P", 1, 2, -1, 0) < 0 ||
        get(args[2], &b[2], "P_out", 1, 2, -1, 1) < 0 ||
        get(args[5], &b[5], "own_accel", 1, 2, 2, 0) < 0 ||
        get(args[6], &b[6], "z", 1, 2, 2, 0) < 0 ||
        get(args[7], &b[7], "meas_var", 1, 1, -1, 0) < 0 ||
        (with_nis && (get(args[3], &b[3], "nis", 1, 1, -1, 0) < 0 ||
                      get(args[4], &b[4], "nis_out", 1, 1, -1, 1) < 0))) {
        release(b, 8);
        return NULL;
    }
    const Py_ssize_t m = b[0].view.shape[1];
    int ok = b[0].view.shape[0] == 3 && b[1].view.shape[0] == 6 && b[1].view.shape[1] == m &&
             b[2].view.shape[0] == 6 && b[2].view.shape[1] == m && b[5].view.shape[0] == m &&
             b[6].view.shape[0] == m && b[7].view.shape[0] == m;
    if (with_nis) {
        ok = ok && b[3].view.shape[0] == m && b[4].view.shape[0] == m;
    }
    if (!ok) {
        release(b, 8);
        PyErr_SetString(PyExc_ValueError, "tracker_step: inconsistent shapes");
        return NULL;
    }
    for (Py_ssize_t i = 0; i < m; i++) {
        /* _predict_state: dv' = dv + T (a_j - u_i), dp' = dp + T dv' */
        for (int k = 0; k < 2; k++) {
            AT3(b[0], 1, i, k) += T * (AT3(b[0], 2, i, k) - AT2(b[5], i, k));
            AT3(b[0], 0, i, k) += T * AT3(b[0], 1, i, k);
        }
        /* _predict_covariance */
        const double p0 = AT2(b[1], 0, i), p1 = AT2(b[1], 1, i), p2 = AT2(b[1], 2, i);
        const double p3 = AT2(b[1], 3, i), p4 = AT2(b[1], 4, i), p5 = AT2(b[1], 5, i);
        double a0 = p0 + p1 * T, a1 = p1 + p3 * T, a2 = p2 + p4 * T;
        a0 += p2 * T2;
        a1 += p4 * T2;
        a2 += p5 * T2;
        const double a3 = p3 + T * p4, a4 = p4 + T * p5;
        double o0 = a0 + T * a1;
        const double o1 = a1 + T * a2;
        o0 += T2 * a2;
        double P0 = o0 + c[1], P1 = o1 + c[2], P2 = a2 + c[3];
        double P3 = (a3 + T * a4) + c[4], P4 = a4 + c[5], P5 = p5 + c[6];
        /* correction, H = [1, 0, 0] */
        const double mv = AT1(b[7], i);
        const double R = (isnan(mv) || mv > min_var) ? mv : min_var;
        const double S = P0 + R, inv = 1.0 / S;
        const double K0 = P0 * inv, K1 = P1 * inv, K2 = P2 * inv;
        const double ix = AT2(b[6], i, 0) - AT3(b[0], 0, i, 0);
        const double iy = AT2(b[6], i, 1) - AT3(b[0], 0, i, 1);
        if (with_nis) {
            AT1(b[4], i) = w_keep * AT1(b[3], i) + w * ((ix * ix + iy * iy) / S);
        }
        AT3(b[0], 0, i, 0) += K0 * ix;
        AT3(b[0], 0, i, 1) += K0 * iy;
        AT3(b[0], 1, i, 0) += K1 * ix;
        AT3(b[0], 1, i, 1) += K1 * iy;
        AT3(b[0], 2, i, 0) += K2 * ix;
        AT3(b[0], 2, i, 1) += K2 * iy;
        P3 -= K1 * P1;
        P4 -= K1 * P2;
        P5 -= K2 * P2;
        P0 -= K0 * P0;
        P1 -= K0 * P1;
        P2 -= K0 * P2;
        AT2(b[2], 0, i) = P0;
        AT2(b[2], 1, i) = P1;
        AT2(b[2], 2, i) = P2;
        AT2(b[2], 3, i) = P3;
        AT2(b[2], 4, i) = P4;
        AT2(b[2], 5, i) = P5;
    }
    release(b, 8);
    Py_RETURN_NONE;
}

/* window_push(buf, has, sum, sumsq, count, slot, present, r) -> None
 *
 * fdi.core.residuals.WindowBank.push for m windows in place: take the sample in slot
 * off the sums, store r (or a hole's +0.0 where not present), add it, and zero the sums
 * of an empty window. buf (m, W, 2), has (m, W) bool, sum (m, 2), sumsq (m,),
 * count (m,) int64, present (m,) bool, r (m, 2).
 */
static PyObject *window_push(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 8) {
        PyErr_SetString(PyExc_TypeError, "window_push takes 8 arguments");
        return NULL;
    }
    const Py_ssize_t slot = PyLong_AsSsize_t(args[5]);
    if (slot == -1 && PyErr_Occurred()) {
        return NULL;
    }
    buf_t b[7];
    memset(b, 0, sizeof b);
    if (get(args[0], &b[0], "buf", 1, 3, 2, 1) < 0 || get(args[1], &b[1], "has", 2, 2, -1, 1) < 0 ||
        get(args[2], &b[2], "sum", 1, 2, 2, 1) < 0 || get(args[3], &b[3], "sumsq", 1, 1, -1, 1) < 0 ||
        get(args[4], &b[4], "count", 0, 1, -1, 1) < 0 ||
        get(args[6], &b[5], "present", 2, 1, -1, 0) < 0 ||
        get(args[7], &b[6], "r", 1, 2, 2, 0) < 0) {
        release(b, 7);
        return NULL;
    }
    const Py_ssize_t m = b[0].view.shape[0], W = b[0].view.shape[1];
    if (b[1].view.shape[0] != m || b[1].view.shape[1] != W || b[2].view.shape[0] != m ||
        b[3].view.shape[0] != m || b[4].view.shape[0] != m || b[5].view.shape[0] != m ||
        b[6].view.shape[0] != m || slot < 0 || slot >= W) {
        release(b, 7);
        PyErr_SetString(PyExc_ValueError, "window_push: inconsistent shapes or slot");
        return NULL;
    }
    for (Py_ssize_t i = 0; i < m; i++) {
        const double ox = AT3(b[0], i, slot, 0), oy = AT3(b[0], i, slot, 1);
        AT2(b[2], i, 0) -= ox;
        AT2(b[2], i, 1) -= oy;
        AT1(b[3], i) -= ox * ox + oy * oy;
        AT1I(b[4], i) -= AT2B(b[1], i, slot) ? 1 : 0;
        const int here = AT1B(b[5], i) != 0;
        const double rx = here ? AT2(b[6], i, 0) : 0.0, ry = here ? AT2(b[6], i, 1) : 0.0;
        AT3(b[0], i, slot, 0) = rx;
        AT3(b[0], i, slot, 1) = ry;
        AT2B(b[1], i, slot) = (char)here;
        AT2(b[2], i, 0) += rx;
        AT2(b[2], i, 1) += ry;
        AT1(b[3], i) += rx * rx + ry * ry;
        AT1I(b[4], i) += here;
        if (AT1I(b[4], i) == 0) {
            AT2(b[2], i, 0) = 0.0;
            AT2(b[2], i, 1) = 0.0;
            AT1(b[3], i) = 0.0;
        }
    }
    release(b, 7);
    Py_RETURN_NONE;
}

/* window_evaluate(count, sum, sumsq, rows, known, codes, out, window, min_count) -> None
 *
 * fdi.core.residuals.WindowBank.evaluate_known: per link l with known[l], the
 * evaluations codes (0 mean, 1 energy, 2 energy_tau) of window rows[l] into out[e, l]
 * where valid, -1 elsewhere.
 */
static PyObject *window_evaluate(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 9) {
        PyErr_SetString(PyExc_TypeError, "window_evaluate takes 9 arguments");
        return NULL;
    }
    const double window = PyFloat_AsDouble(args[7]);
    const long long min_count = PyLong_AsLongLong(args[8]);
    if (PyErr_Occurred()) {
        return NULL;
    }
    buf_t b[7];
    memset(b, 0, sizeof b);
    if (get(args[0], &b[0], "count", 0, 1, -1, 0) < 0 || get(args[1], &b[1], "sum", 1, 2, 2, 0) < 0 ||
        get(args[2], &b[2], "sumsq", 1, 1, -1, 0) < 0 || get(args[3], &b[3], "rows", 0, 1, -1, 0) < 0 ||
        get(args[4], &b[4], "known", 2, 1, -1, 0) < 0 || get(args[5], &b[5], "codes", 0, 1, -1, 0) < 0 ||
        get(args[6], &b[6], "out", 1, 2, -1, 1) < 0) {
        release(b, 7);
        return NULL;
    }
    const Py_ssize_t n = b[0].view.shape[0], L = b[3].view.shape[0], E = b[5].view.shape[0];
    int ok = b[1].view.shape[0] == n && b[2].view.shape[0] == n && b[4].view.shape[0] == L &&
             b[6].view.shape[0] == E && b[6].view.shape[1] == L;
    for (Py_ssize_t e = 0; ok && e < E; e++) {
        ok = AT1I(b[5], e) >= 0 && AT1I(b[5], e) <= 2;
    }
    for (Py_ssize_t l = 0; ok && l < L; l++) {
        ok = !AT1B(b[4], l) || (AT1I(b[3], l) >= 0 && AT1I(b[3], l) < n);
    }
    if (!ok) {
        release(b, 7);
        PyErr_SetString(PyExc_ValueError, "window_evaluate: inconsistent shapes, codes or rows");
        return NULL;
    }
    for (Py_ssize_t l = 0; l < L; l++) {
        const int known = AT1B(b[4], l) != 0;
        const Py_ssize_t row = known ? (Py_ssize_t)AT1I(b[3], l) : 0;
        const long long count = known ? AT1I(b[0], row) : 0;
        const double c = (double)(count > 1 ? count : 1);
        const double sq = known ? AT1(b[2], row) : 0.0;
        const double energy = (sq >= 0.0 || isnan(sq)) ? sq : 0.0;
        for (Py_ssize_t e = 0; e < E; e++) {
            const long long code = AT1I(b[5], e);
            double j = -1.0;
            if (known && code == 2) {
                if (count > 0) {
                    j = sqrt(energy / window);
                }
            } else if (known && count >= min_count) {
                j = code == 0 ? hypot(AT2(b[1], row, 0), AT2(b[1], row, 1)) / c
                              : sqrt(energy / c);
            }
            AT2(b[6], e, l) = j;
        }
    }
    release(b, 7);
    Py_RETURN_NONE;
}

/* residual_step(last_tick, last_v, u, u_tick, applied, v, u_model, present, r, consts)
 *
 * fdi.core.residuals.ConsecutiveResidual.update for the links of its last call, in
 * place: per link, the residual of tick - 1 into r (m, 2) and present (m,) where the link
 * had its state of tick - 1 and holds the model input of the applied tick (a NaN input
 * is a hole), then the new state. last_tick (m,) int64, last_v (m, 2), u (m, D, 2),
 * u_tick (m, D) int64, applied (m,) int64 or None (tick - 1), consts (tick, dt).
 */
static PyObject *residual_step(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 10) {
        PyErr_SetString(PyExc_TypeError, "residual_step takes 10 arguments");
        return NULL;
    }
    PyObject *consts = args[9];
    if (!PyTuple_Check(consts) || PyTuple_GET_SIZE(consts) != 2) {
        PyErr_SetString(PyExc_TypeError, "consts: need (tick, dt)");
        return NULL;
    }
    const long long tick = PyLong_AsLongLong(PyTuple_GET_ITEM(consts, 0));
    const double dt = PyFloat_AsDouble(PyTuple_GET_ITEM(consts, 1));
    if (PyErr_Occurred()) {
        return NULL;
    }
    const int with_applied = args[4] != Py_None;
    buf_t b[9];
    memset(b, 0, sizeof b);
    if (get(args[0], &b[0], "last_tick", 0, 1, -1, 1) < 0 ||
        get(args[1], &b[1], "last_v", 1, 2, 2, 1) < 0 || get(args[2], &b[2], "u", 1, 3, 2, 1) < 0 ||
        get(args[3], &b[3], "u_tick", 0, 2, -1, 1) < 0 ||
        (with_applied && get(args[4], &b[4], "applied", 0, 1, -1, 0) < 0) ||
        get(args[5], &b[5], "v", 1, 2, 2, 0) < 0 || get(args[6], &b[6], "u_model", 1, 2, 2, 0) < 0 ||
        get(args[7], &b[7], "present", 2, 1, -1, 1) < 0 || get(args[8], &b[8], "r", 1, 2, 2, 1) < 0) {
        release(b, 9);
        return NULL;
    }
    const Py_ssize_t m = b[0].view.shape[0], D = b[2].view.shape[1];
    int ok = D >= 1 && b[1].view.shape[0] == m && b[2].view.shape[0] == m &&
             b[3].view.shape[0] == m && b[3].view.shape[1] == D && b[5].view.shape[0] == m &&
             b[6].view.shape[0] == m && b[7].view.shape[0] == m && b[8].view.shape[0] == m;
    if (with_applied) {
        ok = ok && b[4].view.shape[0] == m;
    }
    if (!ok) {
        release(b, 9);
        PyErr_SetString(PyExc_ValueError, "residual_step: inconsistent shapes");
        return NULL;
    }
    const Py_ssize_t now = (Py_ssize_t)(((tick % D) + D) % D);
    for (Py_ssize_t i = 0; i < m; i++) {
        const long long a = with_applied ? AT1I(b[4], i) : tick - 1;
        const Py_ssize_t slot = (Py_ssize_t)(((a % D) + D) % D);
        const int held = AT1I(b[0], i) == tick - 1 && a >= 0 && AT2I(b[3], i, slot) == a;
        double rx = 0.0, ry = 0.0;
        if (held) {
            rx = AT3(b[2], i, slot, 0) - (AT2(b[5], i, 0) - AT2(b[1], i, 0)) / dt;
            ry = AT3(b[2], i, slot, 1) - (AT2(b[5], i, 1) - AT2(b[1], i, 1)) / dt;
        }
        const int finite = isfinite(rx) && isfinite(ry);
        AT1B(b[7], i) = (char)(held && finite);
        AT2(b[8], i, 0) = finite ? rx : 0.0;
        AT2(b[8], i, 1) = finite ? ry : 0.0;
        AT3(b[2], i, now, 0) = AT2(b[6], i, 0);
        AT3(b[2], i, now, 1) = AT2(b[6], i, 1);
        AT2I(b[3], i, now) = tick;
        AT1I(b[0], i) = tick;
        AT2(b[1], i, 0) = AT2(b[5], i, 0);
        AT2(b[1], i, 1) = AT2(b[5], i, 1);
    }
    release(b, 9);
    Py_RETURN_NONE;
}

/* The first position of the sorted int64 buffer keys whose key is not below key. */
static Py_ssize_t search_left(const buf_t *keys, int64_t key) {
    Py_ssize_t lo = 0, hi = keys->view.shape[0];
    while (lo < hi) {
        const Py_ssize_t mid = lo + (hi - lo) / 2;
        if (AT1I(*keys, mid) < key) {
            lo = mid + 1;
        } else {
            hi = mid;
        }
    }
    return lo;
}

/* The position of key in the sorted int64 buffer keys, or -1. */
static Py_ssize_t find_sorted(const buf_t *keys, int64_t key) {
    const Py_ssize_t lo = search_left(keys, key);
    return (lo < keys->view.shape[0] && AT1I(*keys, lo) == key) ? lo : -1;
}

/* sensor_table(order, s_observer, s_id, owners, ids, trk_p, trk_v, trk_flag, trk_age,
 *              trk_acc, trk_nis, own_p, own_v, own_busy, passed_on, t_owner, t_nbr, t_p,
 *              t_v, t_flag, o_p, o_v, hole, consts) -> int
 *
 * The neighbour tables of fdi.agent.agent.AgentGroup._sensor_model: the augmented rows
 * are the m tracks then the q robots themselves (row a >= m is robot a - m); order sorts
 * them by (observer, id) into positions, s_observer and s_id per position. For each owner
 * position o (ascending), every other position of its observer's block within r of it
 * (within the table radius where the member is flagged or avoided on reports) is a table
 * row, in position order. Writes the rows into t_* (capacity rows), the owners' states
 * into o_p, o_v and whether each owner's tick is a hole into hole; returns the rows.
 * consts: (r^2, r_t^2, min_track_age, manoeuvre^2, lag_nis, id_limit).
 */
static PyObject *sensor_table(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 24) {
        PyErr_SetString(PyExc_TypeError, "sensor_table takes 24 arguments");
        return NULL;
    }
    double c[6];
    if (consts_of(args[23], c, 6) < 0) {
        return NULL;
    }
    const double r2 = c[0], rt2 = c[1], min_age = c[2], man2 = c[3], lag = c[4];
    const int64_t lim = (int64_t)c[5];
    static const struct {
        const char *name;
        int kind, ndim, last, writable;
    } spec[23] = {
        {"order", 0, 1, -1, 0},    {"s_observer", 0, 1, -1, 0}, {"s_id", 0, 1, -1, 0},
        {"owners", 0, 1, -1, 0},   {"ids", 0, 1, -1, 0},        {"trk_p", 1, 2, 2, 0},
        {"trk_v", 1, 2, 2, 0},     {"trk_flag", 2, 1, -1, 0},   {"trk_age", 0, 1, -1, 0},
        {"trk_acc", 1, 2, 2, 0},   {"trk_nis", 1, 1, -1, 0},    {"own_p", 1, 2, 2, 0},
        {"own_v", 1, 2, 2, 0},     {"own_busy", 2, 1, -1, 0},   {"passed_on", 0, 1, -1, 0},
        {"t_owner", 0, 1, -1, 1},  {"t_nbr", 0, 1, -1, 1},      {"t_p", 1, 2, 2, 1},
        {"t_v", 1, 2, 2, 1},       {"t_flag", 2, 1, -1, 1},     {"o_p", 1, 2, 2, 1},
        {"o_v", 1, 2, 2, 1},       {"hole", 2, 1, -1, 1},
    };
    buf_t b[23];
    memset(b, 0, sizeof b);
    for (int i = 0; i < 23; i++) {
        if (get(args[i], &b[i], spec[i].name, spec[i].kind, spec[i].ndim, spec[i].last,
                spec[i].writable) < 0) {
            release(b, 23);
            return NULL;
        }
    }
    const Py_ssize_t m = b[5].view.shape[0], q = b[11].view.shape[0];
    const Py_ssize_t n_aug = m + q, n_own = b[3].view.shape[0], cap = b[15].view.shape[0];
    int ok = b[0].view.shape[0] == n_aug && b[1].view.shape[0] == n_aug &&
             b[2].view.shape[0] == n_aug && b[4].view.shape[0] == q;
    for (int i = 6; i <= 10; i++) {
        ok = ok && b[i].view.shape[0] == m;
    }
    ok = ok && b[12].view.shape[0] == q && b[13].view.shape[0] == q;
    for (int i = 16; i <= 19; i++) {
        ok = ok && b[i].view.shape[0] == cap;
    }
    ok = ok && b[20].view.shape[0] == n_own && b[21].view.shape[0] == n_own &&
         b[22].view.shape[0] == n_own;
    for (Py_ssize_t i = 0; ok && i < n_aug; i++) {
        const int64_t a = AT1I(b[0], i), ob = AT1I(b[1], i);
        ok = a >= 0 && a < n_aug && ob >= 0 && ob < q && (i == 0 || AT1I(b[1], i - 1) <= ob);
    }
    for (Py_ssize_t i = 0; ok && i < n_own; i++) {
        ok = AT1I(b[3], i) >= 0 && AT1I(b[3], i) < n_aug;
    }
    if (!ok) {
        release(b, 23);
        PyErr_SetString(PyExc_ValueError, "sensor_table: inconsistent shapes or indices");
        return NULL;
    }
#define AUG_P(a, k) ((a) < m ? AT2(b[5], (a), (k)) : AT2(b[11], (a) - m, (k)))
#define AUG_V(a, k) ((a) < m ? AT2(b[6], (a), (k)) : AT2(b[12], (a) - m, (k)))
    Py_ssize_t n = 0;
    for (Py_ssize_t w = 0; w < n_own; w++) {
        const Py_ssize_t o = (Py_ssize_t)AT1I(b[3], w), oc = (Py_ssize_t)AT1I(b[0], o);
        const int64_t ob = AT1I(b[1], o);
        const int64_t key_head = (AT1I(b[4], ob) * lim + AT1I(b[2], o)) * lim;
        const double px = AUG_P(oc, 0), py = AUG_P(oc, 1);
        AT2(b[20], w, 0) = px;
        AT2(b[20], w, 1) = py;
        AT2(b[21], w, 0) = AUG_V(oc, 0);
        AT2(b[21], w, 1) = AUG_V(oc, 1);
        Py_ssize_t lo = o, hi = o + 1;
        while (lo > 0 && AT1I(b[1], lo - 1) == ob) {
            lo--;
        }
        while (hi < n_aug && AT1I(b[1], hi) == ob) {
            hi++;
        }
        int near_flagged = 0, young = 0, busy = 0;
        for (Py_ssize_t mp = lo; mp < hi; mp++) {
            if (mp == o) {
                continue;
            }
            const Py_ssize_t mc = (Py_ssize_t)AT1I(b[0], mp);
            const double dx = AUG_P(mc, 0) - px, dy = AUG_P(mc, 1) - py;
            const double d2 = dx * dx + dy * dy;
            const int flag = mc < m ? AT1B(b[7], mc) != 0 : 0;
            const int f = flag || (b[14].view.shape[0] > 0 && find_sorted(&b[14], key_head + AT1I(b[2], mp)) >= 0);
            if (!((!f && d2 < r2) || (f && d2 < rt2))) {
                continue;
            }
            if (n >= cap) {
                release(b, 23);
                PyErr_SetString(PyExc_ValueError, "sensor_table: capacity too small");
                return NULL;
            }
            AT1I(b[15], n) = w;
            AT1I(b[16], n) = AT1I(b[2], mp);
            AT2(b[17], n, 0) = AUG_P(mc, 0);
            AT2(b[17], n, 1) = AUG_P(mc, 1);
            AT2(b[18], n, 0) = AUG_V(mc, 0);
            AT2(b[18], n, 1) = AUG_V(mc, 1);
            AT1B(b[19], n) = (char)flag;
            n++;
            near_flagged |= f;
            if (mc < m) {
                const double ax = AT2(b[9], mc, 0), ay = AT2(b[9], mc, 1);
                young |= (double)AT1I(b[8], mc) < min_age;
                busy |= (ax * ax + ay * ay) > man2 || AT1(b[10], mc) > lag;
            } else {
                busy |= 0.0 > man2 || AT1B(b[13], mc - m) != 0 || 0.0 > lag;
            }
        }
        AT1B(b[22], w) = (char)(near_flagged || young || busy);
    }
#undef AUG_P
#undef AUG_V
    release(b, 23);
    return PyLong_FromSsize_t(n);
}

/* link_alarms(jp, js, is_packet, armed, th, adaptive_last, alarm) -> None
 *
 * Eq. (11) per link over the tests of fdi.agent.agent.AgentGroup._judge: test e reads
 * the evaluations jp[e], js[e] (E, L) of the packet and sensor windows in the link's mode
 * against th[e] = (packet, sensor) thresholds; sensor thresholds count only where armed.
 * With adaptive_last, the last test takes a link as in packet mode also where its packet
 * evaluation exceeds the packet threshold. A link alarms where any test's evaluation is
 * valid (>= 0) and above its threshold; alarm (L,) bool.
 */
static PyObject *link_alarms(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "link_alarms takes 7 arguments");
        return NULL;
    }
    const int adaptive_last = PyObject_IsTrue(args[5]);
    if (adaptive_last < 0) {
        return NULL;
    }
    buf_t b[6];
    memset(b, 0, sizeof b);
    if (get(args[0], &b[0], "jp", 1, 2, -1, 0) < 0 || get(args[1], &b[1], "js", 1, 2, -1, 0) < 0 ||
        get(args[2], &b[2], "is_packet", 2, 1, -1, 0) < 0 ||
        get(args[3], &b[3], "armed", 2, 1, -1, 0) < 0 || get(args[4], &b[4], "th", 1, 2, 2, 0) < 0 ||
        get(args[6], &b[5], "alarm", 2, 1, -1, 1) < 0) {
        release(b, 6);
        return NULL;
    }
    const Py_ssize_t E = b[0].view.shape[0], L = b[0].view.shape[1];
    if (b[1].view.shape[0] != E || b[1].view.shape[1] != L || b[2].view.shape[0] != L ||
        b[3].view.shape[0] != L || b[4].view.shape[0] != E || b[5].view.shape[0] != L) {
        release(b, 6);
        PyErr_SetString(PyExc_ValueError, "link_alarms: inconsistent shapes");
        return NULL;
    }
    for (Py_ssize_t l = 0; l < L; l++) {
        const int packet = AT1B(b[2], l) != 0, armed = AT1B(b[3], l) != 0;
        int alarm = 0;
        for (Py_ssize_t e = 0; e < E; e++) {
            const double th_p = AT2(b[4], e, 0), th_s = AT2(b[4], e, 1);
            const double jp = AT2(b[0], e, l);
            const int by_packet = packet || (adaptive_last && e == E - 1 && jp > th_p);
            const double j = by_packet ? jp : AT2(b[1], e, l);
            const double th = by_packet ? th_p : (armed ? th_s : INFINITY);
            alarm |= j >= 0 && j > th;
        }
        AT1B(b[5], l) = (char)alarm;
    }
    release(b, 6);
    Py_RETURN_NONE;
}

/* usable(ids, dst, pkt, src, p, v, ptick, t_owner, t_p, t_v, tick, receiver, pkt_out,
 *        counts) -> (n, increasing)
 *
 * fdi.agent.agent.AgentGroup._usable up to its de-duplication: the deliveries (dst, pkt)
 * to one of the group's robots ids (sorted), from another robot, with finite p, v and
 * table rows, stamped before tick, as (receiver local index, packet index) into the
 * first n places of receiver and pkt_out; counts (4,) += the rejected deliveries:
 * not_for_me, own_packet, nonfinite, future_tick. increasing: whether the kept
 * deliveries' link keys (robot id << 32 | sender) are strictly increasing.
 */
static PyObject *usable(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 14) {
        PyErr_SetString(PyExc_TypeError, "usable takes 14 arguments");
        return NULL;
    }
    const long long tick = PyLong_AsLongLong(args[10]);
    if (tick == -1 && PyErr_Occurred()) {
        return NULL;
    }
    static const struct {
        const char *name;
        int kind, ndim, last, writable;
    } spec[13] = {
        {"ids", 0, 1, -1, 0},     {"dst", 0, 1, -1, 0},      {"pkt", 0, 1, -1, 0},
        {"src", 0, 1, -1, 0},     {"p", 1, 2, 2, 0},         {"v", 1, 2, 2, 0},
        {"ptick", 0, 1, -1, 0},   {"t_owner", 0, 1, -1, 0},  {"t_p", 1, 2, 2, 0},
        {"t_v", 1, 2, 2, 0},      {"receiver", 0, 1, -1, 1}, {"pkt_out", 0, 1, -1, 1},
        {"counts", 0, 1, 4, 1},
    };
    buf_t b[13];
    memset(b, 0, sizeof b);
    for (int i = 0; i < 13; i++) {
        if (get(args[i < 10 ? i : i + 1], &b[i], spec[i].name, spec[i].kind, spec[i].ndim,
                spec[i].last, spec[i].writable) < 0) {
            release(b, 13);
            return NULL;
        }
    }
    const Py_ssize_t q = b[0].view.shape[0], d = b[1].view.shape[0], P = b[3].view.shape[0];
    const Py_ssize_t R = b[7].view.shape[0];
    int ok = q > 0 && b[2].view.shape[0] == d && b[4].view.shape[0] == P &&
             b[5].view.shape[0] == P && b[6].view.shape[0] == P && b[8].view.shape[0] == R &&
             b[9].view.shape[0] == R && b[10].view.shape[0] == d && b[11].view.shape[0] == d;
    for (Py_ssize_t e = 0; ok && e < d; e++) {
        ok = AT1I(b[2], e) >= 0 && AT1I(b[2], e) < P;
    }
    for (Py_ssize_t i = 0; ok && i < R; i++) {
        ok = AT1I(b[7], i) >= 0;
    }
    if (!ok) {
        release(b, 13);
        PyErr_SetString(PyExc_ValueError, "usable: inconsistent shapes or indices");
        return NULL;
    }
    char *bad = PyMem_Calloc(P > 0 ? (size_t)P : 1, 1);
    if (bad == NULL) {
        release(b, 13);
        return PyErr_NoMemory();
    }
    for (Py_ssize_t i = 0; i < R; i++) {
        const int64_t o = AT1I(b[7], i);
        const int fin = isfinite(AT2(b[8], i, 0)) && isfinite(AT2(b[8], i, 1)) &&
                        isfinite(AT2(b[9], i, 0)) && isfinite(AT2(b[9], i, 1));
        if (!fin && o < P) {
            bad[o] = 1;
        }
    }
    Py_ssize_t n = 0;
    int increasing = 1;
    int64_t last_key = 0;
    for (Py_ssize_t e = 0; e < d; e++) {
        const int64_t dst = AT1I(b[1], e), k = AT1I(b[2], e);
        const Py_ssize_t lo = search_left(&b[0], dst);
        const Py_ssize_t rcv = lo < q - 1 ? lo : q - 1;
        if (AT1I(b[0], rcv) != dst) {
            AT1I(b[12], 0) += 1;
            continue;
        }
        const int64_t src = AT1I(b[3], k);
        if (src == dst) {
            AT1I(b[12], 1) += 1;
            continue;
        }
        const int fin = isfinite(AT2(b[4], k, 0)) && isfinite(AT2(b[4], k, 1)) &&
                        isfinite(AT2(b[5], k, 0)) && isfinite(AT2(b[5], k, 1)) && !bad[k];
        if (!fin) {
            AT1I(b[12], 2) += 1;
            continue;
        }
        if (AT1I(b[6], k) >= tick) {
            AT1I(b[12], 3) += 1;
            continue;
        }
        const int64_t key = dst * ((int64_t)1 << 32) + src;
        if (n > 0 && key <= last_key) {
            increasing = 0;
        }
        last_key = key;
        AT1I(b[10], n) = rcv;
        AT1I(b[11], n) = k;
        n++;
    }
    PyMem_Free(bad);
    release(b, 13);
    return Py_BuildValue("(nO)", n, increasing ? Py_True : Py_False);
}

/* seq_take(keys, base, top, got, n_got, ks, ss) -> bool
 *
 * fdi.core.seqcount.SeqCounter._take for packets of distinct, already known links whose
 * seqs fit in got's rows, in place; False, with nothing changed, where some link is new
 * or a row would have to grow (then the numpy path runs).
 */
static PyObject *seq_take(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "seq_take takes 7 arguments");
        return NULL;
    }
    static const struct {
        const char *name;
        int ndim, writable;
    } spec[7] = {{"keys", 1, 0}, {"base", 1, 0}, {"top", 1, 1}, {"got", 2, 1},
                 {"n_got", 1, 1}, {"ks", 1, 0},  {"ss", 1, 0}};
    buf_t b[7];
    memset(b, 0, sizeof b);
    for (int i = 0; i < 7; i++) {
        if (get(args[i], &b[i], spec[i].name, 0, spec[i].ndim, -1, spec[i].writable) < 0) {
            release(b, 7);
            return NULL;
        }
    }
    const Py_ssize_t K = b[0].view.shape[0], C = b[3].view.shape[1], m = b[5].view.shape[0];
    if (b[1].view.shape[0] != K || b[2].view.shape[0] != K || b[3].view.shape[0] != K ||
        b[4].view.shape[0] != K || b[6].view.shape[0] != m) {
        release(b, 7);
        PyErr_SetString(PyExc_ValueError, "seq_take: inconsistent shapes");
        return NULL;
    }
    for (int pass = 0; pass < 2; pass++) {
        for (Py_ssize_t i = 0; i < m; i++) {
            const Py_ssize_t at = find_sorted(&b[0], AT1I(b[5], i));
            if (at < 0) {
                release(b, 7);
                Py_RETURN_FALSE;
            }
            const int64_t q = AT1I(b[6], i);
            if (!(q > AT1I(b[1], at))) {
                continue;
            }
            const int64_t n_got = AT1I(b[4], at);
            int seen = 0;
            if (q <= AT1I(b[2], at)) {
                for (Py_ssize_t c = 0; c < n_got && c < C; c++) {
                    seen |= AT2I(b[3], at, c) == q;
                }
            }
            if (pass == 0) {
                if (!seen && n_got >= C) {
                    release(b, 7);
                    Py_RETURN_FALSE;
                }
                continue;
            }
            if (!seen) {
                AT2I(b[3], at, n_got) = q;
                AT1I(b[4], at) = n_got + 1;
            }
            if (q > AT1I(b[2], at)) {
                AT1I(b[2], at) = q;
            }
        }
    }
    release(b, 7);
    Py_RETURN_TRUE;
}

/* A 1-D int64 buffer (or 0 without an error where obj is not one). */
static int keys_of(PyObject *obj, buf_t *b, int writable) {
    if (!PyObject_CheckBuffer(obj) ||
        PyObject_GetBuffer(obj, &b->view, writable ? PyBUF_RECORDS : PyBUF_RECORDS_RO) < 0) {
        PyErr_Clear();
        return 0;
    }
    b->held = 1;
    if (!is_kind(&b->view, 0) || b->view.ndim != 1) {
        release(b, 1);
        return 0;
    }
    return 1;
}

/* key_search(sorted_keys, keys, index_out, known_out) -> bool
 *
 * fdi.core.keyed.align / contains on int64 keys: per key, whether it is in sorted_keys
 * (known_out, bool) and, unless index_out is None, its position there (0 where not
 * known; intp). False, with nothing written, where the arrays are not 1-D int64 keys
 * (then the numpy path runs). */
static PyObject *key_search(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "key_search takes 4 arguments");
        return NULL;
    }
    buf_t b[4];
    memset(b, 0, sizeof b);
    const int with_index = args[2] != Py_None;
    if (!keys_of(args[0], &b[0], 0) || !keys_of(args[1], &b[1], 0)) {
        release(b, 4);
        Py_RETURN_FALSE;
    }
    if ((with_index && get(args[2], &b[2], "index_out", 0, 1, -1, 1) < 0) ||
        get(args[3], &b[3], "known_out", 2, 1, -1, 1) < 0) {
        release(b, 4);
        return NULL;
    }
    const Py_ssize_t m = b[1].view.shape[0], n_old = b[0].view.shape[0];
    if (b[3].view.shape[0] != m || (with_index && b[2].view.shape[0] != m)) {
        release(b, 4);
        PyErr_SetString(PyExc_ValueError, "key_search: outputs of the wrong length");
        return NULL;
    }
    for (Py_ssize_t i = 0; i < m; i++) {
        const Py_ssize_t at = n_old ? find_sorted(&b[0], AT1I(b[1], i)) : -1;
        AT1B(b[3], i) = (char)(at >= 0);
        if (with_index) {
            AT1I(b[2], i) = at >= 0 ? at : 0;
        }
    }
    release(b, 4);
    Py_RETURN_TRUE;
}

/* key_order(a, b) -> int or None
 *
 * For 1-D int64 keys: bit 0 whether a is strictly increasing, bit 1 whether b is, bit 2
 * whether a and b are equal (same length, same keys). None where they are not 1-D int64
 * keys (b may be None: then only bit 0). */
static PyObject *key_order(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "key_order takes 2 arguments");
        return NULL;
    }
    buf_t b[2];
    memset(b, 0, sizeof b);
    const int with_b = args[1] != Py_None;
    if (!keys_of(args[0], &b[0], 0) || (with_b && !keys_of(args[1], &b[1], 0))) {
        release(b, 2);
        Py_RETURN_NONE;
    }
    long bits = 0;
    for (int w = 0; w < 1 + with_b; w++) {
        const Py_ssize_t n = b[w].view.shape[0];
        int inc = 1;
        for (Py_ssize_t i = 1; inc && i < n; i++) {
            inc = AT1I(b[w], i) > AT1I(b[w], i - 1);
        }
        bits |= (long)inc << w;
    }
    if (with_b && b[0].view.shape[0] == b[1].view.shape[0]) {
        int same = 1;
        for (Py_ssize_t i = 0; same && i < b[0].view.shape[0]; i++) {
            same = AT1I(b[0], i) == AT1I(b[1], i);
        }
        bits |= (long)same << 2;
    }
    release(b, 2);
    return PyLong_FromLong(bits);
}

/* key_pairs(observer, other, out) -> bool
 *
 * fdi.core.keyed.pair_keys of two 1-D int64 arrays of one length into out: observer *
 * 2^32 + other, wrapping as int64 does. False, with nothing written, where they are not
 * such arrays. */
static PyObject *key_pairs(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "key_pairs takes 3 arguments");
        return NULL;
    }
    buf_t b[3];
    memset(b, 0, sizeof b);
    if (!keys_of(args[0], &b[0], 0) || !keys_of(args[1], &b[1], 0) ||
        b[0].view.shape[0] != b[1].view.shape[0]) {
        release(b, 3);
        Py_RETURN_FALSE;
    }
    if (get(args[2], &b[2], "out", 0, 1, -1, 1) < 0) {
        release(b, 3);
        return NULL;
    }
    const Py_ssize_t n = b[0].view.shape[0];
    if (b[2].view.shape[0] != n) {
        release(b, 3);
        PyErr_SetString(PyExc_ValueError, "key_pairs: out of the wrong length");
        return NULL;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        const uint64_t key = (uint64_t)AT1I(b[0], i) * ((uint64_t)1 << 32) + (uint64_t)AT1I(b[1], i);
        AT1I(b[2], i) = (int64_t)key;
    }
    release(b, 3);
    Py_RETURN_TRUE;
}

/* libm_angles(code, a, b, out): out[i] = atan2(a[i], b[i]) (code 0) or asin(a[i])
 * (code 1), the C library's, over 1-D float64 arrays of any stride (b unused for asin). */
static PyObject *libm_angles(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "libm_angles takes 4 arguments");
        return NULL;
    }
    const long code = PyLong_AsLong(args[0]);
    if (code == -1 && PyErr_Occurred()) {
        return NULL;
    }
    if (code != 0 && code != 1) {
        PyErr_SetString(PyExc_ValueError, "libm_angles: code 0 (atan2) or 1 (asin)");
        return NULL;
    }
    buf_t b[3];
    memset(b, 0, sizeof b);
    if (get(args[1], &b[0], "a", 1, 1, -1, 0) < 0 || get(args[2], &b[1], "b", 1, 1, -1, 0) < 0 ||
        get(args[3], &b[2], "out", 1, 1, -1, 1) < 0) {
        release(b, 3);
        return NULL;
    }
    const Py_ssize_t n = b[0].view.shape[0];
    if (b[2].view.shape[0] != n || (code == 0 && b[1].view.shape[0] != n)) {
        release(b, 3);
        PyErr_SetString(PyExc_ValueError, "libm_angles: arrays of different lengths");
        return NULL;
    }
    if (code == 0) {
        for (Py_ssize_t i = 0; i < n; i++) {
            AT1(b[2], i) = atan2(AT1(b[0], i), AT1(b[1], i));
        }
    } else {
        for (Py_ssize_t i = 0; i < n; i++) {
            AT1(b[2], i) = asin(AT1(b[0], i));
        }
    }
    release(b, 3);
    Py_RETURN_NONE;
}

/* numpy's semantics for the few operations whose NaN handling differs from C's. */
static double np_minimum(double a, double b) { return (isnan(a) || a <= b) ? (isnan(b) && !isnan(a) ? b : a) : b; }
static double np_maximum(double a, double b) { return (isnan(a) || a >= b) ? (isnan(b) && !isnan(a) ? b : a) : b; }

/* np.mod(a, b) for float64 (npy_divmod's remainder). */
static double np_mod(double a, double b) {
    double mod = fmod(a, b);
    if (!b) {
        return mod;
    }
    if (mod) {
        if ((b < 0) != (mod < 0)) {
            mod += b;
        }
    } else {
        mod = copysign(0.0, b);
    }
    return mod;
}

/* fdi.core.isolation._wrap: angles to (-pi, pi]. */
static double wrap_angle(double angle) { return M_PI - np_mod(M_PI - angle, 2.0 * M_PI); }

/* The first index of the least of k values, a NaN counting as least (np.argmin). */
static Py_ssize_t argmin_first(const double *x, Py_ssize_t k) {
    Py_ssize_t best = 0;
    for (Py_ssize_t i = 0; i < k; i++) {
        if (isnan(x[i])) {
            return i;
        }
        if (x[i] < x[best]) {
            best = i;
        }
    }
    return best;
}

/* The most a candidate falls short of rows N . u >= C by more than tol (rel: tol is
 * 1e-9 (1 + |C|), else 0): barrier._shortfall over one owner's M rows, NaN
 * propagating as np.max does; -inf for no rows. */
static double shortfall(double cx, double cy, const double *nx, const double *ny,
                        const double *c, Py_ssize_t M, int rel) {
    double worst = -INFINITY;
    for (Py_ssize_t k = 0; k < M; k++) {
        const double lhs = cx * nx[k] + cy * ny[k];
        const double tol = rel ? 1e-9 * (1.0 + fabs(c[k])) : 0.0;
        const double s = c[k] - lhs - tol;
        if (isnan(worst)) {
            continue;
        }
        worst = isnan(s) ? s : (s > worst ? s : worst);
    }
    return worst;
}

/* barrier._nearest for one owner: the nearest candidate of least shortfall among u0,
 * its projections onto each row's line and the intersections of each pair of lines;
 * writes it into (px, py) and returns the least shortfall. work holds 3 (1 + M +
 * M (M - 1) / 2) doubles. */
static double nearest(double ux, double uy, const double *nx, const double *ny,
                      const double *c, Py_ssize_t M, double *work, double *px, double *py) {
    const Py_ssize_t K = 1 + M + M * (M - 1) / 2;
    double *cx = work, *cy = work + K, *worst = work + 2 * K;
    Py_ssize_t k = 0;
    cx[k] = ux;
    cy[k] = uy;
    worst[k++] = 0.0;
    for (Py_ssize_t i = 0; i < M; i++) {
        const double along = nx[i] * ux + ny[i] * uy;
        cx[k] = ux + (c[i] - along) * nx[i];
        cy[k] = uy + (c[i] - along) * ny[i];
        worst[k++] = 0.0;
    }
    for (Py_ssize_t i = 0; i < M; i++) {
        for (Py_ssize_t j = i + 1; j < M; j++) {
            const double det = nx[i] * ny[j] - ny[i] * nx[j];
            const int ok = fabs(det) > 1e-12;
            const double safe = ok ? det : 1.0;
            const double ix = (c[i] * ny[j] - c[j] * ny[i]) / safe;
            const double iy = (nx[i] * c[j] - nx[j] * c[i]) / safe;
            cx[k] = ok ? ix : 0.0;
            cy[k] = ok ? iy : 0.0;
            worst[k++] = ok ? 0.0 : INFINITY;
        }
    }
    double best_worst = INFINITY;
    for (k = 0; k < K; k++) {
        if (worst[k] == 0.0) {
            const double s = shortfall(cx[k], cy[k], nx, ny, c, M, 1);
            worst[k] = isnan(s) ? s : (s > 0.0 ? s : 0.0);
        }
        if (!isnan(best_worst)) {
            best_worst = isnan(worst[k]) ? worst[k] : (worst[k] < best_worst ? worst[k] : best_worst);
        }
    }
    for (k = 0; k < K; k++) {
        const double dx = cx[k] - ux, dy = cy[k] - uy;
        worst[k] = worst[k] == best_worst ? dx * dx + dy * dy : INFINITY;
    }
    const Py_ssize_t pick = argmin_first(worst, K);
    *px = cx[pick];
    *py = cy[pick];
    return best_worst;
}

/* barrier._least_violation for one owner: a command of least largest violation
 * (candidates u0, its projection onto each pair's line of equal violation, each
 * triple's vertex, in that order) into (px, py); returns that violation. */
static double least_violation(double ux, double uy, const double *nx, const double *ny,
                              const double *c, Py_ssize_t M, double *px, double *py) {
    double best = shortfall(ux, uy, nx, ny, c, M, 0);
    double bx = ux, by = uy;
    int found_nan = isnan(best);
    for (Py_ssize_t i = 0; i < M && !found_nan; i++) {
        for (Py_ssize_t j = i + 1; j < M && !found_nan; j++) {
            const double dnx = nx[i] - nx[j], dny = ny[i] - ny[j];
            const double dc = c[i] - c[j];
            const double n2 = dnx * dnx + dny * dny;
            const int ok = n2 > 1e-12;
            const double along = dnx * ux + dny * uy;
            const double step = ok ? (dc - along) / (ok ? n2 : 1.0) : 0.0;
            const double x = ok ? ux + step * dnx : 0.0, y = ok ? uy + step * dny : 0.0;
            const double s = ok ? shortfall(x, y, nx, ny, c, M, 0) : INFINITY;
            if (isnan(s) || s < best) {
                best = s;
                bx = x;
                by = y;
                found_nan = isnan(s);
            }
        }
    }
    for (Py_ssize_t a = 0; a < M && !found_nan; a++) {
        for (Py_ssize_t b = a + 1; b < M && !found_nan; b++) {
            for (Py_ssize_t d = b + 1; d < M && !found_nan; d++) {
                const double abx = nx[b] - nx[a], aby = ny[b] - ny[a];
                const double acx = nx[d] - nx[a], acy = ny[d] - ny[a];
                const double cb = c[b] - c[a], cc = c[d] - c[a];
                const double det = abx * acy - acx * aby;
                const int ok = fabs(det) > 1e-12;
                const double safe = ok ? det : 1.0;
                const double x = ok ? (cb * acy - cc * aby) / safe : 0.0;
                const double y = ok ? (abx * cc - acx * cb) / safe : 0.0;
                const double s = ok ? shortfall(x, y, nx, ny, c, M, 0) : INFINITY;
                if (isnan(s) || s < best) {
                    best = s;
                    bx = x;
                    by = y;
                    found_nan = isnan(s);
                }
            }
        }
    }
    *px = bx;
    *py = by;
    return best;
}

/* barrier.closest_in_halfplanes on commands u (q, 2) in place, rows (owner ro (r,),
 * ax, ay, b) sorted by owner; feasible (q,) out. work as nearest's for r rows, g 4 r. */
static void halfplanes(double *u, Py_ssize_t q, const Py_ssize_t *ro, const double *ax,
                       const double *ay, const double *b, Py_ssize_t r, char *feasible,
                       double *work, double *g) {
    double *nx = g, *ny = g + r, *c = g + 2 * r, *c2 = g + 3 * r;
    for (Py_ssize_t i = 0; i < q; i++) {
        feasible[i] = 1;
    }
    Py_ssize_t k = 0;
    while (k < r) {
        const Py_ssize_t o = ro[k];
        Py_ssize_t M = 0;
        int violated = 0;
        for (; k < r && ro[k] == o; k++) {
            const double norm = sqrt(ax[k] * ax[k] + ay[k] * ay[k]);
            if (!(norm > 0.0)) {
                continue;
            }
            nx[M] = ax[k] / norm;
            ny[M] = ay[k] / norm;
            c[M] = b[k] / norm;
            violated |= (nx[M] * u[2 * o] + ny[M] * u[2 * o + 1] - c[M]) < 0.0;
            M++;
        }
        if (!violated) {
            continue;
        }
        const double ux = u[2 * o], uy = u[2 * o + 1];
        double px, py;
        const double worst = nearest(ux, uy, nx, ny, c, M, work, &px, &py);
        if (worst > 0.0) {
            double bx, by, rx, ry;
            const double t_star = least_violation(ux, uy, nx, ny, c, M, &bx, &by);
            for (Py_ssize_t i = 0; i < M; i++) {
                c2[i] = c[i] - t_star;
            }
            const double short_ = nearest(ux, uy, nx, ny, c2, M, work, &rx, &ry);
            px = short_ <= 0.0 ? rx : bx;
            py = short_ <= 0.0 ? ry : by;
            feasible[o] = 0;
        }
        u[2 * o] = px;
        u[2 * o + 1] = py;
    }
}

/* barrier.barrier_rows for one pair. */
static void barrier_row(double dpx, double dpy, double dvx, double dvy, double clearance,
                        double decay, double dt, double *ax, double *ay, double *b) {
    const double zx = dpx + dt * dvx, zy = dpy + dt * dvy;
    const double nz = sqrt(zx * zx + zy * zy);
    const double nd = sqrt(dpx * dpx + dpy * dpy);
    const int use_z = nz > 0.0;
    const double bx = use_z ? zx : dpx, by = use_z ? zy : dpy;
    const double nb = use_z ? nz : nd;
    const double safe = nb > 0.0 ? nb : 1.0;
    *ax = nb > 0.0 ? bx / safe : 0.0;
    *ay = nb > 0.0 ? by / safe : 0.0;
    const double along = *ax * zx + *ay * zy;
    const double target = clearance + (1.0 - decay) * (nd - clearance);
    *b = (target - along) / (dt * dt);
}

/* robot_command_isolating(owner, nbr_p, nbr_v, flagged, own_p, own_v, p_gamma,
 *                         v_gamma, out, flock_consts, iso_consts) -> bool
 *
 * fdi.core.control.robot_command for tables with a flagged row, isolation on: eq. (7)
 * over the unflagged rows, the push of moving flagged robots, the override of eqs.
 * (25)-(29) (isolation.isolation_velocity, blocked_sector) and the barrier filter
 * (control.keep_clear, barrier.closest_in_halfplanes), into out (q, 2): the numpy
 * path's operations in its order. flock_consts is FlockParams.kernel_consts;
 * iso_consts (dt, flocked_tol, closing_mps, closing_mps ** 2, steer_radius, hold
 * (rad), r_s, keep_side (rad), separation, squeezed radius, squeezed separation,
 * decay, r ** 2). False, with out untouched, where the rows are not sorted by owner.
 */
static PyObject *robot_command_isolating(PyObject *self, PyObject *const *args,
                                         Py_ssize_t nargs) {
    (void)self;
    if (nargs != 11) {
        PyErr_SetString(PyExc_TypeError, "robot_command_isolating takes 11 arguments");
        return NULL;
    }
    double fc[13], ic[13];
    if (consts_of(args[9], fc, 13) < 0 || consts_of(args[10], ic, 13) < 0) {
        return NULL;
    }
    const double eps = fc[0], r2 = fc[1], h = fc[2], r_alpha = fc[3], d_alpha = fc[4];
    const double cst = fc[5], ab_sum = fc[6], ab_diff = fc[7], one_h = fc[8];
    const double c1 = fc[9], c2 = fc[10], c1g = fc[11], c2g = fc[12];
    const double dt = ic[0], flocked_tol = ic[1], closing_mps = ic[2], closing2 = ic[3];
    const double steer = ic[4], hold = ic[5], r_s = ic[6], keep_side = ic[7];
    const double separation = ic[8], sq_radius = ic[9], sq_sep = ic[10], decay = ic[11];
    const double range2 = ic[12];
    double gx, gy, lvx, lvy;
    if (pair_of(args[6], "p_gamma", &gx, &gy) < 0 || pair_of(args[7], "v_gamma", &lvx, &lvy) < 0) {
        return NULL;
    }
    buf_t b[7];
    memset(b, 0, sizeof b);
    if (get(args[0], &b[0], "owner", 0, 1, -1, 0) < 0 ||
        get(args[1], &b[1], "nbr_p", 1, 2, 2, 0) < 0 ||
        get(args[2], &b[2], "nbr_v", 1, 2, 2, 0) < 0 ||
        get(args[3], &b[3], "flagged", 2, 1, -1, 0) < 0 ||
        get(args[4], &b[4], "own_p", 1, 2, 2, 0) < 0 ||
        get(args[5], &b[5], "own_v", 1, 2, 2, 0) < 0 ||
        get(args[8], &b[6], "out", 1, 2, 2, 1) < 0) {
        release(b, 7);
        return NULL;
    }
    const Py_ssize_t m = b[0].view.shape[0], q = b[4].view.shape[0];
    if (b[1].view.shape[0] != m || b[2].view.shape[0] != m || b[3].view.shape[0] != m ||
        b[5].view.shape[0] != q || b[6].view.shape[0] != q) {
        release(b, 7);
        PyErr_SetString(PyExc_ValueError, "robot_command_isolating: inconsistent lengths");
        return NULL;
    }
    for (Py_ssize_t i = 0; i < m; i++) {
        const int64_t o = AT1I(b[0], i);
        if (o < 0 || o >= q) {
            release(b, 7);
            PyErr_Format(PyExc_ValueError, "owner %lld out of range [0, %zd)", (long long)o, q);
            return NULL;
        }
        if (i > 0 && o < AT1I(b[0], i - 1)) {
            release(b, 7);
            Py_RETURN_FALSE; /* not sorted by owner: the caller takes the numpy path */
        }
    }
    Py_ssize_t most = 0; /* the most rows of one owner: the barrier's work per owner */
    for (Py_ssize_t i = 0, run = 0; i < m; i++) {
        run = (i > 0 && AT1I(b[0], i) == AT1I(b[0], i - 1)) ? run + 1 : 1;
        most = run > most ? run : most;
    }
    const Py_ssize_t K = 1 + most + most * (most - 1) / 2;
    const size_t n_doubles = (size_t)(2 * m * 2 + 4 * q * 2 + 5 * q + 4 * m + 4 * m + 3 * K);
    double *mem = PyMem_Malloc(sizeof(double) * (n_doubles + 1));
    Py_ssize_t *ro = PyMem_Malloc(sizeof(Py_ssize_t) * (size_t)(m + 1));
    char *flags = PyMem_Malloc((size_t)(4 * q + 2 * m + 1));
    if (mem == NULL || ro == NULL || flags == NULL) {
        PyMem_Free(mem);
        PyMem_Free(ro);
        PyMem_Free(flags);
        release(b, 7);
        return PyErr_NoMemory();
    }
    double *P = mem, *V = P + 2 * m, *op = V + 2 * m, *ov = op + 2 * q, *u = ov + 2 * q;
    double *u2 = u + 2 * q, *lo = u2 + 2 * q, *hi = lo + q, *speed = hi + q;
    double *newlo = speed + q, *newhi = newlo + q, *ax = newhi + q, *ay = ax + m, *bb = ay + m, *g = bb + m;
    double *work = g + 4 * m;
    char *flocked = flags, *active = flags + q, *feasible = flags + 2 * q;
    char *has_seed = flags + 3 * q, *ok = flags + 4 * q, *inside = ok + m;
    int64_t *O = (int64_t *)PyMem_Malloc(sizeof(int64_t) * (size_t)(m + 1));
    int *nn = PyMem_Malloc(sizeof(int) * (size_t)(2 * q + 1));
    if (O == NULL || nn == NULL) {
        PyMem_Free(O);
        PyMem_Free(nn);
        PyMem_Free(mem);
        PyMem_Free(ro);
        PyMem_Free(flags);
        release(b, 7);
        return PyErr_NoMemory();
    }
    for (Py_ssize_t k = 0; k < m; k++) {
        O[k] = AT1I(b[0], k);
        P[2 * k] = AT2(b[1], k, 0);
        P[2 * k + 1] = AT2(b[1], k, 1);
        V[2 * k] = AT2(b[2], k, 0);
        V[2 * k + 1] = AT2(b[2], k, 1);
    }
    const char *F = NULL;
    char *Fbuf = PyMem_Malloc((size_t)(m + 1));
    if (Fbuf != NULL) {
        for (Py_ssize_t k = 0; k < m; k++) {
            Fbuf[k] = AT1B(b[3], k) != 0;
        }
        F = Fbuf;
    }
    for (Py_ssize_t i = 0; i < q; i++) {
        op[2 * i] = AT2(b[4], i, 0);
        op[2 * i + 1] = AT2(b[4], i, 1);
        ov[2 * i] = AT2(b[5], i, 0);
        ov[2 * i + 1] = AT2(b[5], i, 1);
    }
    if (F == NULL) {
        goto nomem;
    }
    /* eq. (7) over the unflagged rows (flocking.table_input_python) */
    for (Py_ssize_t i = 0; i < 2 * q; i++) {
        u[i] = 0.0;
    }
    for (Py_ssize_t k = 0; k < m; k++) {
        if (F[k]) {
            continue;
        }
        const int64_t o = O[k];
        const double dx = P[2 * k] - op[2 * o], dy = P[2 * k + 1] - op[2 * o + 1];
        const double sq = dx * dx + dy * dy;
        double tx = 0.0, ty = 0.0;
        if (sq < r2) {
            const double root = sqrt(1.0 + eps * sq);
            const double s_ = (root - 1.0) / eps;
            const double z = s_ / r_alpha;
            double rho = z < h ? 1.0 : (z <= 1.0 ? 0.5 * (1.0 + cos(M_PI * (z - h) / one_h)) : 0.0);
            rho = rho * (z >= 0 ? 1.0 : 0.0);
            const double zc = (s_ - d_alpha) + cst;
            const double phi_a = rho * (0.5 * (ab_sum * zc / sqrt(1.0 + zc * zc) + ab_diff));
            const double gg = c1 * phi_a, kk = c2 * rho;
            tx = gg * (dx / root) + kk * (V[2 * k] - ov[2 * o]);
            ty = gg * (dy / root) + kk * (V[2 * k + 1] - ov[2 * o + 1]);
        }
        u[2 * o] += tx;
        u[2 * o + 1] += ty;
    }
    for (Py_ssize_t i = 0; i < q; i++) {
        const double zx = op[2 * i] - gx, zy = op[2 * i + 1] - gy;
        const double root = sqrt(1.0 + (zx * zx + zy * zy));
        u[2 * i] += -c1g * (zx / root) - c2g * (ov[2 * i] - lvx);
        u[2 * i + 1] += -c1g * (zy / root) - c2g * (ov[2 * i + 1] - lvy);
    }
    /* is_flocked over the unflagged rows within r */
    for (Py_ssize_t i = 0; i < 2 * q; i++) {
        nn[i] = 0;
    }
    for (Py_ssize_t k = 0; k < m; k++) {
        if (F[k]) {
            continue;
        }
        const int64_t o = O[k];
        const double dx = P[2 * k] - op[2 * o], dy = P[2 * k + 1] - op[2 * o + 1];
        if (!(dx * dx + dy * dy < range2)) {
            continue;
        }
        const double sx = V[2 * k] - ov[2 * o], sy = V[2 * k + 1] - ov[2 * o + 1];
        nn[o] += 1;
        nn[q + o] += !(sqrt(sx * sx + sy * sy) <= flocked_tol);
    }
    for (Py_ssize_t i = 0; i < q; i++) {
        flocked[i] = nn[i] > 0 && nn[q + i] == 0;
    }
    /* the push of flagged robots moving with the flock (flocking.repulsion_terms) */
    int any_moving = 0;
    for (Py_ssize_t k = 0; k < m; k++) {
        any_moving |= F[k] && (V[2 * k] * V[2 * k] + V[2 * k + 1] * V[2 * k + 1] >= closing2);
    }
    if (any_moving) {
        for (Py_ssize_t i = 0; i < 2 * q; i++) {
            u2[i] = 0.0;
        }
        for (Py_ssize_t k = 0; k < m; k++) {
            if (!(F[k] && (V[2 * k] * V[2 * k] + V[2 * k + 1] * V[2 * k + 1] >= closing2))) {
                continue;
            }
            const int64_t o = O[k];
            const double dx = P[2 * k] - op[2 * o], dy = P[2 * k + 1] - op[2 * o + 1];
            const double sq = dx * dx + dy * dy;
            const double root = sqrt(1.0 + eps * sq);
            const double s_ = (root - 1.0) / eps;
            const double z = s_ / r_alpha;
            const double ramp = 0.5 * (1.0 + cos(M_PI * (z - h) / one_h));
            const double rho = (z < h ? 1.0 : (z <= 1.0 ? ramp : 0.0)) * (z >= 0 ? 1.0 : 0.0);
            const double zc = (s_ - d_alpha) + cst;
            const double phi_a = np_minimum(rho * (0.5 * (ab_sum * zc / sqrt(1.0 + zc * zc) + ab_diff)), 0.0);
            const double gg = c1 * phi_a;
            double tx = gg * (dx / root), ty = gg * (dy / root);
            if (!(sq < r2)) {
                tx = 0.0;
                ty = 0.0;
            }
            u2[2 * o] += tx;
            u2[2 * o + 1] += ty;
        }
        for (Py_ssize_t i = 0; i < 2 * q; i++) {
            u[i] = u[i] + u2[i];
        }
    }
    /* eqs. (25)-(29) on the velocity the flocking command gives (isolation_velocity) */
    {
        const double lsp = sqrt(lvx * lvx + lvy * lvy);
        for (Py_ssize_t i = 0; i < q; i++) {
            u2[2 * i] = ov[2 * i] + dt * u[2 * i];  /* w = v_flock */
            u2[2 * i + 1] = ov[2 * i + 1] + dt * u[2 * i + 1];
            speed[i] = np_maximum(sqrt(ov[2 * i] * ov[2 * i] + ov[2 * i + 1] * ov[2 * i + 1]), lsp);
            lo[i] = 0.0;
            hi[i] = 0.0;
            has_seed[i] = 0;
            active[i] = 0;
        }
        Py_ssize_t n_ok = 0;
        for (Py_ssize_t k = 0; k < m; k++) {
            ok[k] = 0;
            inside[k] = 0;
            if (!F[k]) {
                continue;
            }
            const int64_t o = O[k];
            const double wx = u2[2 * o], wy = u2[2 * o + 1];
            const double dx = P[2 * k] - op[2 * o], dy = P[2 * k + 1] - op[2 * o + 1];
            const double dist = sqrt(dx * dx + dy * dy);
            const double half = asin(np_minimum(steer / (dist > 0.0 ? dist : 1.0), 1.0));
            const double cc = wrap_angle(atan2(dy, dx) - atan2(wy, wx));
            int okk = dist > 0.0 && sqrt(wx * wx + wy * wy) > 0.0;
            const double rx = wx - V[2 * k], ry = wy - V[2 * k + 1];
            const double closing = (rx * dx + ry * dy) / (dist > 0.0 ? dist : 1.0);
            const int moving = V[2 * k] * V[2 * k] + V[2 * k + 1] * V[2 * k + 1] >= closing2;
            okk = okk && (!moving || closing > closing_mps);
            ax[k] = cc - half; /* start */
            ay[k] = cc + half; /* end */
            ok[k] = (char)okk;
            n_ok += okk;
            if (okk && (ax[k] - hold < 0.0) && (ay[k] + hold > 0.0)) {
                inside[k] = 1;
                lo[o] = np_minimum(lo[o], ax[k]);
                hi[o] = np_maximum(hi[o], ay[k]);
                has_seed[o] = 1;
            }
        }
        for (Py_ssize_t pass = 0; pass < n_ok; pass++) {
            for (Py_ssize_t i = 0; i < q; i++) {
                newlo[i] = lo[i];
                newhi[i] = hi[i];
            }
            for (Py_ssize_t k = 0; k < m; k++) {
                const int64_t o = O[k];
                inside[k] = ok[k] && has_seed[o] && (ax[k] <= hi[o]) && (ay[k] >= lo[o]);
                if (inside[k]) {
                    newlo[o] = np_minimum(newlo[o], ax[k]);
                    newhi[o] = np_maximum(newhi[o], ay[k]);
                }
            }
            int changed = 0;
            for (Py_ssize_t i = 0; i < q; i++) {
                changed |= (newlo[i] != lo[i]) || (newhi[i] != hi[i]);
            }
            if (!changed) {
                break;
            }
            for (Py_ssize_t i = 0; i < q; i++) {
                lo[i] = newlo[i];
                hi[i] = newhi[i];
            }
        }
        for (Py_ssize_t k = 0; k < m; k++) {
            if (F[k] && inside[k]) {
                const int64_t o = O[k];
                const double dx = P[2 * k] - op[2 * o], dy = P[2 * k + 1] - op[2 * o + 1];
                if (sqrt(dx * dx + dy * dy) <= r_s) {
                    active[o] = 1;
                }
            }
        }
        for (Py_ssize_t i = 0; i < q; i++) {
            if (!active[i]) {
                continue;
            }
            const double l = lo[i], hh = hi[i], wx = u2[2 * i], wy = u2[2 * i + 1];
            const double mid = 0.5 * (l + hh);
            const double dgx = gx - op[2 * i], dgy = gy - op[2 * i + 1];
            const double phi_w = atan2(wy, wx);
            const double a_gamma = wrap_angle(atan2(dgy, dgx) - phi_w);
            const double ng = sqrt(dgx * dgx + dgy * dgy);
            const int has_gamma = ng > 0.0;
            const int behind = has_gamma && (l < a_gamma) && (a_gamma < hh);
            const int to_leader = !flocked[i] && !behind && has_gamma;
            const int leader_left = a_gamma >= mid;
            const double a_v = wrap_angle(atan2(ov[2 * i + 1], ov[2 * i]) - phi_w);
            const int rule = (!flocked[i] && behind) ? leader_left : (a_v >= mid);
            const int on_left = fabs(a_v - hh) <= keep_side;
            const int on_right = fabs(a_v - l) <= keep_side;
            const int left = on_left ? 1 : (on_right ? 0 : rule);
            const double nw = sqrt(wx * wx + wy * wy);
            const double sw = nw > 0.0 ? nw : 1.0;
            const double uxw = nw > 0.0 ? wx / sw : 0.0, uyw = nw > 0.0 ? wy / sw : 0.0;
            const double angle = left ? hh : l;
            const double ca = cos(angle), sa = sin(angle);
            double dirx = ca * uxw - sa * uyw, diry = sa * uxw + ca * uyw;
            if (to_leader) {
                const double sg = ng > 0.0 ? ng : 1.0;
                dirx = ng > 0.0 ? dgx / sg : 0.0;
                diry = ng > 0.0 ? dgy / sg : 0.0;
            }
            const double keep = speed[i];
            u[2 * i] = (keep * dirx - ov[2 * i]) / dt;
            u[2 * i + 1] = (keep * diry - ov[2 * i + 1]) / dt;
        }
    }
    /* the barrier filter (control.keep_clear) */
    if (separation > 0.0) {
        for (Py_ssize_t i = 0; i < q; i++) {
            has_seed[i] = 0; /* isolating */
        }
        for (Py_ssize_t k = 0; k < m; k++) {
            if (F[k]) {
                has_seed[O[k]] = 1;
            }
        }
        Py_ssize_t r = 0;
        for (Py_ssize_t k = 0; k < m; k++) {
            const int64_t o = O[k];
            const double dx = op[2 * o] - P[2 * k], dy = op[2 * o + 1] - P[2 * k + 1];
            inside[k] = has_seed[o] && (F[k] || (dx * dx + dy * dy < range2));
            if (!inside[k]) {
                continue;
            }
            barrier_row(dx, dy, ov[2 * o] - V[2 * k], ov[2 * o + 1] - V[2 * k + 1],
                        F[k] ? steer : separation, decay, dt, &ax[r], &ay[r], &bb[r]);
            ro[r++] = (Py_ssize_t)o;
        }
        for (Py_ssize_t i = 0; i < 2 * q; i++) {
            u2[i] = u[i];
        }
        halfplanes(u2, q, ro, ax, ay, bb, r, feasible, work, g);
        int squeezed = 0;
        for (Py_ssize_t i = 0; i < q; i++) {
            squeezed |= !feasible[i];
        }
        if (squeezed) {
            r = 0;
            for (Py_ssize_t k = 0; k < m; k++) {
                const int64_t o = O[k];
                if (!inside[k] || feasible[o]) {
                    continue;
                }
                const double dx = op[2 * o] - P[2 * k], dy = op[2 * o + 1] - P[2 * k + 1];
                barrier_row(dx, dy, ov[2 * o] - V[2 * k], ov[2 * o + 1] - V[2 * k + 1],
                            F[k] ? sq_radius : sq_sep, decay, dt, &ax[r], &ay[r], &bb[r]);
                ro[r++] = (Py_ssize_t)o;
            }
            /* the nominal u filtered again on the squeezed owners' rows */
            halfplanes(u, q, ro, ax, ay, bb, r, active, work, g);
            for (Py_ssize_t i = 0; i < q; i++) {
                if (!feasible[i]) {
                    u2[2 * i] = u[2 * i];
                    u2[2 * i + 1] = u[2 * i + 1];
                }
            }
        }
        for (Py_ssize_t i = 0; i < 2 * q; i++) {
            u[i] = u2[i];
        }
    }
    for (Py_ssize_t i = 0; i < q; i++) {
        AT2(b[6], i, 0) = u[2 * i];
        AT2(b[6], i, 1) = u[2 * i + 1];
    }
    PyMem_Free(Fbuf);
    PyMem_Free(O);
    PyMem_Free(nn);
    PyMem_Free(mem);
    PyMem_Free(ro);
    PyMem_Free(flags);
    release(b, 7);
    Py_RETURN_TRUE;
nomem:
    PyMem_Free(Fbuf);
    PyMem_Free(O);
    PyMem_Free(nn);
    PyMem_Free(mem);
    PyMem_Free(ro);
    PyMem_Free(flags);
    release(b, 7);
    return PyErr_NoMemory();
}

static PyMethodDef methods[] = {
    {"robot_command_isolating", (PyCFunction)(void (*)(void))robot_command_isolating,
     METH_FASTCALL,
     "robot_command_isolating(owner, nbr_p, nbr_v, flagged, own_p, own_v, p_gamma, v_gamma, "
     "out, flock_consts, iso_consts) -> bool: robot_command with a flagged row, the numpy "
     "path's operations in its order; False where the rows are not sorted by owner."},
    {"table_input", (PyCFunction)(void (*)(void))table_input, METH_FASTCALL,
     "table_input(owner, p_nbr, v_nbr, p, v, p_gamma, v_gamma, out, consts): eq. (7) "
     "into out (q, 2), fdi.core.flocking.table_input_python's operations in its order."},
    {"tracker_step", (PyCFunction)(void (*)(void))tracker_step, METH_FASTCALL,
     "tracker_step(X, P, P_out, nis, nis_out, own_accel, z, meas_var, consts): one tick "
     "of RelativeTracker.update for unchanged tracks, the reference's operations in its "
     "order."},
    {"window_push", (PyCFunction)(void (*)(void))window_push, METH_FASTCALL,
     "window_push(buf, has, sum, sumsq, count, slot, present, r): WindowBank.push in "
     "place."},
    {"window_evaluate", (PyCFunction)(void (*)(void))window_evaluate, METH_FASTCALL,
     "window_evaluate(count, sum, sumsq, rows, known, codes, out, window, min_count): "
     "WindowBank.evaluate_known into out."},
    {"residual_step", (PyCFunction)(void (*)(void))residual_step, METH_FASTCALL,
     "residual_step(last_tick, last_v, u, u_tick, applied, v, u_model, present, r, "
     "consts): ConsecutiveResidual.update on the links of its last call, in place."},
    {"sensor_table", (PyCFunction)(void (*)(void))sensor_table, METH_FASTCALL,
     "sensor_table(...): the neighbour tables and holes of AgentGroup._sensor_model."},
    {"link_alarms", (PyCFunction)(void (*)(void))link_alarms, METH_FASTCALL,
     "link_alarms(jp, js, is_packet, armed, th, adaptive_last, alarm): eq. (11) per link "
     "over AgentGroup._judge's tests."},
    {"usable", (PyCFunction)(void (*)(void))usable, METH_FASTCALL,
     "usable(ids, dst, pkt, src, p, v, ptick, t_owner, t_p, t_v, tick, receiver, pkt_out, "
     "counts) -> (n, increasing): AgentGroup._usable up to its de-duplication."},
    {"seq_take", (PyCFunction)(void (*)(void))seq_take, METH_FASTCALL,
     "seq_take(keys, base, top, got, n_got, ks, ss) -> bool: SeqCounter._take for known "
     "links, in place."},
    {"key_search", (PyCFunction)(void (*)(void))key_search, METH_FASTCALL,
     "key_search(sorted_keys, keys, index_out, known_out) -> bool: align / contains."},
    {"key_order", (PyCFunction)(void (*)(void))key_order, METH_FASTCALL,
     "key_order(a, b) -> bits or None: increasing a, increasing b, a equal to b."},
    {"libm_angles", (PyCFunction)(void (*)(void))libm_angles, METH_FASTCALL,
     "libm_angles(code, a, b, out): the C library's atan2(a, b) (code 0) or asin(a) "
     "(code 1) into out."},
    {"key_pairs", (PyCFunction)(void (*)(void))key_pairs, METH_FASTCALL,
     "key_pairs(observer, other, out) -> bool: pair_keys into out."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "fdi.core._kernels",
    "Compiled kernels of fdi.core, each held to its Python reference bit for bit.", -1,
    methods,
};

PyMODINIT_FUNC PyInit__kernels(void) { return PyModule_Create(&module); }
