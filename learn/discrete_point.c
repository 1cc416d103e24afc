/* The discrete field's velocity at one point, compiled: learn._discrete_point.PointQuery; query(z) for one point,
 * query.many(z, out) for a batch, point by point (faster than numpy's batch at every size: ~2 us a point at 460
 * units, the loops over units vectorised).
 *
 * The same arithmetic as DiscreteField.velocity_point_numpy in learn/discrete.py (the module docstring has the
 * equations), on the same three matrices that DiscreteField.__init__ builds, so the two agree to round-off
 * (tests/test_discrete_point.py):
 *
 *     [e; arg; arg - pi/2] = P [z, r^2, 1, u]        (D + 2F rows)   e_j = -|z - c_j|^2 / 2 s_j^2, arg = Om u + b
 *     phi = exp(e),  [W^T phi; sum phi] = [W 1]^T phi
 *     [a^T cos(arg); -grad_u a] = Q^T cos([arg; arg - pi/2])
 *
 * followed by the proposal f~ = W^T (phi - psi phi(0)) - k S(r) z with psi = exp(-r^2 / 2L^2), the gradient of
 * V = (G(u) + delta) r^2 and the projection z' = f~ - (n(s) + beta) grad V / |grad V|^2. Why in C: at 1 kHz a
 * query runs on a CPU that has just woken up, where each numpy call costs ~10 us before any arithmetic; here the
 * whole query is one call.
 *
 * IEEE arithmetic throughout (no -ffast-math): a NaN or infinite input gives a non-finite output, which the callers
 * check, exactly as the numpy path does. exp is evaluated inline (exp_nonpositive, within 1 ulp of libm's) so that
 * its loop vectorises; sums over units are taken in blocks and four partial sums, so the result differs from
 * numpy's in the last digits only. The object is immutable: the matrices are copied in at construction.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <float.h>
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

enum { C_K, C_DELTA, C_TAU, C_GAMMA, C_KAPPA, C_RHO, C_ETA, C_N0, C_R, C_OFFSET_RATE, N_CONSTANTS };

typedef struct {
    PyObject_HEAD
    Py_ssize_t d, D, F;   /* dimension, RBF units, cosine features */
    double *P;            /* P^T: (2d + 2) x (D + 2F), one row per entry of [z, r^2, 1, u] */
    double *Wsum;         /* [W 1]^T: (d + 1) x D */
    double *Q;            /* Q^T: (1 + d) x 2F */
    double *ft0;          /* d: W^T phi(0) */
    double c[N_CONSTANTS];
    vectorcallfunc vectorcall;
} PointQuery;

static double softplus(double x) { return x > 0 ? x + log1p(exp(-x)) : log1p(exp(x)); }

/* A row-major rows x cols float64 buffer, copied transposed (cols x rows) into a new allocation; NULL with an
 * exception set otherwise. */
static double *copy_transposed(PyObject *obj, Py_ssize_t rows, Py_ssize_t cols, const char *name) {
    Py_buffer view;
    if (PyObject_GetBuffer(obj, &view, PyBUF_SIMPLE) < 0) return NULL;
    double *out = NULL;
    const Py_ssize_t n = rows * cols;
    if (view.len != n * (Py_ssize_t)sizeof(double)) {
        PyErr_Format(PyExc_ValueError, "PointQuery: %s has %zd bytes, expected %zd doubles", name, view.len, n);
    } else if ((out = PyMem_Malloc(n * sizeof(double))) == NULL) {
        PyErr_NoMemory();
    } else {
        const double *in = view.buf;
        for (Py_ssize_t i = 0; i < rows; i++)
            for (Py_ssize_t j = 0; j < cols; j++) out[j * rows + i] = in[i * cols + j];
    }
    PyBuffer_Release(&view);
    return out;
}

static void PointQuery_dealloc(PointQuery *self) {
    PyMem_Free(self->P);
    PyMem_Free(self->Wsum);
    PyMem_Free(self->Q);
    PyMem_Free(self->ft0);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int PointQuery_init(PointQuery *self, PyObject *args, PyObject *kwds) {
    static char *kwlist[] = {"d", "D", "F", "P", "Wsum", "Q", "ft0", "constants", NULL};
    Py_ssize_t d, D, F;
    PyObject *P, *Wsum, *Q, *ft0, *constants;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "nnnOOOOO", kwlist, &d, &D, &F, &P, &Wsum, &Q, &ft0, &constants))
        return -1;
    if (d < 1 || d > 64 || D < 1 || F < 1 || D > 1000000 || F > 1000000) {
        PyErr_Format(PyExc_ValueError, "PointQuery: sizes out of range (d=%zd, D=%zd, F=%zd)", d, D, F);
        return -1;
    }
    if (self->P != NULL || self->Wsum != NULL || self->Q != NULL || self->ft0 != NULL) {
        PyErr_SetString(PyExc_TypeError, "PointQuery is immutable: initialised once");
        return -1;
    }
    PyObject *seq = PySequence_Fast(constants, "PointQuery: constants must be a sequence of floats");
    if (seq == NULL) return -1;
    if (PySequence_Fast_GET_SIZE(seq) != N_CONSTANTS) {
        PyErr_Format(PyExc_ValueError,
                     "PointQuery: %d constants expected (k, delta, tau, gamma, kappa, rho, eta, n0, R, offset rate)",
                     N_CONSTANTS);
        Py_DECREF(seq);
        return -1;
    }
    for (int i = 0; i < N_CONSTANTS; i++) {
        self->c[i] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(seq, i));
        if (self->c[i] == -1.0 && PyErr_Occurred()) {
            Py_DECREF(seq);
            return -1;
        }
    }
    Py_DECREF(seq);
    self->d = d, self->D = D, self->F = F;
    if (!(self->P = copy_transposed(P, D + 2 * F, 2 * d + 2, "P")) ||
        !(self->Wsum = copy_transposed(Wsum, D, d + 1, "Wsum")) ||
        !(self->Q = copy_transposed(Q, 2 * F, 1 + d, "Q")) ||
        !(self->ft0 = copy_transposed(ft0, d, 1, "ft0")))
        return -1;
    return 0;
}

/* exp(x) for x <= 0 (x > 0 is taken as 0: e_j is <= 0 up to round-off), 0 below -700, NaN for NaN; within 1 ulp
 * of libm's exp (2e7 random arguments). No branches and no calls, so a loop of it vectorises: x = n ln2 + t with
 * |t| <= ln2/2, exp(t) by its Taylor series to t^13 (remainder < 5e-18 relative), 2^n added to the exponent bits. */
static inline double exp_nonpositive(double x) {
    const double shift = 6755399441055744.0;    /* 1.5 * 2^52: x * log2(e) + shift rounds to n in its low bits */
    const double xc = x < -700.0 ? -700.0 : (x > 0.0 ? 0.0 : x);
    const double tn = xc * 1.4426950408889634 + shift, n = tn - shift;
    const double t = (xc - n * 6.93147180369123816490e-01) - n * 1.90821492927058770002e-10;   /* ln2 hi + lo */
    double p = 1.0 / 6227020800.0;
    p = p * t + 1.0 / 479001600.0;
    p = p * t + 1.0 / 39916800.0;
    p = p * t + 1.0 / 3628800.0;
    p = p * t + 1.0 / 362880.0;
    p = p * t + 1.0 / 40320.0;
    p = p * t + 1.0 / 5040.0;
    p = p * t + 1.0 / 720.0;
    p = p * t + 1.0 / 120.0;
    p = p * t + 1.0 / 24.0;
    p = p * t + 1.0 / 6.0;
    p = p * t + 0.5;
    p = p * t + 1.0;
    p = p * t + 1.0;
    uint64_t pb, nb;
    memcpy(&pb, &p, sizeof pb);
    memcpy(&nb, &tn, sizeof nb);
    pb += (nb - UINT64_C(0x4338000000000000)) << 52;    /* n in [-1010, 0]: p 2^n stays a normal number */
    memcpy(&p, &pb, sizeof p);
    return x != x ? x : (x < -700.0 ? 0.0 : p);
}

enum { BLOCK = 128 };    /* units per pass: their e_j on the stack (callable from many threads at once) */

/* rows [j0, j0 + nb) of P [z, r^2, 1, u] into e: one pass per column, each a loop over units */
static inline void unit_layer(const PointQuery *self, const double *vec, Py_ssize_t j0, Py_ssize_t nb, double *e) {
    const Py_ssize_t M = self->D + 2 * self->F, ncol = 2 * self->d + 2;
    for (Py_ssize_t jj = 0; jj < nb; jj++) e[jj] = 0.0;
    for (Py_ssize_t k = 0; k < ncol; k++) {
        const double *col = self->P + k * M + j0, v = vec[k];
        for (Py_ssize_t jj = 0; jj < nb; jj++) e[jj] += col[jj] * v;
    }
}

/* sum over jj < nb of w[jj] x[jj], in four interleaved partial sums */
static inline double dot(const double *w, const double *x, Py_ssize_t nb) {
    double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
    Py_ssize_t jj = 0;
    for (; jj + 4 <= nb; jj += 4) s0 += w[jj] * x[jj], s1 += w[jj + 1] * x[jj + 1], s2 += w[jj + 2] * x[jj + 2],
                                 s3 += w[jj + 3] * x[jj + 3];
    for (; jj < nb; jj++) s0 += w[jj] * x[jj];
    return (s0 + s1) + (s2 + s3);
}

/* z' at the normalised point z[0..d) into out[0..d): the whole model, no Python objects (callable without the GIL).
 * Compiled once per instruction set where the compiler can (AVX-512, AVX2, baseline), chosen when loaded. */
#if defined(__x86_64__) && defined(__GNUC__) && defined(__has_attribute)
#if __has_attribute(target_clones)
__attribute__((target_clones("avx512f", "avx2", "default")))
#endif
#endif
static void velocity_at(const PointQuery *self, const double *z, double *out) {
    const Py_ssize_t d = self->d, D = self->D, F = self->F;
    const double *c = self->c;
    double ft[65], gu[65], grad[64], vec[2 * 64 + 2], e[BLOCK];   /* d <= 64: checked at construction */
    double rr = 0.0;
    for (Py_ssize_t i = 0; i < d; i++) rr += z[i] * z[i];
    const double r = sqrt(rr);
    if (r == 0.0) {                                     /* the target: z' = 0 (hole 1) */
        for (Py_ssize_t i = 0; i < d; i++) out[i] = 0.0;
        return;
    }
    for (Py_ssize_t i = 0; i < d; i++) vec[i] = z[i], vec[d + 2 + i] = z[i] / r;    /* [z, r^2, 1, u] */
    vec[d] = rr, vec[d + 1] = 1.0;
    for (Py_ssize_t i = 0; i <= d; i++) ft[i] = 0.0, gu[i] = 0.0;
    for (Py_ssize_t j0 = 0; j0 < D; j0 += BLOCK) {      /* [W 1]^T phi: ft[0..d) and sum phi in ft[d] */
        const Py_ssize_t nb = D - j0 < BLOCK ? D - j0 : BLOCK;
        unit_layer(self, vec, j0, nb, e);
        for (Py_ssize_t jj = 0; jj < nb; jj++) e[jj] = exp_nonpositive(e[jj]);
        for (Py_ssize_t i = 0; i <= d; i++) ft[i] += dot(self->Wsum + i * D + j0, e, nb);
    }
    for (Py_ssize_t j0 = D; j0 < D + 2 * F; j0 += BLOCK) {   /* Q^T cos([arg; arg - pi/2]): pre in gu[d] */
        const Py_ssize_t nb = D + 2 * F - j0 < BLOCK ? D + 2 * F - j0 : BLOCK;
        unit_layer(self, vec, j0, nb, e);
        for (Py_ssize_t jj = 0; jj < nb; jj++) e[jj] = cos(e[jj]);
        gu[d] += dot(self->Q + (j0 - D), e, nb);
        for (Py_ssize_t i = 0; i < d; i++) gu[i] += dot(self->Q + (i + 1) * 2 * F + (j0 - D), e, nb);
    }
    const double sum_phi = ft[d], pre = gu[d];
    double gu_u = 0.0;
    for (Py_ssize_t i = 0; i < d; i++) gu_u += gu[i] * z[i];
    gu_u /= rr;
    const double kV = softplus(pre) + c[C_DELTA];                     /* G + delta */
    const double sg = pre > -700 ? r / (1.0 + exp(-pre)) : 0.0;       /* r sigmoid(pre) */
    const double sat = 1.0 / sqrt(1.0 + rr / (c[C_R] * c[C_R]));
    const double lin = c[C_K] * sat;
    const double psi = exp(-rr * c[C_OFFSET_RATE]);                  /* the offset's reach: exp(-r^2 / 2L^2) */
    double gg = DBL_MIN, s = 0.0, ff = 0.0;
    for (Py_ssize_t i = 0; i < d; i++) {
        grad[i] = 2.0 * kV * z[i] - sg * (gu[i] - gu_u * z[i]);
        ft[i] = ft[i] - psi * self->ft0[i] - lin * z[i];
        gg += grad[i] * grad[i];
        s += grad[i] * ft[i];
        ff += ft[i] * ft[i];
    }
    const double tau = c[C_TAU] * sqrt(gg) * sqrt(ff) + DBL_MIN;
    const double n = (1.0 + c[C_GAMMA]) * tau * softplus(s / tau);
    const double beta = 2.0 * c[C_KAPPA] * kV * rr *
                        (1.0 / (1.0 + rr / (c[C_RHO] * c[C_RHO])) + c[C_ETA] * sat / (1.0 + sum_phi / c[C_N0]));
    const double scale = (n + beta) / gg;
    for (Py_ssize_t i = 0; i < d; i++) out[i] = ft[i] - scale * grad[i];
}

static int initialised(const PointQuery *self) {
    if (self->ft0 != NULL) return 1;                    /* allocated last: set only by a complete __init__ */
    PyErr_SetString(PyExc_TypeError, "PointQuery was not initialised");
    return 0;
}

/* query(z) -> tuple of d floats: z' at the normalised point z (a sequence of d numbers). */
static PyObject *PointQuery_call(PointQuery *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 1) {
        PyErr_SetString(PyExc_TypeError, "PointQuery.__call__ takes one point");
        return NULL;
    }
    if (!initialised(self)) return NULL;
    const Py_ssize_t d = self->d;
    double z[64], v[64];
    PyObject *seq = PySequence_Fast(args[0], "PointQuery: a point is a sequence of numbers");
    if (seq == NULL) return NULL;
    if (PySequence_Fast_GET_SIZE(seq) != d) {
        PyErr_Format(PyExc_ValueError, "PointQuery: expected a point of %zd numbers, got %zd", d,
                     PySequence_Fast_GET_SIZE(seq));
        Py_DECREF(seq);
        return NULL;
    }
    for (Py_ssize_t i = 0; i < d; i++) {
        z[i] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(seq, i));
        if (z[i] == -1.0 && PyErr_Occurred()) {
            Py_DECREF(seq);
            return NULL;
        }
    }
    Py_DECREF(seq);
    velocity_at(self, z, v);
    PyObject *out = PyTuple_New(d);
    if (out == NULL) return NULL;
    for (Py_ssize_t i = 0; i < d; i++) {
        PyObject *x = PyFloat_FromDouble(v[i]);
        if (x == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        PyTuple_SET_ITEM(out, i, x);
    }
    return out;
}

/* A C-contiguous float64 buffer view ('d'), writable if asked; 0 with an exception set otherwise. */
static int float64_view(PyObject *obj, Py_buffer *view, int writable, const char *name) {
    if (PyObject_GetBuffer(obj, view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0)) < 0)
        return 0;
    if (view->itemsize != sizeof(double) || view->format == NULL || strcmp(view->format, "d") != 0) {
        PyErr_Format(PyExc_TypeError, "PointQuery.many: %s must hold float64 values", name);
        PyBuffer_Release(view);
        return 0;
    }
    return 1;
}

/* many(z, out): z' at each row of z (N, d), written into out (N, d); both C-contiguous float64. */
static PyObject *PointQuery_many(PointQuery *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "PointQuery.many takes the points and the output array");
        return NULL;
    }
    if (!initialised(self)) return NULL;
    Py_buffer z, out;
    if (!float64_view(args[0], &z, 0, "the points")) return NULL;
    if (!float64_view(args[1], &out, 1, "the output")) {
        PyBuffer_Release(&z);
        return NULL;
    }
    const Py_ssize_t d = self->d, n = z.len / (Py_ssize_t)sizeof(double) / d;
    const char *zb = z.buf, *ob = out.buf;
    if (z.len != out.len || z.len != n * d * (Py_ssize_t)sizeof(double) || (zb < ob + out.len && ob < zb + z.len)) {
        PyErr_Format(PyExc_ValueError, "PointQuery.many: points and output must be two separate (N, %zd) arrays", d);
    } else {
        Py_BEGIN_ALLOW_THREADS                           /* the views keep both buffers alive and in place */
        for (Py_ssize_t k = 0; k < n; k++) velocity_at(self, (const double *)z.buf + k * d, (double *)out.buf + k * d);
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&z);
    PyBuffer_Release(&out);
    if (PyErr_Occurred()) return NULL;
    Py_RETURN_NONE;
}

static PyMethodDef PointQuery_methods[] = {
    {"many", (PyCFunction)(void (*)(void))PointQuery_many, METH_FASTCALL,
     PyDoc_STR("many(z, out): z' at each row of z (N, d) into out (N, d), both C-contiguous float64 arrays.")},
    {NULL, NULL, 0, NULL},
};

static PyObject *PointQuery_vectorcall(PyObject *self, PyObject *const *args, size_t nargsf, PyObject *kwnames) {
    if (kwnames != NULL && PyTuple_GET_SIZE(kwnames) > 0) {
        PyErr_SetString(PyExc_TypeError, "PointQuery.__call__ takes no keyword arguments");
        return NULL;
    }
    return PointQuery_call((PointQuery *)self, args, PyVectorcall_NARGS(nargsf));
}

static PyObject *PointQuery_tp_call(PyObject *self, PyObject *args, PyObject *kwds) {
    if (kwds != NULL && PyDict_GET_SIZE(kwds) > 0) {
        PyErr_SetString(PyExc_TypeError, "PointQuery.__call__ takes no keyword arguments");
        return NULL;
    }
    return PointQuery_call((PointQuery *)self, &PyTuple_GET_ITEM(args, 0), PyTuple_GET_SIZE(args));
}

static int PointQuery_init_vc(PyObject *self, PyObject *args, PyObject *kwds) {
    ((PointQuery *)self)->vectorcall = PointQuery_vectorcall;
    return PointQuery_init((PointQuery *)self, args, kwds);
}

static PyTypeObject PointQueryType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "learn._discrete_point.PointQuery",
    .tp_doc = PyDoc_STR("PointQuery(d, D, F, P, Wsum, Q, ft0, constants): the discrete field's velocity at one "
                        "normalised point; query(z) -> tuple of d floats. Built by learn.discrete.DiscreteField."),
    .tp_basicsize = sizeof(PointQuery),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_VECTORCALL,
    .tp_vectorcall_offset = offsetof(PointQuery, vectorcall),
    .tp_new = PyType_GenericNew,
    .tp_init = PointQuery_init_vc,
    .tp_dealloc = (destructor)PointQuery_dealloc,
    .tp_call = PointQuery_tp_call,
    .tp_methods = PointQuery_methods,
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "learn._discrete_point",
    "The discrete field's one-point velocity, compiled (see learn/discrete_point.c).", -1, NULL,
};

PyMODINIT_FUNC PyInit__discrete_point(void) {
    if (PyType_Ready(&PointQueryType) < 0) return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL) return NULL;
    Py_INCREF(&PointQueryType);
    if (PyModule_AddObject(m, "PointQuery", (PyObject *)&PointQueryType) < 0) {
        Py_DECREF(&PointQueryType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
