/* Fast paths of fdi.wire's validating decoder, for payloads that are valid.
 *
 * Each function walks the msgpack-decoded maps of one message kind and either returns
 * its columns, when every rule of the Python decoder holds and every number is one the
 * Python decoder converts the same way, or None. None is not a verdict: the Python
 * decoder (fdi/wire/codec.py, the reference) then decodes the payload itself and gives
 * the result or the reason for the rejection. The fast path is conservative: it accepts
 * only floats where the schema takes floats or ints, so what it accepts the reference
 * accepts, with the same numbers (tests/test_wire_fast.py holds the two together on
 * valid, mutated and hostile payloads).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

/* A growable byte buffer that becomes a bytearray. */
typedef struct {
    char *data;
    Py_ssize_t len, cap;
} out_t;

static int put(out_t *o, const void *src, Py_ssize_t n) {
    if (o->len + n > o->cap) {
        Py_ssize_t cap = o->cap ? o->cap : 64;
        while (cap < o->len + n) {
            cap *= 2;
        }
        char *data = PyMem_Realloc(o->data, (size_t)cap);
        if (data == NULL) {
            PyErr_NoMemory();
            return -1;
        }
        o->data = data;
        o->cap = cap;
    }
    memcpy(o->data + o->len, src, (size_t)n);
    o->len += n;
    return 0;
}

/* An exact int in [lo, hi] into *v; 0 if it is not one. */
static int int_in(PyObject *x, long long lo, long long hi, long long *v) {
    if (x == NULL || !PyLong_CheckExact(x)) {
        return 0;
    }
    int overflow = 0;
    const long long val = PyLong_AsLongLongAndOverflow(x, &overflow);
    if (overflow || (val == -1 && PyErr_Occurred())) {
        PyErr_Clear();
        return 0;
    }
    if (val < lo || val > hi) {
        return 0;
    }
    *v = val;
    return 1;
}

/* An exact list [x, y] of two finite floats, appended to o; 0 if it is not one. */
static int pair_into(PyObject *x, out_t *o, int *err) {
    if (x == NULL || !PyList_CheckExact(x) || PyList_GET_SIZE(x) != 2) {
        return 0;
    }
    double xy[2];
    for (int k = 0; k < 2; k++) {
        PyObject *e = PyList_GET_ITEM(x, k);
        if (!PyFloat_CheckExact(e)) {
            return 0;
        }
        xy[k] = PyFloat_AS_DOUBLE(e);
        if (!isfinite(xy[k])) {
            return 0;
        }
    }
    if (put(o, xy, sizeof xy) < 0) {
        *err = 1;
        return 0;
    }
    return 1;
}

static PyObject *field(PyObject *obj, const char *name) {
    return PyDict_GetItemString(obj, name); /* borrowed; NULL if absent */
}

/* tx_batch(objs, id_limit, version, max_hops) -> 8 bytearrays or None
 *
 * The columns of fdi.wire.codec._tx_batch for the list of tx maps objs: (src, seq, tick,
 * applied) as int64 (4, P); (has_applied, has_hops) as bool (2, P); p then vel as float64
 * (2P, 2); row offsets as intp (P + 1); nbr as intp (M); nbr_p then nbr_v as float64
 * (2M, 2); flagged as bool (M); hops as int64 (M). None where any rule does not plainly
 * hold.
 */
static PyObject *tx_batch(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "tx_batch takes 4 arguments");
        return NULL;
    }
    PyObject *objs = args[0];
    const long long id_limit = PyLong_AsLongLong(args[1]);
    const long long version = PyLong_AsLongLong(args[2]);
    const long long max_hops = PyLong_AsLongLong(args[3]);
    if (PyErr_Occurred()) {
        return NULL;
    }
    if (!PyList_CheckExact(objs)) {
        Py_RETURN_NONE;
    }
    const Py_ssize_t P = PyList_GET_SIZE(objs);
    out_t scal[4], given[2], states_p = {0}, states_v = {0}, rows = {0}, ids = {0};
    out_t tab_p = {0}, tab_v = {0}, flags = {0}, hops = {0};
    memset(scal, 0, sizeof scal);
    memset(given, 0, sizeof given);
    int err = 0, ok = 1;
    Py_ssize_t total = 0;
    if (put(&rows, &total, sizeof total) < 0) {
        err = 1;
    }
    for (Py_ssize_t e = 0; ok && !err && e < P; e++) {
        PyObject *obj = PyList_GET_ITEM(objs, e);
        long long ver, src, seq, tick, applied, hop;
        if (!PyDict_CheckExact(obj) || !int_in(field(obj, "v"), version, version, &ver)) {
            ok = 0;
            break;
        }
        PyObject *kind = field(obj, "type");
        if (kind == NULL || !PyUnicode_CheckExact(kind) ||
            PyUnicode_CompareWithASCIIString(kind, "tx") != 0) {
            ok = 0;
            break;
        }
        PyObject *nbr = field(obj, "nbr"), *nbr_p = field(obj, "nbr_p");
        PyObject *nbr_v = field(obj, "nbr_v"), *flagged = field(obj, "flagged");
        if (!int_in(field(obj, "src"), 0, id_limit - 1, &src) ||
            !int_in(field(obj, "seq"), 0, INT64_MAX, &seq) ||
            !int_in(field(obj, "tick"), 0, INT64_MAX, &tick) ||
            !pair_into(field(obj, "p"), &states_p, &err) ||
            !pair_into(field(obj, "vel"), &states_v, &err) || nbr == NULL ||
            !PyList_CheckExact(nbr)) {
            ok = 0;
            break;
        }
        const Py_ssize_t m = PyList_GET_SIZE(nbr);
        if (nbr_p == NULL || !PyList_CheckExact(nbr_p) || PyList_GET_SIZE(nbr_p) != m ||
            nbr_v == NULL || !PyList_CheckExact(nbr_v) || PyList_GET_SIZE(nbr_v) != m ||
            flagged == NULL || !PyList_CheckExact(flagged) || PyList_GET_SIZE(flagged) != m) {
            ok = 0;
            break;
        }
        PyObject *app = field(obj, "applied");
        const char has_applied = app != NULL;
        applied = tick - 1;
        if (has_applied && !int_in(app, -1, tick - 1, &applied)) {
            ok = 0;
            break;
        }
        PyObject *hop_list = field(obj, "hops");
        const char has_hops = hop_list != NULL;
        if (has_hops && (!PyList_CheckExact(hop_list) || PyList_GET_SIZE(hop_list) != m)) {
            ok = 0;
            break;
        }
        long long last = -1;
        for (Py_ssize_t i = 0; ok && !err && i < m; i++) {
            long long id;
            if (!int_in(PyList_GET_ITEM(nbr, i), 0, id_limit - 1, &id) || id <= last ||
                id == src) {
                ok = 0;
                break;
            }
            last = id;
            const Py_ssize_t id_p = (Py_ssize_t)id;
            PyObject *f = PyList_GET_ITEM(flagged, i);
            if (f != Py_True && f != Py_False) {
                ok = 0;
                break;
            }
            const char flag = f == Py_True;
            hop = 0;
            if (has_hops && (!int_in(PyList_GET_ITEM(hop_list, i), 0, max_hops, &hop) ||
                             (hop > 0 && !flag))) {
                ok = 0;
                break;
            }
            if (!pair_into(PyList_GET_ITEM(nbr_p, i), &tab_p, &err) ||
                !pair_into(PyList_GET_ITEM(nbr_v, i), &tab_v, &err)) {
                ok = 0;
                break;
            }
            int64_t hop64 = hop;
            if (put(&ids, &id_p, sizeof id_p) < 0 || put(&flags, &flag, 1) < 0 ||
                put(&hops, &hop64, sizeof hop64) < 0) {
                err = 1;
            }
        }
        if (!ok || err) {
            break;
        }
        total += m;
        const int64_t s4[4] = {src, seq, tick, applied};
        for (int k = 0; k < 4; k++) {
            if (put(&scal[k], &s4[k], sizeof s4[k]) < 0) {
                err = 1;
            }
        }
        if (put(&given[0], &has_applied, 1) < 0 || put(&given[1], &has_hops, 1) < 0 ||
            put(&rows, &total, sizeof total) < 0) {
            err = 1;
        }
    }
    PyObject *result = NULL;
    if (!err && ok) {
        /* (4, P) and (2, P) row-major: the per-field columns one after the other; the
         * states and the table likewise. */
        out_t *parts[8][4] = {
            {&scal[0], &scal[1], &scal[2], &scal[3]},
            {&given[0], &given[1], NULL, NULL},
            {&states_p, &states_v, NULL, NULL},
            {&rows, NULL, NULL, NULL},
            {&ids, NULL, NULL, NULL},
            {&tab_p, &tab_v, NULL, NULL},
            {&flags, NULL, NULL, NULL},
            {&hops, NULL, NULL, NULL},
        };
        result = PyTuple_New(8);
        for (int c = 0; result != NULL && c < 8; c++) {
            Py_ssize_t len = 0;
            for (int k = 0; k < 4 && parts[c][k]; k++) {
                len += parts[c][k]->len;
            }
            PyObject *ba = PyByteArray_FromStringAndSize(NULL, len);
            if (ba == NULL) {
                Py_CLEAR(result);
                break;
            }
            char *dst = PyByteArray_AS_STRING(ba);
            for (int k = 0; k < 4 && parts[c][k]; k++) {
                if (parts[c][k]->len) {
                    memcpy(dst, parts[c][k]->data, (size_t)parts[c][k]->len);
                }
                dst += parts[c][k]->len;
            }
            PyTuple_SET_ITEM(result, c, ba);
        }
    }
    out_t *all[14] = {&scal[0], &scal[1], &scal[2], &scal[3], &given[0], &given[1], &states_p,
                      &states_v, &rows, &ids, &tab_p, &tab_v, &flags, &hops};
    for (int k = 0; k < 14; k++) {
        PyMem_Free(all[k]->data);
    }
    if (err) {
        Py_XDECREF(result);
        return NULL;
    }
    if (!ok) {
        Py_RETURN_NONE;
    }
    return result;
}

enum { S_COUNT, S_TICK_REF, S_ID, S_FLOAT, S_VEC2, S_MAT2, S_FLOATS, S_IDS, S_COUNTS,
       S_BOOLS, S_INFO };

/* A bytearray of the n bytes at data. */
static PyObject *bytes_of(const void *data, Py_ssize_t n) {
    return PyByteArray_FromStringAndSize(n ? (const char *)data : NULL, n);
}

/* One field of from_map: a new reference to its value, Py_None (new) to decline, or
 * NULL on a Python error. *len is the field's length where it has one. */
static PyObject *field_value(PyObject *x, int spec, long long id_limit, Py_ssize_t *len) {
    long long v;
    *len = -1;
    switch (spec) {
    case S_COUNT:
        return int_in(x, 0, INT64_MAX, &v) ? PyLong_FromLongLong(v) : Py_NewRef(Py_None);
    case S_TICK_REF:
        return int_in(x, -1, INT64_MAX, &v) ? PyLong_FromLongLong(v) : Py_NewRef(Py_None);
    case S_ID:
        return int_in(x, 0, id_limit - 1, &v) ? PyLong_FromLongLong(v) : Py_NewRef(Py_None);
    case S_FLOAT:
        if (PyFloat_CheckExact(x) && isfinite(PyFloat_AS_DOUBLE(x))) {
            return Py_NewRef(x);
        }
        return Py_NewRef(Py_None);
    case S_INFO:
        if (PyDict_CheckExact(x) && PyDict_GET_SIZE(x) == 0) {
            return PyDict_New();
        }
        return Py_NewRef(Py_None);
    default:
        break;
    }
    if (!PyList_CheckExact(x)) {
        return Py_NewRef(Py_None);
    }
    const Py_ssize_t n = PyList_GET_SIZE(x);
    if (spec == S_VEC2 && n != 2) {
        return Py_NewRef(Py_None);
    }
    out_t o = {0};
    int err = 0, ok = 1;
    for (Py_ssize_t i = 0; ok && !err && i < n; i++) {
        PyObject *e = PyList_GET_ITEM(x, i);
        if (spec == S_MAT2) {
            ok = pair_into(e, &o, &err);
        } else if (spec == S_IDS || spec == S_COUNTS) {
            ok = int_in(e, 0, spec == S_IDS ? id_limit - 1 : INT64_MAX, &v);
            if (ok) {
                if (spec == S_IDS) {
                    const Py_ssize_t id = (Py_ssize_t)v;
                    err = put(&o, &id, sizeof id) < 0;
                } else {
                    const int64_t c = v;
                    err = put(&o, &c, sizeof c) < 0;
                }
            }
        } else if (spec == S_BOOLS) {
            ok = e == Py_True || e == Py_False;
            const char b = e == Py_True;
            err = ok && put(&o, &b, 1) < 0;
        } else {
            ok = PyFloat_CheckExact(e) && isfinite(PyFloat_AS_DOUBLE(e));
            if (ok) {
                const double d = PyFloat_AS_DOUBLE(e);
                err = put(&o, &d, sizeof d) < 0;
            }
        }
    }
    PyObject *out = NULL;
    if (err) {
        out = NULL;
    } else if (!ok) {
        out = Py_NewRef(Py_None);
    } else {
        out = bytes_of(o.data, o.len);
        *len = n;
    }
    PyMem_Free(o.data);
    return out;
}

/* from_map(obj, kind, fields, id_limit, version) -> tuple or None
 *
 * The fields of a schema-driven message (fdi.wire.codec._from_map, every kind but tx,
 * rx and ctl) where every rule plainly holds: fields is a tuple of (wire name, spec
 * code, dim index or -1, optional). Per field, in order: None where an optional field is
 * absent; a Python int or float for scalars; a bytearray of float64, intp, int64 or
 * bool for arrays; {} for an empty info map. Fields of one dim have one length. None
 * where anything does not plainly hold.
 */
static PyObject *from_map(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "from_map takes 5 arguments");
        return NULL;
    }
    PyObject *obj = args[0], *kind = args[1], *fields = args[2];
    const long long id_limit = PyLong_AsLongLong(args[3]);
    const long long version = PyLong_AsLongLong(args[4]);
    if (PyErr_Occurred()) {
        return NULL;
    }
    long long ver;
    if (!PyDict_CheckExact(obj) || !int_in(field(obj, "v"), version, version, &ver) ||
        !PyTuple_CheckExact(fields)) {
        Py_RETURN_NONE;
    }
    PyObject *type = field(obj, "type");
    if (type == NULL || !PyUnicode_CheckExact(type) || !PyUnicode_CheckExact(kind) ||
        PyUnicode_Compare(type, kind) != 0) {
        if (PyErr_Occurred()) {
            return NULL;
        }
        Py_RETURN_NONE;
    }
    const Py_ssize_t F = PyTuple_GET_SIZE(fields);
    Py_ssize_t dims[8];
    for (int d = 0; d < 8; d++) {
        dims[d] = -1;
    }
    PyObject *out = PyTuple_New(F);
    if (out == NULL) {
        return NULL;
    }
    for (Py_ssize_t i = 0; i < F; i++) {
        PyObject *f = PyTuple_GET_ITEM(fields, i);
        if (!PyTuple_CheckExact(f) || PyTuple_GET_SIZE(f) != 4) {
            Py_DECREF(out);
            PyErr_SetString(PyExc_TypeError, "fields: need (name, spec, dim, optional)");
            return NULL;
        }
        const long spec = PyLong_AsLong(PyTuple_GET_ITEM(f, 1));
        const long dim = PyLong_AsLong(PyTuple_GET_ITEM(f, 2));
        const int optional = PyObject_IsTrue(PyTuple_GET_ITEM(f, 3));
        if (PyErr_Occurred() || dim >= 8 || optional < 0) {
            Py_DECREF(out);
            if (!PyErr_Occurred()) {
                PyErr_SetString(PyExc_ValueError, "fields: dim index above 7");
            }
            return NULL;
        }
        PyObject *x = PyDict_GetItemWithError(obj, PyTuple_GET_ITEM(f, 0));
        if (x == NULL) {
            if (PyErr_Occurred()) {
                Py_DECREF(out);
                return NULL;
            }
            if (!optional) {
                Py_DECREF(out);
                Py_RETURN_NONE;
            }
            PyTuple_SET_ITEM(out, i, Py_NewRef(Py_None));
            continue;
        }
        Py_ssize_t len;
        PyObject *val = field_value(x, (int)spec, id_limit, &len);
        if (val == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        if (val == Py_None || (dim >= 0 && dims[dim] >= 0 && dims[dim] != len)) {
            Py_DECREF(val);
            Py_DECREF(out);
            Py_RETURN_NONE;
        }
        if (dim >= 0) {
            dims[dim] = len;
        }
        PyTuple_SET_ITEM(out, i, val);
    }
    return out;
}

/* A list of the numbers of a 1-D or 2-D float64 ("d"), int64 ("l"/"q") or bool ("?")
 * buffer, nested as ndarray.tolist() nests them; kind: 1 float, 0 int, 2 bool. NULL with
 * no error set where the buffer is not one of these or a float is not finite. */
static PyObject *list_of_buffer(Py_buffer *v, int kind) {
    const char *f = v->format ? v->format : "B";
    if (f[0] == '<' || f[0] == '=' || f[0] == '@') {
        f++;
    }
    const int is_float = strcmp(f, "d") == 0;
    const int is_int = (strcmp(f, "l") == 0 || strcmp(f, "q") == 0) && v->itemsize == 8;
    const int is_bool = strcmp(f, "?") == 0 && v->itemsize == 1;
    if ((kind == 1 && !is_float) || (kind == 0 && !is_int) || (kind == 2 && !is_bool) ||
        v->ndim < 1 || v->ndim > 2) {
        return NULL;
    }
    const Py_ssize_t rows = v->shape[0], cols = v->ndim == 2 ? v->shape[1] : 1;
    PyObject *out = PyList_New(rows);
    if (out == NULL) {
        return NULL;
    }
    for (Py_ssize_t i = 0; i < rows; i++) {
        PyObject *row = v->ndim == 2 ? PyList_New(cols) : NULL;
        if (v->ndim == 2 && row == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        for (Py_ssize_t j = 0; j < cols; j++) {
            const char *at = (const char *)v->buf + i * v->strides[0] +
                             (v->ndim == 2 ? j * v->strides[1] : 0);
            PyObject *x;
            if (is_float) {
                const double d = *(const double *)at;
                x = isfinite(d) ? PyFloat_FromDouble(d) : NULL;
            } else if (is_int) {
                x = PyLong_FromLongLong(*(const int64_t *)at);
            } else {
                x = PyBool_FromLong(*at != 0);
            }
            if (x == NULL) {
                Py_XDECREF(row);
                Py_DECREF(out);
                return NULL;
            }
            if (row != NULL) {
                PyList_SET_ITEM(row, j, x);
            } else {
                PyList_SET_ITEM(out, i, x);
            }
        }
        if (row != NULL) {
            PyList_SET_ITEM(out, i, row);
        }
    }
    return out;
}

/* A copy of a list of exact floats (kind 1) or exact ints (kind 0), finite; NULL with no
 * error set where it is not one. */
static PyObject *list_of_list(PyObject *x, int kind) {
    const Py_ssize_t n = PyList_GET_SIZE(x);
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *e = PyList_GET_ITEM(x, i);
        if (kind == 1 ? !(PyFloat_CheckExact(e) && isfinite(PyFloat_AS_DOUBLE(e)))
                      : !PyLong_CheckExact(e)) {
            return NULL;
        }
    }
    if (kind == 0 && n > 0) {
        for (Py_ssize_t i = 0; i < n; i++) {
            int overflow = 0;
            (void)PyLong_AsLongLongAndOverflow(PyList_GET_ITEM(x, i), &overflow);
            if (overflow) {
                return NULL;
            }
        }
    }
    return PyList_GetSlice(x, 0, n);
}

/* to_map(msg, kind, plan, version) -> dict or None
 *
 * fdi.wire.codec._to_map of msg for the plan of its kind, (attribute, wire key, spec
 * code, optional) per field: the same map, where every value is plainly one the Python
 * encoder writes the same way (exact ints, floats, float64 / int64 / bool arrays, lists
 * of exact floats or ints, dict info); None otherwise, and the Python encoder decides.
 */
static PyObject *to_map(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "to_map takes 4 arguments");
        return NULL;
    }
    PyObject *msg = args[0], *kind = args[1], *plan = args[2], *version = args[3];
    if (!PyTuple_CheckExact(plan)) {
        PyErr_SetString(PyExc_TypeError, "plan: need a tuple");
        return NULL;
    }
    PyObject *out = PyDict_New();
    if (out == NULL || PyDict_SetItemString(out, "v", version) < 0 ||
        PyDict_SetItemString(out, "type", kind) < 0) {
        Py_XDECREF(out);
        return NULL;
    }
    const Py_ssize_t F = PyTuple_GET_SIZE(plan);
    for (Py_ssize_t i = 0; i < F; i++) {
        PyObject *f = PyTuple_GET_ITEM(plan, i);
        if (!PyTuple_CheckExact(f) || PyTuple_GET_SIZE(f) != 4) {
            Py_DECREF(out);
            PyErr_SetString(PyExc_TypeError, "plan: need (attribute, key, spec, optional)");
            return NULL;
        }
        const long spec = PyLong_AsLong(PyTuple_GET_ITEM(f, 2));
        const int optional = PyObject_IsTrue(PyTuple_GET_ITEM(f, 3));
        PyObject *x = PyObject_GetAttr(msg, PyTuple_GET_ITEM(f, 0));
        if (x == NULL || PyErr_Occurred() || optional < 0) {
            Py_XDECREF(x);
            Py_DECREF(out);
            return NULL;
        }
        PyObject *val = NULL;
        if (x == Py_None && optional) {
            Py_DECREF(x);
            continue;
        }
        if (spec == S_COUNT || spec == S_ID || spec == S_TICK_REF) {
            val = PyLong_CheckExact(x) ? Py_NewRef(x) : NULL;
        } else if (spec == S_FLOAT) {
            if (PyFloat_Check(x) && isfinite(PyFloat_AS_DOUBLE(x))) {
                val = PyFloat_FromDouble(PyFloat_AS_DOUBLE(x));
            }
        } else if (spec == S_INFO) {
            val = PyDict_CheckExact(x) ? PyDict_Copy(x) : NULL;
        } else if (spec == S_VEC2 || spec == S_MAT2 || spec == S_FLOATS || spec == S_IDS ||
                   spec == S_COUNTS || spec == S_BOOLS) {
            const int k = (spec == S_IDS || spec == S_COUNTS) ? 0 : spec == S_BOOLS ? 2 : 1;
            /* The encoder writes [] for any empty array, whatever its dtype. */
            if (PyList_CheckExact(x)) {
                val = PyList_GET_SIZE(x) == 0 ? PyList_New(0)
                      : k == 2                ? NULL
                                              : list_of_list(x, k);
            } else if (PyObject_CheckBuffer(x)) {
                Py_buffer v;
                if (PyObject_GetBuffer(x, &v, PyBUF_RECORDS_RO) == 0) {
                    if (v.len == 0) {
                        val = v.ndim >= 1 && v.shape[0] == 0 ? PyList_New(0) : NULL;
                    } else {
                        val = list_of_buffer(&v, k);
                    }
                    PyBuffer_Release(&v);
                } else {
                    PyErr_Clear();
                }
            }
        }
        Py_DECREF(x);
        if (val == NULL) {
            Py_DECREF(out);
            if (PyErr_Occurred()) {
                return NULL;
            }
            Py_RETURN_NONE;
        }
        const int bad = PyDict_SetItem(out, PyTuple_GET_ITEM(f, 1), val) < 0;
        Py_DECREF(val);
        if (bad) {
            Py_DECREF(out);
            return NULL;
        }
    }
    return out;
}

/* ------------------------------------------------------------------ raw payloads
 *
 * sense_raw and rx_raw read the payload's bytes themselves rather than the maps msgpack
 * makes of them, for the two messages an agent reads every tick. They accept only the
 * plain msgpack the encoders write (maps and arrays of any length form, str keys, ints
 * in any int form, floats as float64, booleans), every field of the schema once and no
 * other, and every rule of the decoder and of the key's id; anything else declines. */

typedef struct {
    const unsigned char *p, *end;
} rd_t;

static int rd_be(rd_t *r, int n, uint64_t *v) {
    if (r->end - r->p < n) {
        return 0;
    }
    uint64_t x = 0;
    for (int i = 0; i < n; i++) {
        x = (x << 8) | r->p[i];
    }
    r->p += n;
    *v = x;
    return 1;
}

/* A msgpack int in [lo, hi] into *out. */
static int rd_int(rd_t *r, long long lo, long long hi, long long *out) {
    if (r->p >= r->end) {
        return 0;
    }
    const unsigned b = *r->p++;
    long long v;
    uint64_t x;
    if (b <= 0x7f) {
        v = (long long)b;
    } else if (b >= 0xe0) {
        v = (long long)(int8_t)b;
    } else {
        static const int width[8] = {1, 2, 4, 8, 1, 2, 4, 8};
        if (b < 0xcc || b > 0xd3 || !rd_be(r, width[b - 0xcc], &x)) {
            return 0;
        }
        switch (b) {
        case 0xcf:
            if (x > (uint64_t)INT64_MAX) {
                return 0;
            }
            v = (long long)x;
            break;
        case 0xd0:
            v = (int8_t)x;
            break;
        case 0xd1:
            v = (int16_t)x;
            break;
        case 0xd2:
            v = (int32_t)x;
            break;
        case 0xd3:
            v = (long long)(int64_t)x;
            break;
        default:
            v = (long long)x;
        }
    }
    if (v < lo || v > hi) {
        return 0;
    }
    *out = v;
    return 1;
}

/* A finite float64. */
static int rd_float(rd_t *r, double *d) {
    uint64_t x;
    if (r->p >= r->end || *r->p != 0xcb) {
        return 0;
    }
    r->p++;
    if (!rd_be(r, 8, &x)) {
        return 0;
    }
    memcpy(d, &x, sizeof *d);
    return isfinite(*d);
}

static int rd_bool(rd_t *r, char *b) {
    if (r->p >= r->end || (*r->p != 0xc2 && *r->p != 0xc3)) {
        return 0;
    }
    *b = *r->p++ == 0xc3;
    return 1;
}

/* A container's length: arrays (base 0x90, 0xdc, 0xdd) or maps (0x80, 0xde, 0xdf); no
 * more elements than bytes left. */
static int rd_len(rd_t *r, unsigned fix, unsigned c16, Py_ssize_t *n) {
    if (r->p >= r->end) {
        return 0;
    }
    const unsigned b = *r->p++;
    uint64_t x;
    if ((b & 0xf0) == fix) {
        x = b & 0x0f;
    } else if (b == c16 || b == c16 + 1) {
        if (!rd_be(r, b == c16 ? 2 : 4, &x)) {
            return 0;
        }
    } else {
        return 0;
    }
    if (x > (uint64_t)(r->end - r->p)) {
        return 0;
    }
    *n = (Py_ssize_t)x;
    return 1;
}

static int rd_array(rd_t *r, Py_ssize_t *n) { return rd_len(r, 0x90, 0xdc, n); }

static int rd_map(rd_t *r, Py_ssize_t *n) { return rd_len(r, 0x80, 0xde, n); }

/* A str (fixstr, str 8/16/32): its bytes, not copied. */
static int rd_str(rd_t *r, const char **s, Py_ssize_t *n) {
    if (r->p >= r->end) {
        return 0;
    }
    const unsigned b = *r->p++;
    uint64_t x;
    if ((b & 0xe0) == 0xa0) {
        x = b & 0x1f;
    } else if (b >= 0xd9 && b <= 0xdb) {
        if (!rd_be(r, 1 << (b - 0xd9), &x)) {
            return 0;
        }
    } else {
        return 0;
    }
    if (x > (uint64_t)(r->end - r->p)) {
        return 0;
    }
    *s = (const char *)r->p;
    *n = (Py_ssize_t)x;
    r->p += x;
    return 1;
}

/* The index of the str key read in names (NULL-terminated), or -1. */
static int rd_key(rd_t *r, const char *const *names) {
    const char *s;
    Py_ssize_t n;
    if (!rd_str(r, &s, &n)) {
        return -1;
    }
    for (int i = 0; names[i] != NULL; i++) {
        if ((Py_ssize_t)strlen(names[i]) == n && memcmp(names[i], s, (size_t)n) == 0) {
            return i;
        }
    }
    return -1;
}

/* The str value want. */
static int rd_is(rd_t *r, const char *want) {
    const char *s;
    Py_ssize_t n;
    return rd_str(r, &s, &n) && (Py_ssize_t)strlen(want) == n &&
           memcmp(want, s, (size_t)n) == 0;
}

/* [x, y] of finite float64s into xy. */
static int rd_pair(rd_t *r, double *xy) {
    Py_ssize_t n;
    return rd_array(r, &n) && n == 2 && rd_float(r, &xy[0]) && rd_float(r, &xy[1]);
}

/* An array of pairs appended to o; its length into *m. */
static int rd_pairs(rd_t *r, out_t *o, Py_ssize_t *m, int *err) {
    if (!rd_array(r, m)) {
        return 0;
    }
    for (Py_ssize_t i = 0; i < *m; i++) {
        double xy[2];
        if (!rd_pair(r, xy)) {
            return 0;
        }
        if (put(o, xy, sizeof xy) < 0) {
            *err = 1;
            return 0;
        }
    }
    return 1;
}

/* An array of finite float64s appended to o (with lo_zero, none negative). */
static int rd_floats(rd_t *r, out_t *o, Py_ssize_t *m, int lo_zero, int *err) {
    if (!rd_array(r, m)) {
        return 0;
    }
    for (Py_ssize_t i = 0; i < *m; i++) {
        double d;
        if (!rd_float(r, &d) || (lo_zero && d < 0)) {
            return 0;
        }
        if (put(o, &d, sizeof d) < 0) {
            *err = 1;
            return 0;
        }
    }
    return 1;
}

/* Strictly increasing ids in [0, id_limit), none equal to self_id, appended as intp. */
static int rd_ids(rd_t *r, out_t *o, Py_ssize_t *m, long long id_limit, long long self_id,
                  int *err) {
    if (!rd_array(r, m)) {
        return 0;
    }
    long long last = -1;
    for (Py_ssize_t i = 0; i < *m; i++) {
        long long id;
        if (!rd_int(r, 0, id_limit - 1, &id) || id <= last || id == self_id) {
            return 0;
        }
        last = id;
        const Py_ssize_t id_p = (Py_ssize_t)id;
        if (put(o, &id_p, sizeof id_p) < 0) {
            *err = 1;
            return 0;
        }
    }
    return 1;
}

static int parse_args(PyObject *const *args, Py_ssize_t nargs, Py_ssize_t want,
                      const char *name, Py_buffer *buf, long long *ints) {
    if (nargs != want) {
        PyErr_Format(PyExc_TypeError, "%s takes %zd arguments", name, want);
        return -1;
    }
    for (Py_ssize_t i = 1; i < want; i++) {
        ints[i - 1] = PyLong_AsLongLong(args[i]);
    }
    if (PyErr_Occurred()) {
        return -1;
    }
    if (!PyBytes_CheckExact(args[0])) {
        return 0;
    }
    return PyObject_GetBuffer(args[0], buf, PyBUF_SIMPLE) < 0 ? -1 : 1;
}

/* A bytearray of the parts one after the other (NULL ends the list early). */
static PyObject *joined(out_t *const *parts, int n) {
    Py_ssize_t len = 0;
    for (int k = 0; k < n && parts[k]; k++) {
        len += parts[k]->len;
    }
    PyObject *ba = PyByteArray_FromStringAndSize(NULL, len);
    if (ba == NULL) {
        return NULL;
    }
    char *dst = PyByteArray_AS_STRING(ba);
    for (int k = 0; k < n && parts[k]; k++) {
        if (parts[k]->len) {
            memcpy(dst, parts[k]->data, (size_t)parts[k]->len);
        }
        dst += parts[k]->len;
    }
    return ba;
}

/* A tuple of the n new references items (stolen); NULL if any is NULL. */
static PyObject *tuple_of(PyObject **items, int n) {
    int bad = 0;
    for (int k = 0; k < n; k++) {
        bad |= items[k] == NULL;
    }
    PyObject *t = bad ? NULL : PyTuple_New(n);
    for (int k = 0; k < n; k++) {
        if (t != NULL) {
            PyTuple_SET_ITEM(t, k, items[k]);
        } else {
            Py_XDECREF(items[k]);
        }
    }
    return t;
}

/* A reader's start: its payload into buf and its int arguments into a; returns from
 * the reader with NULL on an error and None where the payload is not bytes. */
#define READER_ARGS(nargs_, want, name, buf, a)                                        \
    do {                                                                               \
        const int got_ = parse_args(args, (nargs_), (want), (name), &(buf), (a));      \
        if (got_ < 0) {                                                                \
            return NULL;                                                               \
        }                                                                              \
        if (got_ == 0) {                                                               \
            Py_RETURN_NONE;                                                            \
        }                                                                              \
    } while (0)

/* What a reader returns: NULL on an error (err), None where it declined (!ok), else
 * result (stolen). */
static PyObject *verdict(PyObject *result, int ok, int err) {
    if (err) {
        Py_XDECREF(result);
        if (!PyErr_Occurred()) {
            PyErr_NoMemory();
        }
        return NULL;
    }
    if (!ok) {
        Py_XDECREF(result);
        Py_RETURN_NONE;
    }
    return result;
}

static const char *const SENSE_KEYS[] = {
    "v",           "type",     "robot",    "tick",    "t",       "own_p",  "own_v", "target",
    "range_m",     "bearing_rad", "leader_p", "leader_v", "rx_tick", "applied", NULL};

/* sense_raw(payload, robot, id_limit, version) -> tuple or None
 *
 * A sense payload of robot ``robot`` as fdi.wire.codec's decoder and its rules take it,
 * its fields in any order: (tick, t, rx_tick or None, applied or None, float64 bytes of
 * own_p, own_v, leader_p, leader_v, range_m then bearing_rad, intp bytes of target).
 * None where anything does not plainly hold (then the Python decoder decides).
 */
static PyObject *sense_raw(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    Py_buffer buf;
    long long a[3];
    READER_ARGS(nargs, 4, "sense_raw", buf, a);
    const long long robot = a[0], id_limit = a[1], version = a[2];
    rd_t r = {buf.buf, (const unsigned char *)buf.buf + buf.len};
    out_t fixed = {0}, rng = {0}, brg = {0}, tgt = {0};
    double pairs[8], t = 0;
    long long ver, id, tick = 0, rx_tick = 0, applied = 0;
    Py_ssize_t F, m[3] = {0, 0, 0};
    unsigned seen = 0;
    int err = 0, ok = rd_map(&r, &F);
    for (Py_ssize_t f = 0; ok && f < F; f++) {
        const int key = rd_key(&r, SENSE_KEYS);
        if (key < 0 || (seen & (1u << key))) {
            ok = 0;
            break;
        }
        seen |= 1u << key;
        switch (key) {
        case 0:
            ok = rd_int(&r, version, version, &ver);
            break;
        case 1:
            ok = rd_is(&r, "sense");
            break;
        case 2:
            ok = rd_int(&r, 0, id_limit - 1, &id) && id == robot;
            break;
        case 3:
            ok = rd_int(&r, 0, INT64_MAX, &tick);
            break;
        case 4:
            ok = rd_float(&r, &t);
            break;
        case 5:
        case 6:
            ok = rd_pair(&r, &pairs[2 * (key - 5)]);
            break;
        case 7:
            ok = rd_ids(&r, &tgt, &m[0], id_limit, robot, &err);
            break;
        case 8:
            ok = rd_floats(&r, &rng, &m[1], 1, &err);
            break;
        case 9:
            ok = rd_floats(&r, &brg, &m[2], 0, &err);
            break;
        case 10:
        case 11:
            ok = rd_pair(&r, &pairs[4 + 2 * (key - 10)]);
            break;
        case 12:
            ok = rd_int(&r, 0, INT64_MAX, &rx_tick);
            break;
        default:
            ok = rd_int(&r, -1, INT64_MAX, &applied);
        }
    }
    const unsigned required = (1u << 12) - 1, has_rx = 1u << 12, has_applied = 1u << 13;
    ok = ok && !err && r.p == r.end && (seen & required) == required && m[0] == m[1] &&
         m[1] == m[2] && (!(seen & has_applied) || applied < tick);
    PyObject *result = NULL;
    if (ok && put(&fixed, pairs, sizeof pairs) < 0) {
        err = 1;
    }
    if (ok && !err) {
        out_t *const floats[3] = {&fixed, &rng, &brg};
        PyObject *items[6] = {
            PyLong_FromLongLong(tick),
            PyFloat_FromDouble(t),
            (seen & has_rx) ? PyLong_FromLongLong(rx_tick) : Py_NewRef(Py_None),
            (seen & has_applied) ? PyLong_FromLongLong(applied) : Py_NewRef(Py_None),
            joined(floats, 3),
            bytes_of(tgt.data, tgt.len),
        };
        result = tuple_of(items, 6);
        err = result == NULL;
    }
    PyMem_Free(fixed.data);
    PyMem_Free(rng.data);
    PyMem_Free(brg.data);
    PyMem_Free(tgt.data);
    PyBuffer_Release(&buf);
    return verdict(result, ok, err);
}

static const char *const TX_KEYS[] = {"v",   "type",  "src",   "seq",     "tick",
                                      "p",   "vel",   "nbr",   "nbr_p",   "nbr_v",
                                      "flagged", "applied", "hops", NULL};

/* The columns rx_raw gathers, packet after packet. */
typedef struct {
    out_t scal[4], states[2], owner, ids, table[2], flags, hops;
    int any_hops;
} tx_cols_t;

static void cols_free(tx_cols_t *c) {
    out_t *all[12] = {&c->scal[0], &c->scal[1], &c->scal[2],  &c->scal[3],
                      &c->states[0], &c->states[1], &c->owner, &c->ids,
                      &c->table[0], &c->table[1], &c->flags, &c->hops};
    for (int k = 0; k < 12; k++) {
        PyMem_Free(all[k]->data);
    }
}

/* The tx map of packet e, its fields in the encoder's order, appended to c. */
static int rd_tx(rd_t *r, Py_ssize_t e, long long id_limit, long long version,
                 long long max_hops, tx_cols_t *c, int *err) {
    Py_ssize_t F, m, m2;
    long long ver, src, seq, tick, applied;
    double xy[2][2];
    if (!rd_map(r, &F) || F < 11 || F > 13 || rd_key(r, TX_KEYS) != 0 ||
        !rd_int(r, version, version, &ver) || rd_key(r, TX_KEYS) != 1 || !rd_is(r, "tx") ||
        rd_key(r, TX_KEYS) != 2 || !rd_int(r, 0, id_limit - 1, &src) ||
        rd_key(r, TX_KEYS) != 3 || !rd_int(r, 0, INT64_MAX, &seq) ||
        rd_key(r, TX_KEYS) != 4 || !rd_int(r, 0, INT64_MAX, &tick) ||
        rd_key(r, TX_KEYS) != 5 || !rd_pair(r, xy[0]) || rd_key(r, TX_KEYS) != 6 ||
        !rd_pair(r, xy[1]) || rd_key(r, TX_KEYS) != 7) {
        return 0;
    }
    const Py_ssize_t row0 = c->flags.len;
    if (!rd_ids(r, &c->ids, &m, id_limit, src, err) || rd_key(r, TX_KEYS) != 8 ||
        !rd_pairs(r, &c->table[0], &m2, err) || m2 != m || rd_key(r, TX_KEYS) != 9 ||
        !rd_pairs(r, &c->table[1], &m2, err) || m2 != m || rd_key(r, TX_KEYS) != 10 ||
        !rd_array(r, &m2) || m2 != m) {
        return 0;
    }
    for (Py_ssize_t i = 0; i < m; i++) {
        char flag;
        const Py_ssize_t owner = e;
        if (!rd_bool(r, &flag)) {
            return 0;
        }
        if (put(&c->flags, &flag, 1) < 0 || put(&c->owner, &owner, sizeof owner) < 0) {
            *err = 1;
            return 0;
        }
    }
    applied = tick - 1;
    int has_hops = 0;
    for (Py_ssize_t f = 11, last = 10; f < F; f++) {
        const int key = rd_key(r, TX_KEYS);
        if (key <= last) {
            return 0; /* unknown, repeated or out of the encoder's order */
        }
        last = key;
        if (key == 11) {
            if (!rd_int(r, -1, tick - 1, &applied)) {
                return 0;
            }
            continue;
        }
        has_hops = c->any_hops = 1;
        if (!rd_array(r, &m2) || m2 != m) {
            return 0;
        }
        for (Py_ssize_t i = 0; i < m; i++) {
            long long hop;
            if (!rd_int(r, 0, max_hops, &hop) || (hop > 0 && !c->flags.data[row0 + i])) {
                return 0;
            }
            const int64_t hop64 = hop;
            if (put(&c->hops, &hop64, sizeof hop64) < 0) {
                *err = 1;
                return 0;
            }
        }
    }
    for (Py_ssize_t i = 0; !has_hops && i < m; i++) {
        const int64_t zero = 0;
        if (put(&c->hops, &zero, sizeof zero) < 0) {
            *err = 1;
            return 0;
        }
    }
    const int64_t s4[4] = {src, seq, tick, applied};
    for (int k = 0; k < 4; k++) {
        if (put(&c->scal[k], &s4[k], sizeof s4[k]) < 0) {
            *err = 1;
            return 0;
        }
    }
    if (put(&c->states[0], xy[0], sizeof xy[0]) < 0 ||
        put(&c->states[1], xy[1], sizeof xy[1]) < 0) {
        *err = 1;
        return 0;
    }
    return 1;
}

/* rx_raw(payload, dst, id_limit, version, max_hops) -> tuple or None
 *
 * An rx batch for robot ``dst`` of one or more tx packets, as fdi.wire.codec's decoder
 * and its rules take it, every map's fields in the encoders' order: (tick, packet count
 * P, int64 bytes of src, seq, tick and applied (4, P), float64 bytes of p then vel
 * (2P, 2), intp bytes of the table rows' owner packet and of nbr (M), float64 bytes of
 * nbr_p then nbr_v (2M, 2), bool bytes of flagged (M), int64 bytes of hops (M) or None
 * where no packet has hops). None where anything does not plainly hold.
 */
static PyObject *rx_raw(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    Py_buffer buf;
    long long a[4];
    READER_ARGS(nargs, 5, "rx_raw", buf, a);
    const long long dst = a[0], id_limit = a[1], version = a[2], max_hops = a[3];
    static const char *const RX_KEYS[] = {"v", "type", "dst", "tick", "packets", NULL};
    rd_t r = {buf.buf, (const unsigned char *)buf.buf + buf.len};
    tx_cols_t c;
    memset(&c, 0, sizeof c);
    long long ver, id, tick = 0;
    Py_ssize_t F, P = 0;
    int err = 0;
    int ok = rd_map(&r, &F) && F == 5 && rd_key(&r, RX_KEYS) == 0 &&
             rd_int(&r, version, version, &ver) && rd_key(&r, RX_KEYS) == 1 &&
             rd_is(&r, "rx") && rd_key(&r, RX_KEYS) == 2 && rd_int(&r, 0, id_limit - 1, &id) &&
             id == dst && rd_key(&r, RX_KEYS) == 3 && rd_int(&r, 0, INT64_MAX, &tick) &&
             rd_key(&r, RX_KEYS) == 4 && rd_array(&r, &P) && P > 0;
    for (Py_ssize_t e = 0; ok && e < P; e++) {
        ok = rd_tx(&r, e, id_limit, version, max_hops, &c, &err);
    }
    ok = ok && !err && r.p == r.end;
    PyObject *result = NULL;
    if (ok) {
        out_t *const ints[4] = {&c.scal[0], &c.scal[1], &c.scal[2], &c.scal[3]};
        out_t *const states[2] = {&c.states[0], &c.states[1]};
        out_t *const table[2] = {&c.table[0], &c.table[1]};
        PyObject *items[9] = {
            PyLong_FromLongLong(tick),
            PyLong_FromSsize_t(P),
            joined(ints, 4),
            joined(states, 2),
            bytes_of(c.owner.data, c.owner.len),
            bytes_of(c.ids.data, c.ids.len),
            joined(table, 2),
            bytes_of(c.flags.data, c.flags.len),
            c.any_hops ? bytes_of(c.hops.data, c.hops.len) : Py_NewRef(Py_None),
        };
        result = tuple_of(items, 9);
        err = result == NULL;
    }
    cols_free(&c);
    PyBuffer_Release(&buf);
    return verdict(result, ok, err);
}

/* ------------------------------------------------------------------ msgpack writer
 *
 * to_bytes writes what msgpack.packb(to_map(...), use_bin_type=True) writes: the
 * smallest form of every length and int (positive ints unsigned), floats as float64,
 * str as str 8/16/32 beyond fixstr. */

static int w_byte(out_t *o, unsigned char b) { return put(o, &b, 1); }

static int w_be(out_t *o, unsigned char head, uint64_t x, int n) {
    unsigned char b[9];
    b[0] = head;
    for (int i = 0; i < n; i++) {
        b[1 + i] = (unsigned char)(x >> (8 * (n - 1 - i)));
    }
    return put(o, b, 1 + n);
}

static int w_int(out_t *o, long long d) {
    if (d < -(1LL << 5)) {
        if (d < -(1LL << 15)) {
            return d < -(1LL << 31) ? w_be(o, 0xd3, (uint64_t)d, 8)
                                    : w_be(o, 0xd2, (uint64_t)(uint32_t)(int32_t)d, 4);
        }
        return d < -(1LL << 7) ? w_be(o, 0xd1, (uint64_t)(uint16_t)(int16_t)d, 2)
                               : w_be(o, 0xd0, (uint64_t)(uint8_t)(int8_t)d, 1);
    }
    if (d < (1LL << 7)) {
        return w_byte(o, (unsigned char)(int8_t)d);
    }
    if (d < (1LL << 16)) {
        return d < (1LL << 8) ? w_be(o, 0xcc, (uint64_t)d, 1) : w_be(o, 0xcd, (uint64_t)d, 2);
    }
    return d < (1LL << 32) ? w_be(o, 0xce, (uint64_t)d, 4) : w_be(o, 0xcf, (uint64_t)d, 8);
}

static int w_double(out_t *o, double d) {
    uint64_t x;
    memcpy(&x, &d, sizeof x);
    return w_be(o, 0xcb, x, 8);
}

static int w_len(out_t *o, Py_ssize_t n, unsigned fix, unsigned c16) {
    if (n < 16) {
        return w_byte(o, (unsigned char)(fix | (unsigned)n));
    }
    return n < 0x10000 ? w_be(o, (unsigned char)c16, (uint64_t)n, 2)
                       : w_be(o, (unsigned char)(c16 + 1), (uint64_t)n, 4);
}

static int w_str(out_t *o, const char *s, Py_ssize_t n) {
    int bad;
    if (n < 32) {
        bad = w_byte(o, (unsigned char)(0xa0 | (unsigned)n));
    } else if (n < 0x100) {
        bad = w_be(o, 0xd9, (uint64_t)n, 1);
    } else if (n < 0x10000) {
        bad = w_be(o, 0xda, (uint64_t)n, 2);
    } else {
        bad = w_be(o, 0xdb, (uint64_t)n, 4);
    }
    return bad < 0 ? -1 : put(o, s, n);
}

/* An exact str: 1 written, 0 declined, -1 error. */
static int w_pystr(out_t *o, PyObject *x) {
    if (!PyUnicode_CheckExact(x)) {
        return 0;
    }
    Py_ssize_t n;
    const char *s = PyUnicode_AsUTF8AndSize(x, &n);
    if (s == NULL) {
        PyErr_Clear();
        return 0;
    }
    return w_str(o, s, n) < 0 ? -1 : 1;
}

/* An exact int that fits an int64: 1 written, 0 declined, -1 error. */
static int w_pyint(out_t *o, PyObject *x) {
    if (!PyLong_CheckExact(x)) {
        return 0;
    }
    int overflow = 0;
    const long long d = PyLong_AsLongLongAndOverflow(x, &overflow);
    if (overflow || (d == -1 && PyErr_Occurred())) {
        PyErr_Clear();
        return 0;
    }
    return w_int(o, d) < 0 ? -1 : 1;
}

/* An info map of str keys and exact int, float, bool or str values. */
static int w_info(out_t *o, PyObject *x) {
    if (!PyDict_CheckExact(x) || w_len(o, PyDict_GET_SIZE(x), 0x80, 0xde) < 0) {
        return PyErr_Occurred() ? -1 : 0;
    }
    Py_ssize_t pos = 0;
    PyObject *k, *v;
    while (PyDict_Next(x, &pos, &k, &v)) {
        int got = w_pystr(o, k);
        if (got <= 0) {
            return got;
        }
        if (v == Py_True || v == Py_False) {
            got = w_byte(o, v == Py_True ? 0xc3 : 0xc2) < 0 ? -1 : 1;
        } else if (PyFloat_CheckExact(v)) {
            got = w_double(o, PyFloat_AS_DOUBLE(v)) < 0 ? -1 : 1;
        } else if (PyLong_CheckExact(v)) {
            got = w_pyint(o, v);
        } else {
            got = w_pystr(o, v);
        }
        if (got <= 0) {
            return got;
        }
    }
    return 1;
}

/* A list of exact floats (kind 1, finite) or exact ints (kind 0). */
static int w_list(out_t *o, PyObject *x, int kind) {
    const Py_ssize_t n = PyList_GET_SIZE(x);
    if (w_len(o, n, 0x90, 0xdc) < 0) {
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *e = PyList_GET_ITEM(x, i);
        int got;
        if (kind == 1) {
            got = PyFloat_CheckExact(e) && isfinite(PyFloat_AS_DOUBLE(e))
                      ? (w_double(o, PyFloat_AS_DOUBLE(e)) < 0 ? -1 : 1)
                      : 0;
        } else {
            got = w_pyint(o, e);
        }
        if (got <= 0) {
            return got;
        }
    }
    return 1;
}

/* A 1-D or 2-D float64 (kind 1), int64 (0) or bool (2) buffer as nested lists. */
static int w_buffer(out_t *o, Py_buffer *v, int kind) {
    const char *f = v->format ? v->format : "B";
    if (f[0] == '<' || f[0] == '=' || f[0] == '@') {
        f++;
    }
    const int is_float = strcmp(f, "d") == 0;
    const int is_int = (strcmp(f, "l") == 0 || strcmp(f, "q") == 0) && v->itemsize == 8;
    const int is_bool = strcmp(f, "?") == 0 && v->itemsize == 1;
    if ((kind == 1 && !is_float) || (kind == 0 && !is_int) || (kind == 2 && !is_bool) ||
        v->ndim < 1 || v->ndim > 2) {
        return 0;
    }
    const Py_ssize_t rows = v->shape[0], cols = v->ndim == 2 ? v->shape[1] : 1;
    if (w_len(o, rows, 0x90, 0xdc) < 0) {
        return -1;
    }
    for (Py_ssize_t i = 0; i < rows; i++) {
        if (v->ndim == 2 && w_len(o, cols, 0x90, 0xdc) < 0) {
            return -1;
        }
        for (Py_ssize_t j = 0; j < cols; j++) {
            const char *at = (const char *)v->buf + i * v->strides[0] +
                             (v->ndim == 2 ? j * v->strides[1] : 0);
            int bad;
            if (is_float) {
                double d;
                memcpy(&d, at, sizeof d);
                if (!isfinite(d)) {
                    return 0;
                }
                bad = w_double(o, d) < 0;
            } else if (is_int) {
                int64_t d;
                memcpy(&d, at, sizeof d);
                bad = w_int(o, d) < 0;
            } else {
                bad = w_byte(o, *at != 0 ? 0xc3 : 0xc2) < 0;
            }
            if (bad) {
                return -1;
            }
        }
    }
    return 1;
}

/* One field's value as to_map takes it: 1 written, 0 declined, -1 error. */
static int w_field(out_t *o, PyObject *x, long spec) {
    if (spec == S_COUNT || spec == S_ID || spec == S_TICK_REF) {
        return w_pyint(o, x);
    }
    if (spec == S_FLOAT) {
        if (PyFloat_Check(x) && isfinite(PyFloat_AS_DOUBLE(x))) {
            return w_double(o, PyFloat_AS_DOUBLE(x)) < 0 ? -1 : 1;
        }
        return 0;
    }
    if (spec == S_INFO) {
        return w_info(o, x);
    }
    if (spec != S_VEC2 && spec != S_MAT2 && spec != S_FLOATS && spec != S_IDS &&
        spec != S_COUNTS && spec != S_BOOLS) {
        return 0;
    }
    const int k = (spec == S_IDS || spec == S_COUNTS) ? 0 : spec == S_BOOLS ? 2 : 1;
    /* The encoder writes [] for any empty array, whatever its dtype. */
    if (PyList_CheckExact(x)) {
        if (PyList_GET_SIZE(x) == 0) {
            return w_byte(o, 0x90) < 0 ? -1 : 1;
        }
        return k == 2 ? 0 : w_list(o, x, k);
    }
    if (!PyObject_CheckBuffer(x)) {
        return 0;
    }
    Py_buffer v;
    if (PyObject_GetBuffer(x, &v, PyBUF_RECORDS_RO) != 0) {
        PyErr_Clear();
        return 0;
    }
    int got;
    if (v.len == 0) {
        got = v.ndim >= 1 && v.shape[0] == 0 ? (w_byte(o, 0x90) < 0 ? -1 : 1) : 0;
    } else {
        got = w_buffer(o, &v, k);
    }
    PyBuffer_Release(&v);
    return got;
}

/* to_bytes(msg, kind, plan, version) -> bytes or None
 *
 * msgpack.packb(to_map(msg, kind, plan, version), use_bin_type=True), written at once:
 * the same bytes, or None where to_map would decline or a value is one this writer does
 * not write (an int beyond int64, an info value other than an int, float, bool or str).
 */
static PyObject *to_bytes(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "to_bytes takes 4 arguments");
        return NULL;
    }
    PyObject *msg = args[0], *kind = args[1], *plan = args[2], *version = args[3];
    if (!PyTuple_CheckExact(plan) || PyTuple_GET_SIZE(plan) > 32) {
        PyErr_SetString(PyExc_TypeError, "plan: need a tuple of at most 32 fields");
        return NULL;
    }
    const Py_ssize_t F = PyTuple_GET_SIZE(plan);
    PyObject *vals[32];
    long specs[32];
    Py_ssize_t present = 0, got_vals = 0;
    int err = 0, ok = 1;
    for (Py_ssize_t i = 0; i < F; i++) {
        PyObject *f = PyTuple_GET_ITEM(plan, i);
        if (!PyTuple_CheckExact(f) || PyTuple_GET_SIZE(f) != 4) {
            PyErr_SetString(PyExc_TypeError, "plan: need (attribute, key, spec, optional)");
            err = 1;
            break;
        }
        specs[i] = PyLong_AsLong(PyTuple_GET_ITEM(f, 2));
        const int optional = PyObject_IsTrue(PyTuple_GET_ITEM(f, 3));
        vals[i] = PyObject_GetAttr(msg, PyTuple_GET_ITEM(f, 0));
        got_vals = i + 1;
        if (vals[i] == NULL || PyErr_Occurred() || optional < 0) {
            err = 1;
            break;
        }
        if (vals[i] == Py_None && optional) {
            Py_CLEAR(vals[i]);
        } else {
            present++;
        }
    }
    out_t o = {0};
    if (!err) {
        const int head = w_len(&o, 2 + present, 0x80, 0xde) < 0 || w_str(&o, "v", 1) < 0;
        int got = head ? -1 : w_pyint(&o, version);
        if (got > 0) {
            got = w_str(&o, "type", 4) < 0 ? -1 : w_pystr(&o, kind);
        }
        for (Py_ssize_t i = 0; got > 0 && i < F; i++) {
            if (vals[i] == NULL) {
                continue;
            }
            got = w_pystr(&o, PyTuple_GET_ITEM(PyTuple_GET_ITEM(plan, i), 1));
            if (got > 0) {
                got = w_field(&o, vals[i], specs[i]);
            }
        }
        err = got < 0;
        ok = got > 0;
    }
    for (Py_ssize_t i = 0; i < got_vals; i++) {
        Py_XDECREF(vals[i]);
    }
    PyObject *result = NULL;
    if (!err && ok) {
        result = PyBytes_FromStringAndSize(o.data, o.len);
        err = result == NULL;
    }
    PyMem_Free(o.data);
    return verdict(result, ok, err);
}

/* tx_raw(payload, src, id_limit, version, max_hops) -> (seq, tick) or None
 *
 * A tx payload of robot ``src`` checked as rx_raw checks each of its packets (the relay
 * forwards the bytes and needs only these two). None where anything does not plainly
 * hold.
 */
static PyObject *tx_raw(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    Py_buffer buf;
    long long a[4];
    READER_ARGS(nargs, 5, "tx_raw", buf, a);
    rd_t r = {buf.buf, (const unsigned char *)buf.buf + buf.len};
    tx_cols_t c;
    memset(&c, 0, sizeof c);
    int err = 0;
    const int ok = rd_tx(&r, 0, a[1], a[2], a[3], &c, &err) && !err && r.p == r.end &&
                   ((const int64_t *)c.scal[0].data)[0] == a[0];
    PyObject *result = NULL;
    if (ok) {
        result = Py_BuildValue("LL", (long long)((const int64_t *)c.scal[1].data)[0],
                               (long long)((const int64_t *)c.scal[2].data)[0]);
        err = result == NULL;
    }
    cols_free(&c);
    PyBuffer_Release(&buf);
    return verdict(result, ok, err);
}

/* cmd_raw(payload, robot, id_limit, version) -> (tick, u_x, u_y) or None
 *
 * A cmd payload of robot ``robot``, its fields in the encoder's order (v, type, robot,
 * tick, u). None where anything does not plainly hold.
 */
static PyObject *cmd_raw(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    Py_buffer buf;
    long long a[3];
    READER_ARGS(nargs, 4, "cmd_raw", buf, a);
    static const char *const CMD_KEYS[] = {"v", "type", "robot", "tick", "u", NULL};
    rd_t r = {buf.buf, (const unsigned char *)buf.buf + buf.len};
    long long ver, id, tick = 0;
    double u[2];
    Py_ssize_t F;
    const int ok = rd_map(&r, &F) && F == 5 && rd_key(&r, CMD_KEYS) == 0 &&
                   rd_int(&r, a[2], a[2], &ver) && rd_key(&r, CMD_KEYS) == 1 &&
                   rd_is(&r, "cmd") && rd_key(&r, CMD_KEYS) == 2 &&
                   rd_int(&r, 0, a[1] - 1, &id) && id == a[0] && rd_key(&r, CMD_KEYS) == 3 &&
                   rd_int(&r, 0, INT64_MAX, &tick) && rd_key(&r, CMD_KEYS) == 4 &&
                   rd_pair(&r, u) && r.p == r.end;
    PyBuffer_Release(&buf);
    if (!ok) {
        Py_RETURN_NONE;
    }
    return Py_BuildValue("Ldd", tick, u[0], u[1]);
}

/* An info map (its header read: n entries) into a new dict, as codec._info takes it:
 * ASCII str keys and values of at most max_str bytes, values None, bools, int64 ints,
 * finite float64s or strs; NULL with *err clear to decline. */
static PyObject *rd_info(rd_t *r, Py_ssize_t n, long long max_str, int *err) {
    PyObject *d = PyDict_New();
    if (d == NULL) {
        *err = 1;
        return NULL;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        const char *s;
        Py_ssize_t len;
        if (!rd_str(r, &s, &len) || len > max_str) {
            Py_DECREF(d);
            return NULL;
        }
        for (Py_ssize_t c = 0; c < len; c++) {
            if ((unsigned char)s[c] >= 0x80) {
                Py_DECREF(d);
                return NULL;
            }
        }
        PyObject *key = PyUnicode_FromStringAndSize(s, len), *val = NULL;
        long long v;
        double x;
        char b;
        if (key != NULL && r->p < r->end) {
            const unsigned head = *r->p;
            if (head == 0xc0) {
                r->p++;
                val = Py_NewRef(Py_None);
            } else if (rd_bool(r, &b)) {
                val = PyBool_FromLong(b);
            } else if (head == 0xcb) {
                val = rd_float(r, &x) ? PyFloat_FromDouble(x) : NULL;
            } else if ((head & 0xe0) == 0xa0 || (head >= 0xd9 && head <= 0xdb)) {
                if (rd_str(r, &s, &len) && len <= max_str) {
                    int ascii = 1;
                    for (Py_ssize_t c = 0; c < len; c++) {
                        ascii &= (unsigned char)s[c] < 0x80;
                    }
                    val = ascii ? PyUnicode_FromStringAndSize(s, len) : NULL;
                }
            } else if (rd_int(r, INT64_MIN, INT64_MAX, &v)) {
                val = PyLong_FromLongLong(v);
            }
        }
        /* A repeated key: the last value, as msgpack's unpacking gives. */
        const int bad = key == NULL || val == NULL || PyDict_SetItem(d, key, val) < 0;
        Py_XDECREF(key);
        Py_XDECREF(val);
        if (bad) {
            Py_DECREF(d);
            if (PyErr_Occurred()) {
                PyErr_Clear();
            }
            return NULL;
        }
    }
    return d;
}

static const char *const DIAG_KEYS[] = {"v",       "type",     "robot",    "tick",
                                        "alarms",  "nbr",      "mode",     "plr",
                                        "j_packet", "j_sensor", "rejected", NULL};

/* diag_raw(payload, robot, id_limit, version, max_info, max_str, j_invalid) -> tuple
 * or None
 *
 * A diag payload of robot ``robot``, its fields in the encoder's order, as
 * fdi.wire.codec's decoder and its rules take it: (tick, intp bytes of alarms and of
 * nbr, int64 bytes of mode, float64 bytes of plr, j_packet then j_sensor, the rejected
 * map or None). None where anything does not plainly hold.
 */
static PyObject *diag_raw(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "diag_raw takes 7 arguments");
        return NULL;
    }
    const double j_invalid = PyFloat_AsDouble(args[6]);
    Py_buffer buf;
    long long a[5];
    if (PyErr_Occurred()) {
        return NULL;
    }
    READER_ARGS(6, 6, "diag_raw", buf, a);
    const long long robot = a[0], id_limit = a[1], version = a[2], max_info = a[3],
                    max_str = a[4];
    rd_t r = {buf.buf, (const unsigned char *)buf.buf + buf.len};
    out_t alarms = {0}, nbr = {0}, mode = {0}, js = {0};
    long long ver, id, tick = 0;
    Py_ssize_t F, k, m = 0, m2, n_info;
    int err = 0;
    int ok = rd_map(&r, &F) && (F == 10 || F == 11) && rd_key(&r, DIAG_KEYS) == 0 &&
             rd_int(&r, version, version, &ver) && rd_key(&r, DIAG_KEYS) == 1 &&
             rd_is(&r, "diag") && rd_key(&r, DIAG_KEYS) == 2 &&
             rd_int(&r, 0, id_limit - 1, &id) && id == robot && rd_key(&r, DIAG_KEYS) == 3 &&
             rd_int(&r, 0, INT64_MAX, &tick) && rd_key(&r, DIAG_KEYS) == 4 &&
             rd_array(&r, &k);
    for (Py_ssize_t i = 0; ok && i < k; i++) {
        long long v;
        ok = rd_int(&r, 0, id_limit - 1, &v);
        if (ok) {
            const Py_ssize_t id_p = (Py_ssize_t)v;
            err = put(&alarms, &id_p, sizeof id_p) < 0;
            ok = !err;
        }
    }
    ok = ok && rd_key(&r, DIAG_KEYS) == 5 && rd_array(&r, &m);
    for (Py_ssize_t i = 0; ok && i < m; i++) {
        long long v;
        ok = rd_int(&r, 0, id_limit - 1, &v);
        if (ok) {
            const Py_ssize_t id_p = (Py_ssize_t)v;
            err = put(&nbr, &id_p, sizeof id_p) < 0;
            ok = !err;
        }
    }
    ok = ok && rd_key(&r, DIAG_KEYS) == 6 && rd_array(&r, &m2) && m2 == m;
    for (Py_ssize_t i = 0; ok && i < m; i++) {
        long long v;
        ok = rd_int(&r, 0, 1, &v);
        if (ok) {
            const int64_t v64 = v;
            err = put(&mode, &v64, sizeof v64) < 0;
            ok = !err;
        }
    }
    for (int f = 7; ok && f <= 9; f++) {
        ok = rd_key(&r, DIAG_KEYS) == f && rd_array(&r, &m2) && m2 == m;
        for (Py_ssize_t i = 0; ok && i < m; i++) {
            double x;
            ok = rd_float(&r, &x) && (x == j_invalid || (x >= 0 && (f != 7 || x <= 1)));
            if (ok) {
                err = put(&js, &x, sizeof x) < 0;
                ok = !err;
            }
        }
    }
    PyObject *info = NULL;
    if (ok && F == 11) {
        ok = rd_key(&r, DIAG_KEYS) == 10 && rd_map(&r, &n_info) && n_info <= max_info;
        if (ok) {
            info = rd_info(&r, n_info, max_str, &err);
            ok = info != NULL;
        }
    }
    ok = ok && !err && r.p == r.end;
    PyObject *result = NULL;
    if (ok) {
        PyObject *items[6] = {
            PyLong_FromLongLong(tick),   bytes_of(alarms.data, alarms.len),
            bytes_of(nbr.data, nbr.len), bytes_of(mode.data, mode.len),
            bytes_of(js.data, js.len),   info != NULL ? Py_NewRef(info) : Py_NewRef(Py_None),
        };
        result = tuple_of(items, 6);
        err = result == NULL;
    }
    Py_XDECREF(info);
    PyMem_Free(alarms.data);
    PyMem_Free(nbr.data);
    PyMem_Free(mode.data);
    PyMem_Free(js.data);
    PyBuffer_Release(&buf);
    return verdict(result, ok, err);
}

static PyMethodDef methods[] = {
    {"tx_batch", (PyCFunction)(void (*)(void))tx_batch, METH_FASTCALL,
     "tx_batch(objs, id_limit, version, max_hops): the columns of valid tx maps, or None."},
    {"from_map", (PyCFunction)(void (*)(void))from_map, METH_FASTCALL,
     "from_map(obj, kind, fields, id_limit, version): the fields of a valid map, or None."},
    {"to_map", (PyCFunction)(void (*)(void))to_map, METH_FASTCALL,
     "to_map(msg, kind, plan, version): the map the encoder writes for msg, or None."},
    {"to_bytes", (PyCFunction)(void (*)(void))to_bytes, METH_FASTCALL,
     "to_bytes(msg, kind, plan, version): the payload the encoder writes for msg, or "
     "None."},
    {"sense_raw", (PyCFunction)(void (*)(void))sense_raw, METH_FASTCALL,
     "sense_raw(payload, robot, id_limit, version): a valid sense payload's fields, or "
     "None."},
    {"rx_raw", (PyCFunction)(void (*)(void))rx_raw, METH_FASTCALL,
     "rx_raw(payload, dst, id_limit, version, max_hops): a valid rx batch's columns, or "
     "None."},
    {"tx_raw", (PyCFunction)(void (*)(void))tx_raw, METH_FASTCALL,
     "tx_raw(payload, src, id_limit, version, max_hops): a valid tx's (seq, tick), or "
     "None."},
    {"cmd_raw", (PyCFunction)(void (*)(void))cmd_raw, METH_FASTCALL,
     "cmd_raw(payload, robot, id_limit, version): a valid cmd's (tick, u_x, u_y), or "
     "None."},
    {"diag_raw", (PyCFunction)(void (*)(void))diag_raw, METH_FASTCALL,
     "diag_raw(payload, robot, id_limit, version, max_info, max_str, j_invalid): a valid "
     "diag's fields, or None."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "fdi.wire._fast",
    "Fast paths of fdi.wire's decoder for valid payloads; the Python decoder is the "
    "reference.",
    -1, methods,
};

PyMODINIT_FUNC PyInit__fast(void) { return PyModule_Create(&module); }
