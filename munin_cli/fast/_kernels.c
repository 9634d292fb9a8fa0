/* munin_cli.fast._kernels: the compiled hot paths of the simulator and the model core.
 *
 * Every function here is a line-by-line transcription of the plain-Python reference
 * (munin_cli/model/dynamics.py MuninModel._core, munin_cli/model/kinematics.py MeasuredPose,
 * munin_cli/sim/plant.py SimulatedMunin._substep / _substep_decoupled / _end_kinematics /
 * encoder_counts_list, munin_cli/sim/friction.py solve_step and what it calls,
 * munin_cli/sim/environment.py Environment.wrench for springs, step/ramp/chirp wrenches and
 * hands on waypoints): the same operations in the same order on IEEE doubles, compiled without
 * floating-point contraction or reassociation (setup.py: -ffp-contract=off, no -ffast-math),
 * the same libm functions as CPython's math module. So the results are the reference's bit for
 * bit (tests/test_fast_paths.py compares them).
 *
 * Nothing here raises the reference's domain errors itself: wherever the reference would raise
 * (a leg out of reach, a singular leg, a diverged state, no friction active set, a division by
 * zero), the compiled code gives up and its Python caller runs the reference on the same input,
 * which raises exactly what it always raised (munin_cli/fast/__init__.py, docs/simulator.md).
 *
 * Bump KERNELS_VERSION with every change (munin_cli/fast/__init__.py refuses a stale build).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>
#include <stdint.h>

#define KERNELS_VERSION 14

/* step() results */
#define RC_OK 0
#define RC_NEED_NOISE 1
#define RC_FALLBACK 2

#define NOISE_BLOCK 1024
#define SPEED0 1e3
#define SPEED1 1e2
#define SPEED2 1e2
#define JINV_LIMIT 5e3
#define TOL_U 1e-13
#define TOL_G_REL 1e-9

/* active-set codes (munin_cli/sim/friction.py) */
#define SLIDE_POS 1
#define SLIDE_NEG (-1)
#define STUCK 0
#define FREE 2

/* ------------------------------------------------------------------------- helpers */
static int seq_doubles(PyObject *o, double *out, Py_ssize_t n)
{
    /* n floats from a list, tuple, or anything indexable (numpy arrays), as float(o[i]) */
    if (PyList_CheckExact(o) || PyTuple_CheckExact(o)) {
        if (PySequence_Fast_GET_SIZE(o) != n) {
            PyErr_Format(PyExc_ValueError, "expected %zd values", n);
            return -1;
        }
        PyObject **items = PySequence_Fast_ITEMS(o);
        for (Py_ssize_t i = 0; i < n; i++) {
            PyObject *it = items[i];
            double v = PyFloat_CheckExact(it) ? PyFloat_AS_DOUBLE(it) : PyFloat_AsDouble(it);
            if (v == -1.0 && PyErr_Occurred()) return -1;
            out[i] = v;
        }
        return 0;
    }
    Py_buffer view;
    if (PyObject_CheckBuffer(o) && PyObject_GetBuffer(o, &view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) == 0) {
        int ok = view.format != NULL && strcmp(view.format, "d") == 0 && view.ndim == 1 && view.shape[0] == n;
        if (ok) memcpy(out, view.buf, (size_t)n * sizeof(double));
        PyBuffer_Release(&view);
        if (ok) return 0;
    } else {
        PyErr_Clear();
    }
    PyObject *f = PySequence_Fast(o, "expected a sequence of numbers");
    if (f == NULL) return -1;
    int rc = 0;
    if (PySequence_Fast_GET_SIZE(f) != n) {
        PyErr_Format(PyExc_ValueError, "expected %zd values", n);
        rc = -1;
    } else {
        PyObject **items = PySequence_Fast_ITEMS(f);
        for (Py_ssize_t i = 0; i < n; i++) {
            double v = PyFloat_AsDouble(items[i]);
            if (v == -1.0 && PyErr_Occurred()) { rc = -1; break; }
            out[i] = v;
        }
    }
    Py_DECREF(f);
    return rc;
}

static PyObject *tuple3(double a, double b, double c)
{
    PyObject *t = PyTuple_New(3);
    if (t == NULL) return NULL;
    PyTuple_SET_ITEM(t, 0, PyFloat_FromDouble(a));
    PyTuple_SET_ITEM(t, 1, PyFloat_FromDouble(b));
    PyTuple_SET_ITEM(t, 2, PyFloat_FromDouble(c));
    return t;
}

/* ------------------------------------------------------------------------- model core */
typedef struct {
    double bx, by, L1, d12, h1, es, i1, i2, KM, K, Ib, ml, L2;
} CoreLeg;

typedef struct {
    double r, mq, m00, m11;
    double side[2];
    CoreLeg legs[4]; /* legs[2 g + j]: leg j of five-bar g, in MuninModel._groups order */
    int with_q;
} CoreC;

/* MuninModel._core. Returns 0, or 1 where the reference raises (AssemblyError or a division by
 * zero): the caller then runs the reference. */
static int core_eval(const CoreC *cc, double th, double x, double y, int dyn, double wt, double vx, double vy,
                     double qs[4], double rows[4][3], double m[6], double Cout[3])
{
    double r = cc->r;
    double c = cos(th), s = sin(th);
    double ux = r * c, uy = r * s;
    double wt2 = 0.0;
    if (dyn) wt2 = wt * wt;
    double m00 = 0.0, m01 = 0.0, m02 = 0.0, m11 = 0.0, m12 = 0.0, m22 = 0.0;
    double c0 = 0.0, c1 = 0.0, c2 = 0.0;
    int k = 0;
    for (int g = 0; g < 2; g++) {
        double side = cc->side[g];
        double ox = side * ux, oy = side * uy;
        double Dx = x + ox, Dy = y + oy;
        double Ax = 0.0, Ay = 0.0, ow = 0.0, nw = 0.0;
        if (dyn) {
            Ax = -wt2 * ox;
            Ay = -wt2 * oy;
            ow = ox * wt;
            nw = oy * wt;
        }
        double n11 = 0.0, n12 = 0.0, n22 = 0.0;
        double hx = 0.0, hy = 0.0;
        for (int j = 0; j < 2; j++) {
            const CoreLeg *L = &cc->legs[2 * g + j];
            double dx = Dx - L->bx, dy = Dy - L->by;
            double rho2 = dx * dx + dy * dy;
            double rho = sqrt(rho2);
            if (rho == 0.0) return 1;
            double ca = (L->d12 + rho2) * L->h1 / rho;
            if (!(-1.0 < ca && ca < 1.0)) return 1;
            double sa = L->es * sqrt(1.0 - ca * ca);
            double ex = dx / rho, ey = dy / rho;
            double cq = ex * ca - ey * sa;
            double sq = ey * ca + ex * sa;
            if (cc->with_q) qs[k] = atan2(sq, cq);
            double fx = (dx - L->L1 * cq) * L->i2, fy = (dy - L->L1 * sq) * L->i2;
            double den = fy * cq - fx * sq;
            if (den == 0.0) return 1;
            double isg = 1.0 / den;
            double j1 = isg * L->i1, j3 = isg * L->i2;
            double n0 = ox * fy - oy * fx;
            double a0 = n0 * j1, a1 = fx * j1, a2 = fy * j1;
            rows[k][0] = a0;
            rows[k][1] = a1;
            rows[k][2] = a2;
            double al = L->KM * j1 * j1;
            double be = L->Ib * j3 * j3;
            double ga = L->ml * j3;
            double alx = al * fx;
            double gfy = ga * fy, gfx = ga * fx;
            n11 += alx * fx + (be * cq - 2.0 * gfy) * cq;
            n12 += alx * fy + be * cq * sq - gfy * sq + gfx * cq;
            n22 += al * fy * fy + (be * sq + 2.0 * gfx) * sq;
            if (dyn) {
                double qd = a0 * wt + a1 * vx + a2 * vy;
                double psid = ((nw * cq - ow * sq) - cq * vx - sq * vy) * j3;
                double lqd2 = L->L1 * qd * qd, ps2 = psid * psid;
                double lps2 = L->L2 * ps2;
                double Rx = Ax + lqd2 * cq + lps2 * fx;
                double Ry = Ay + lqd2 * sq + lps2 * fy;
                double kj = L->K * (Rx * fx + Ry * fy) * j1 * j1;
                double psidd = -(Rx * cq + Ry * sq) * j3;
                double cj = (L->Ib * psidd - L->ml * wt2 * n0) * j3;
                double P = kj + L->ml * ps2;
                double Q = L->ml * psidd;
                hx += P * fx + Q * fy - cj * cq;
                hy += P * fy - Q * fx - cj * sq;
            }
            k++;
        }
        double t1 = ox * n12;
        m00 += (n11 * oy - 2.0 * t1) * oy + n22 * ox * ox;
        m01 += t1 - oy * n11;
        m02 += ox * n22 - oy * n12;
        m11 += n11;
        m12 += n12;
        m22 += n22;
        if (dyn) {
            c0 += ox * hy - oy * hx;
            c1 += hx;
            c2 += hy;
        }
    }
    double mq = cc->mq;
    m00 += cc->m00;
    m01 -= mq * s;
    m02 += mq * c;
    m11 += cc->m11;
    m22 += cc->m11;
    m[0] = m00; m[1] = m01; m[2] = m02; m[3] = m11; m[4] = m12; m[5] = m22;
    if (dyn) {
        double w = wt2 * mq;
        Cout[0] = c0;
        Cout[1] = c1 - w * c;
        Cout[2] = c2 - w * s;
    }
    return 0;
}

/* Core(consts, groups, with_q, reference): consts = (r, mq, m00, m11); groups =
 * ((side, (leg, leg)), (side, (leg, leg))) with each leg the 13 floats of
 * MuninModel._five_bars; reference = the plain-Python _core (called where it would raise). */
static int parse_core(CoreC *cc, PyObject *consts, PyObject *groups, int with_q)
{
    double cs[4];
    if (seq_doubles(consts, cs, 4) < 0) return -1;
    cc->r = cs[0]; cc->mq = cs[1]; cc->m00 = cs[2]; cc->m11 = cs[3];
    cc->with_q = with_q;
    if (!PyTuple_Check(groups) || PyTuple_GET_SIZE(groups) != 2) {
        PyErr_SetString(PyExc_ValueError, "expected 2 five-bars");
        return -1;
    }
    for (int g = 0; g < 2; g++) {
        PyObject *grp = PyTuple_GET_ITEM(groups, g);
        if (!PyTuple_Check(grp) || PyTuple_GET_SIZE(grp) != 2) {
            PyErr_SetString(PyExc_ValueError, "expected (side, legs)");
            return -1;
        }
        cc->side[g] = PyFloat_AsDouble(PyTuple_GET_ITEM(grp, 0));
        if (PyErr_Occurred()) return -1;
        PyObject *legs = PyTuple_GET_ITEM(grp, 1);
        if (!PyTuple_Check(legs) || PyTuple_GET_SIZE(legs) != 2) {
            PyErr_SetString(PyExc_ValueError, "expected 2 legs per five-bar");
            return -1;
        }
        for (int j = 0; j < 2; j++) {
            double v[13];
            if (seq_doubles(PyTuple_GET_ITEM(legs, j), v, 13) < 0) return -1;
            CoreLeg *L = &cc->legs[2 * g + j];
            L->bx = v[0]; L->by = v[1]; L->L1 = v[2]; L->d12 = v[3]; L->h1 = v[4]; L->es = v[5];
            L->i1 = v[6]; L->i2 = v[7]; L->KM = v[8]; L->K = v[9]; L->Ib = v[10]; L->ml = v[11]; L->L2 = v[12];
        }
    }
    return 0;
}

typedef struct {
    PyObject_HEAD
    CoreC c;
    PyObject *reference;
} CoreObject;

static int Core_init(CoreObject *self, PyObject *args, PyObject *kwds)
{
    PyObject *consts, *groups, *ref;
    int with_q;
    if (!PyArg_ParseTuple(args, "OOpO", &consts, &groups, &with_q, &ref)) return -1;
    if (parse_core(&self->c, consts, groups, with_q) < 0) return -1;
    Py_XSETREF(self->reference, Py_NewRef(ref));
    return 0;
}

static void Core_dealloc(CoreObject *self)
{
    Py_XDECREF(self->reference);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* eval(th, x, y, pdot) -> (q list, rows list of 4 tuples, M 6-tuple, C 3-tuple or None), as
 * MuninModel._core */
static PyObject *Core_eval(CoreObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "eval(th, x, y, pdot)");
        return NULL;
    }
    double th = PyFloat_AsDouble(args[0]);
    double x = PyFloat_AsDouble(args[1]);
    double y = PyFloat_AsDouble(args[2]);
    int dyn = args[3] != Py_None;
    double v[3] = {0.0, 0.0, 0.0};
    if (PyErr_Occurred() || (dyn && seq_doubles(args[3], v, 3) < 0)) {
        /* not plain numbers: the reference says what is wrong (or copes, as it does) */
        PyErr_Clear();
        return PyObject_Vectorcall(self->reference, args, 4, NULL);
    }
    double qs[4], rows[4][3], m[6], C[3];
    if (core_eval(&self->c, th, x, y, dyn, v[0], v[1], v[2], qs, rows, m, C))
        return PyObject_Vectorcall(self->reference, args, 4, NULL);
    PyObject *ql = PyList_New(self->c.with_q ? 4 : 0);
    PyObject *rl = PyList_New(4);
    PyObject *mt = PyTuple_New(6);
    PyObject *out = PyTuple_New(4);
    if (ql == NULL || rl == NULL || mt == NULL || out == NULL) {
        Py_XDECREF(ql); Py_XDECREF(rl); Py_XDECREF(mt); Py_XDECREF(out);
        return NULL;
    }
    for (int i = 0; i < 4; i++) {
        if (self->c.with_q) PyList_SET_ITEM(ql, i, PyFloat_FromDouble(qs[i]));
        PyList_SET_ITEM(rl, i, tuple3(rows[i][0], rows[i][1], rows[i][2]));
    }
    for (int i = 0; i < 6; i++) PyTuple_SET_ITEM(mt, i, PyFloat_FromDouble(m[i]));
    PyTuple_SET_ITEM(out, 0, ql);
    PyTuple_SET_ITEM(out, 1, rl);
    PyTuple_SET_ITEM(out, 2, mt);
    if (dyn) {
        PyTuple_SET_ITEM(out, 3, tuple3(C[0], C[1], C[2]));
    } else {
        PyTuple_SET_ITEM(out, 3, Py_NewRef(Py_None));
    }
    return out;
}

static PyMethodDef Core_methods[] = {
    {"eval", (PyCFunction)(void (*)(void))Core_eval, METH_FASTCALL, "MuninModel._core, compiled"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject CoreType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "munin_cli.fast._kernels.Core",
    .tp_basicsize = sizeof(CoreObject),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Core_init,
    .tp_dealloc = (destructor)Core_dealloc,
    .tp_methods = Core_methods,
};

/* ------------------------------------------------------------------------- measured pose (FK) */
typedef struct {
    PyObject_HEAD
    double b[4][3]; /* base x, base y, L1 */
    double l2[4];
    double sa, sb, bar, tol;
    PyObject *reference;
} FKObject;

static int FK_init(FKObject *self, PyObject *args, PyObject *kwds)
{
    PyObject *legs, *l2, *ref;
    double sa, sb;
    if (!PyArg_ParseTuple(args, "OOddddO", &legs, &l2, &sa, &sb, &self->bar, &self->tol, &ref)) return -1;
    if (!PyTuple_Check(legs) || PyTuple_GET_SIZE(legs) != 4) {
        PyErr_SetString(PyExc_ValueError, "expected 4 legs");
        return -1;
    }
    for (int i = 0; i < 4; i++)
        if (seq_doubles(PyTuple_GET_ITEM(legs, i), self->b[i], 3) < 0) return -1;
    if (seq_doubles(l2, self->l2, 4) < 0) return -1;
    self->sa = sa;
    self->sb = sb;
    Py_XSETREF(self->reference, Py_NewRef(ref));
    return 0;
}

static void FK_dealloc(FKObject *self)
{
    Py_XDECREF(self->reference);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* MeasuredPose._meet; 1 where the reference raises */
static int fk_meet(double e1x, double e1y, double e2x, double e2y, double l1, double l2, double sign, double *ox, double *oy)
{
    double ux = e2x - e1x;
    double uy = e2y - e1y;
    double d2 = ux * ux + uy * uy;
    double d = sqrt(d2);
    if (d <= 0.0) return 1;
    double a = (l1 * l1 - l2 * l2 + d2) / (2.0 * d);
    double h2 = l1 * l1 - a * a;
    if (!(h2 > 0.0)) return 1;
    double h = sqrt(h2);
    ux /= d;
    uy /= d;
    *ox = e1x + a * ux - sign * h * uy;
    *oy = e1y + a * uy + sign * h * ux;
    return 0;
}

static PyObject *FK_call(FKObject *self, PyObject *args, PyObject *kwds)
{
    PyObject *q;
    if (!PyArg_ParseTuple(args, "O", &q)) return NULL;
    double v[4];
    if (seq_doubles(q, v, 4) < 0) {
        PyErr_Clear();
        return PyObject_CallOneArg(self->reference, q);
    }
    for (int i = 0; i < 4; i++)
        if (!isfinite(v[i])) return PyObject_CallOneArg(self->reference, q);
    double E[4][2];
    for (int i = 0; i < 4; i++) {
        E[i][0] = self->b[i][0] + self->b[i][2] * cos(v[i]);
        E[i][1] = self->b[i][1] + self->b[i][2] * sin(v[i]);
    }
    double ax, ay, bx, by;
    if (fk_meet(E[0][0], E[0][1], E[1][0], E[1][1], self->l2[0], self->l2[1], self->sa, &ax, &ay)
        || fk_meet(E[2][0], E[2][1], E[3][0], E[3][1], self->l2[2], self->l2[3], self->sb, &bx, &by))
        return PyObject_CallOneArg(self->reference, q);
    double dx = bx - ax;
    double dy = by - ay;
    double bar = sqrt(dx * dx + dy * dy);
    if (fabs(bar - self->bar) > self->tol) return PyObject_CallOneArg(self->reference, q);
    return tuple3(atan2(dy, dx), 0.5 * (ax + bx), 0.5 * (ay + by));
}

static PyTypeObject FKType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "munin_cli.fast._kernels.FK",
    .tp_basicsize = sizeof(FKObject),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)FK_init,
    .tp_dealloc = (destructor)FK_dealloc,
    .tp_call = (ternaryfunc)FK_call,
};

/* ------------------------------------------------------------------------- friction (sim/friction.py) */
typedef struct {
    int n;       /* stuck joints */
    int S[4];    /* their indices */
    int ns;      /* sliding joints */
    int sl[4];   /* their indices */
    int pos[4];  /* slides positive (per sliding joint) */
    int freem[4];
} SetInfo;

static void set_info(const int s[4], SetInfo *in)
{
    in->n = 0;
    in->ns = 0;
    for (int i = 0; i < 4; i++) {
        if (s[i] == STUCK) in->S[in->n++] = i;
        if (s[i] == SLIDE_POS || s[i] == SLIDE_NEG) {
            in->sl[in->ns] = i;
            in->pos[in->ns] = s[i] == SLIDE_POS;
            in->ns++;
        }
        in->freem[i] = s[i] == FREE;
    }
}

/* _solve_small: 0 ok, 1 None (singular), 2 the reference raises (division by zero) */
static int solve_small(int n, double A[3][3], const double *rhs, double *out)
{
    if (n == 1) {
        double a = A[0][0];
        if (!(fabs(a) > 1e-300)) return 1;
        out[0] = rhs[0] / a;
        return 0;
    }
    if (n == 2) {
        double a = A[0][0], b = A[0][1], c = A[1][0], d = A[1][1];
        double det = a * d - b * c;
        double scale = fabs(a * d) + fabs(b * c);
        if (!(fabs(det) > 1e-12 * scale)) return 1;
        out[0] = (rhs[0] * d - b * rhs[1]) / det;
        out[1] = (a * rhs[1] - c * rhs[0]) / det;
        return 0;
    }
    double a = A[0][0], b = A[0][1], c = A[0][2];
    double d = A[1][0], e = A[1][1], f = A[1][2];
    double g = A[2][0], h = A[2][1], i = A[2][2];
    double c0 = e * i - f * h;
    double c1 = f * g - d * i;
    double c2 = d * h - e * g;
    double det = a * c0 + b * c1 + c * c2;
    double scale = fabs(a * c0) + fabs(b * c1) + fabs(c * c2);
    if (!(fabs(det) > 1e-12 * scale)) return 1;
    double r0 = rhs[0], r1 = rhs[1], r2 = rhs[2];
    out[0] = (r0 * c0 + r1 * (c * h - b * i) + r2 * (b * f - c * e)) / det;
    out[1] = (r0 * c1 + r1 * (a * i - c * g) + r2 * (c * d - a * f)) / det;
    out[2] = (r0 * c2 + r1 * (b * g - a * h) + r2 * (a * e - b * d)) / det;
    return 0;
}

static double det3(const double *r0, const double *r1, const double *r2)
{
    return r0[0] * (r1[1] * r2[2] - r1[2] * r2[1]) - r0[1] * (r1[0] * r2[2] - r1[2] * r2[0])
           + r0[2] * (r1[0] * r2[1] - r1[1] * r2[0]);
}

/* _pinv_null: 0 ok, 1 None, 2 raises */
static int pinv_null(double rows[4][3], double P[4][3], double nv[4])
{
    double a00 = rows[0][0], a01 = rows[0][1], a02 = rows[0][2];
    double a10 = rows[1][0], a11 = rows[1][1], a12 = rows[1][2];
    double a20 = rows[2][0], a21 = rows[2][1], a22 = rows[2][2];
    double a30 = rows[3][0], a31 = rows[3][1], a32 = rows[3][2];
    double n00 = a00 * a00 + a10 * a10 + a20 * a20 + a30 * a30;
    double n01 = a00 * a01 + a10 * a11 + a20 * a21 + a30 * a31;
    double n02 = a00 * a02 + a10 * a12 + a20 * a22 + a30 * a32;
    double n11 = a01 * a01 + a11 * a11 + a21 * a21 + a31 * a31;
    double n12 = a01 * a02 + a11 * a12 + a21 * a22 + a31 * a32;
    double n22 = a02 * a02 + a12 * a12 + a22 * a22 + a32 * a32;
    double c00 = n11 * n22 - n12 * n12;
    double c01 = n02 * n12 - n01 * n22;
    double c02 = n01 * n12 - n02 * n11;
    double c11 = n00 * n22 - n02 * n02;
    double c12 = n01 * n02 - n00 * n12;
    double c22 = n00 * n11 - n01 * n01;
    double det = n00 * c00 + n01 * c01 + n02 * c02;
    if (!(det > 1e-12 * n00 * n11 * n22)) return 1;
    if (det == 0.0) return 2;
    c00 = c00 / det; c01 = c01 / det; c02 = c02 / det; c11 = c11 / det; c12 = c12 / det; c22 = c22 / det;
    for (int i = 0; i < 4; i++) {
        double r0 = rows[i][0], r1 = rows[i][1], r2 = rows[i][2];
        P[i][0] = r0 * c00 + r1 * c01 + r2 * c02;
        P[i][1] = r0 * c01 + r1 * c11 + r2 * c12;
        P[i][2] = r0 * c02 + r1 * c12 + r2 * c22;
    }
    double n[4];
    n[0] = det3(rows[1], rows[2], rows[3]);
    n[1] = -det3(rows[0], rows[2], rows[3]);
    n[2] = det3(rows[0], rows[1], rows[3]);
    n[3] = -det3(rows[0], rows[1], rows[2]);
    double nn = sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2] + n[3] * n[3]);
    if (!(nn > 0.0)) return 1;
    for (int i = 0; i < 4; i++) nv[i] = n[i] / nn;
    return 0;
}

typedef struct {
    int valid;
    double P[4][3];
    double n[4];
} PinvCache;

/* _all_stuck: 0 found (g), 1 None, 2 raises. cache may be NULL */
static int all_stuck(double rows[4][3], const double b[3], const double lo[4], const double hi[4], const double tol_g[4],
                     PinvCache *cache, double g[4])
{
    PinvCache local;
    PinvCache *pn = cache;
    if (pn == NULL || !pn->valid) {
        if (pn == NULL) pn = &local;
        int rc = pinv_null(rows, pn->P, pn->n);
        if (rc) return rc;
        pn->valid = 1;
    }
    double b0 = b[0], b1 = b[1], b2 = b[2];
    double g0[4];
    for (int i = 0; i < 4; i++) g0[i] = pn->P[i][0] * b0 + pn->P[i][1] * b1 + pn->P[i][2] * b2;
    double alo = -INFINITY, ahi = INFINITY;
    for (int i = 0; i < 4; i++) {
        double ni = pn->n[i];
        if (fabs(ni) > 1e-12) {
            double t1 = (lo[i] - tol_g[i] - g0[i]) / ni;
            double t2 = (hi[i] + tol_g[i] - g0[i]) / ni;
            if (t1 > t2) { double t = t1; t1 = t2; t2 = t; }
            if (t1 > alo) alo = t1;
            if (t2 < ahi) ahi = t2;
        } else if (!(lo[i] - tol_g[i] <= g0[i] && g0[i] <= hi[i] + tol_g[i])) {
            return 1;
        }
    }
    if (!(alo <= ahi)) return 1;
    double alpha = (alo <= 0.0 && 0.0 <= ahi) ? 0.0 : (alo > 0.0 ? alo : ahi);
    for (int i = 0; i < 4; i++) g[i] = g0[i] + alpha * pn->n[i];
    return 0;
}

/* _try: 0 found, 1 None, 2 raises */
static int try_set(const int s[4], const double us[4], double G[4][4], const double lo[4], const double hi[4],
                   const double tol_g[4], double g[4])
{
    SetInfo in;
    set_info(s, &in);
    for (int i = 0; i < 4; i++) g[i] = 0.0;
    for (int k = 0; k < in.ns; k++) {
        int i = in.sl[k];
        g[i] = in.pos[k] ? lo[i] : hi[i];
    }
    double g0 = g[0], g1 = g[1], g2 = g[2], g3 = g[3];
    double up[4];
    for (int i = 0; i < 4; i++) up[i] = us[i] + G[i][0] * g0 + G[i][1] * g1 + G[i][2] * g2 + G[i][3] * g3;
    if (in.n > 3) return 1; /* (attempt gives four stuck joints to all_stuck) */
    if (in.n) {
        double A[3][3] = {{0.0}}, rhs[3] = {0.0, 0.0, 0.0}, lam[3];
        for (int a = 0; a < in.n; a++) {
            for (int b = 0; b < in.n; b++) A[a][b] = G[in.S[a]][in.S[b]];
            rhs[a] = -up[in.S[a]];
        }
        int rc = solve_small(in.n, A, rhs, lam);
        if (rc) return rc;
        for (int k = 0; k < in.n; k++) {
            int i = in.S[k];
            if (!(lo[i] - tol_g[i] <= lam[k] && lam[k] <= hi[i] + tol_g[i])) return 1;
            g[i] = lam[k];
        }
        for (int t = 0; t < in.ns; t++) {
            int i = in.sl[t];
            for (int k = 0; k < in.n; k++) up[i] += G[i][in.S[k]] * lam[k];
        }
    }
    double mx = fabs(us[0]);
    for (int i = 1; i < 4; i++)
        if (fabs(us[i]) > mx) mx = fabs(us[i]);
    double tol_u = TOL_U + 1e-10 * mx;
    for (int t = 0; t < in.ns; t++) {
        int i = in.sl[t];
        if (in.pos[t] ? (up[i] < -tol_u) : (up[i] > tol_u)) return 1;
    }
    return 0;
}

static int code_of(const int s[4])
{
    return (s[0] + 1) + 4 * (s[1] + 1) + 16 * (s[2] + 1) + 64 * (s[3] + 1);
}

/* attempt() of solve_coupled: 0 found, 1 None, 2 raises */
static int attempt(const int s[4], double rows[4][3], const double b[3], const double us[4], double G[4][4],
                   const double lo[4], const double hi[4], const double tol_g[4], double g[4])
{
    int nst = 0;
    for (int i = 0; i < 4; i++) nst += s[i] == STUCK;
    if (nst == 4) return all_stuck(rows, b, lo, hi, tol_g, NULL, g);
    return try_set(s, us, G, lo, hi, tol_g, g);
}

/* solve_coupled: 0 found (g, s_out, *locked), 1 no set (the reference raises ArithmeticError),
 * 2 raises */
static int solve_coupled(const double us[4], double G[4][4], const double lo[4], const double hi[4], double rows[4][3],
                         const double b[3], int has_hint, const int hint[4], double g[4], int s_out[4], int *locked)
{
    double tol_g[4];
    int freem[4], fr[4], nfr = 0;
    for (int i = 0; i < 4; i++) {
        double m = -lo[i];
        if (hi[i] > m) m = hi[i];
        tol_g[i] = TOL_G_REL * m + 1e-15;
        freem[i] = lo[i] == 0.0 && hi[i] == 0.0;
        if (!freem[i]) fr[nfr++] = i;
    }
    unsigned char seen[256];
    memset(seen, 0, sizeof(seen));
    int s[4];
#define TRY_CANDIDATE()                                                              \
    do {                                                                             \
        int code_ = code_of(s);                                                      \
        if (!seen[code_]) {                                                          \
            seen[code_] = 1;                                                         \
            int rc_ = attempt(s, rows, b, us, G, lo, hi, tol_g, g);                  \
            if (rc_ == 2) return 2;                                                  \
            if (rc_ == 0) {                                                          \
                int nst_ = 0;                                                        \
                for (int i_ = 0; i_ < 4; i_++) { s_out[i_] = s[i_]; nst_ += s[i_] == STUCK; } \
                *locked = nst_ >= 3;                                                 \
                return 0;                                                            \
            }                                                                        \
        }                                                                            \
    } while (0)
    if (has_hint) {
        int ok = 1;
        for (int i = 0; i < 4; i++)
            if ((hint[i] == FREE) != freem[i]) ok = 0;
        if (ok) {
            for (int i = 0; i < 4; i++) s[i] = hint[i];
            TRY_CANDIDATE();
        }
    }
    int pred[4];
    for (int i = 0; i < 4; i++) {
        if (freem[i]) pred[i] = FREE;
        else if (us[i] + G[i][i] * lo[i] > 0.0) pred[i] = SLIDE_POS;
        else if (us[i] + G[i][i] * hi[i] < 0.0) pred[i] = SLIDE_NEG;
        else pred[i] = STUCK;
    }
    for (int i = 0; i < 4; i++) s[i] = pred[i];
    TRY_CANDIDATE();
    /* every combination of (STUCK, SLIDE_POS, SLIDE_NEG) over the joints with friction, in
     * itertools.product order, stably sorted by the number of joints that differ from pred */
    static const int vals[3] = {STUCK, SLIDE_POS, SLIDE_NEG};
    int total = 1;
    for (int k = 0; k < nfr; k++) total *= 3;
    for (int d = 0; d <= nfr; d++) {
        for (int idx = 0; idx < total; idx++) {
            int combo[4];
            int rem = idx;
            for (int k = nfr - 1; k >= 0; k--) {
                combo[k] = vals[rem % 3];
                rem /= 3;
            }
            int dist = 0;
            for (int k = 0; k < nfr; k++) dist += combo[k] != pred[fr[k]];
            if (dist != d) continue;
            for (int i = 0; i < 4; i++) s[i] = FREE;
            for (int k = 0; k < nfr; k++) s[fr[k]] = combo[k];
            TRY_CANDIDATE();
        }
    }
#undef TRY_CANDIDATE
    return 1;
}

/* _partial: 0 found (g, v), 1 None, 2 raises */
static int partial(double rows[4][3], const double minv[6], const double vstar[3], double h, const double lo[4],
                   const double hi[4], const SetInfo *in, double g[4], double vout[3])
{
    double i00 = minv[0], i01 = minv[1], i02 = minv[2], i11 = minv[3], i12 = minv[4], i22 = minv[5];
    for (int i = 0; i < 4; i++) g[i] = 0.0;
    double f0 = 0.0, f1 = 0.0, f2 = 0.0;
    for (int t = 0; t < in->ns; t++) {
        int i = in->sl[t];
        double gi = g[i] = in->pos[t] ? lo[i] : hi[i];
        const double *r = rows[i];
        gi *= h;
        f0 += r[0] * gi;
        f1 += r[1] * gi;
        f2 += r[2] * gi;
    }
    double v0 = vstar[0] + i00 * f0 + i01 * f1 + i02 * f2;
    double v1 = vstar[1] + i01 * f0 + i11 * f1 + i12 * f2;
    double v2 = vstar[2] + i02 * f0 + i12 * f1 + i22 * f2;
    double ys[3][3];
    int n = in->n;
    for (int k = 0; k < n; k++) {
        const double *r = rows[in->S[k]];
        double r0 = r[0], r1 = r[1], r2 = r[2];
        ys[k][0] = i00 * r0 + i01 * r1 + i02 * r2;
        ys[k][1] = i01 * r0 + i11 * r1 + i12 * r2;
        ys[k][2] = i02 * r0 + i12 * r1 + i22 * r2;
    }
    double lam[3];
    if (n == 1) {
        const double *r = rows[in->S[0]];
        const double *y = ys[0];
        double a = h * (r[0] * y[0] + r[1] * y[1] + r[2] * y[2]);
        if (!(a > 0.0)) return 1;
        lam[0] = -(r[0] * v0 + r[1] * v1 + r[2] * v2) / a;
    } else if (n == 2) {
        const double *pp = rows[in->S[0]], *qq = rows[in->S[1]];
        double p0 = pp[0], p1 = pp[1], p2 = pp[2], q0 = qq[0], q1 = qq[1], q2 = qq[2];
        double y00 = ys[0][0], y01 = ys[0][1], y02 = ys[0][2], y10 = ys[1][0], y11 = ys[1][1], y12 = ys[1][2];
        double a = h * (p0 * y00 + p1 * y01 + p2 * y02);
        double b = h * (p0 * y10 + p1 * y11 + p2 * y12);
        double c = h * (q0 * y00 + q1 * y01 + q2 * y02);
        double d = h * (q0 * y10 + q1 * y11 + q2 * y12);
        double det = a * d - b * c;
        if (!(fabs(det) > 1e-12 * (fabs(a * d) + fabs(b * c)))) return 1;
        double e0 = -(p0 * v0 + p1 * v1 + p2 * v2);
        double e1 = -(q0 * v0 + q1 * v1 + q2 * v2);
        lam[0] = (e0 * d - b * e1) / det;
        lam[1] = (a * e1 - c * e0) / det;
    } else {
        double A[3][3], rhs[3];
        for (int a = 0; a < n; a++) {
            const double *r = rows[in->S[a]];
            for (int k = 0; k < n; k++) A[a][k] = h * (r[0] * ys[k][0] + r[1] * ys[k][1] + r[2] * ys[k][2]);
            rhs[a] = -(r[0] * v0 + r[1] * v1 + r[2] * v2);
        }
        int rc = solve_small(n, A, rhs, lam);
        if (rc) return rc;
    }
    for (int k = 0; k < n; k++) {
        int i = in->S[k];
        double lk = lam[k];
        double loi = lo[i], hii = hi[i];
        double tol = TOL_G_REL * (hii - loi) + 1e-15;
        if (!(loi - tol <= lk && lk <= hii + tol)) return 1;
        g[i] = lk;
        double hl = h * lk;
        v0 += ys[k][0] * hl;
        v1 += ys[k][1] * hl;
        v2 += ys[k][2] * hl;
    }
    double scale = 1e-10 * (fabs(vstar[0]) + fabs(vstar[1]) + fabs(vstar[2]));
    for (int t = 0; t < in->ns; t++) {
        const double *r = rows[in->sl[t]];
        double u = r[0] * v0 + r[1] * v1 + r[2] * v2;
        double tol_u = TOL_U + scale * (fabs(r[0]) + fabs(r[1]) + fabs(r[2]));
        if (in->pos[t] ? (u < -tol_u) : (u > tol_u)) return 1;
    }
    if (n >= 3) {
        vout[0] = vout[1] = vout[2] = 0.0;
    } else {
        vout[0] = v0; vout[1] = v1; vout[2] = v2;
    }
    return 0;
}

/* solve_step: 0 ok (g, hint updated, *locked, v), 1 the reference raises (ArithmeticError or a
 * division by zero) */
static int solve_step(double rows[4][3], const double minv[6], const double vstar[3], double h, const double lo[4],
                      const double hi[4], const double R[3], int *has_hint, int hint[4], PinvCache *cache,
                      const int freem_static[4], double g[4], int *locked, double vout[3])
{
    if (*has_hint) {
        SetInfo in;
        set_info(hint, &in);
        if (in.n == 4) {
            double tol_g[4];
            for (int i = 0; i < 4; i++) tol_g[i] = TOL_G_REL * (hi[i] - lo[i]) + 1e-15;
            double b[3] = {-R[0] / h, -R[1] / h, -R[2] / h};
            int rc = all_stuck(rows, b, lo, hi, tol_g, cache, g);
            if (rc == 2) return 1;
            if (rc == 0) {
                *locked = 1;
                vout[0] = vout[1] = vout[2] = 0.0;
                return 0;
            }
        } else {
            int same = 1;
            for (int i = 0; i < 4; i++)
                if (in.freem[i] != freem_static[i]) same = 0;
            if (same) {
                if (in.n == 0) {
                    double i00 = minv[0], i01 = minv[1], i02 = minv[2], i11 = minv[3], i12 = minv[4], i22 = minv[5];
                    double gg[4] = {0.0, 0.0, 0.0, 0.0};
                    double f0 = 0.0, f1 = 0.0, f2 = 0.0;
                    for (int t = 0; t < in.ns; t++) {
                        int i = in.sl[t];
                        double gi = gg[i] = in.pos[t] ? lo[i] : hi[i];
                        const double *r = rows[i];
                        gi *= h;
                        f0 += r[0] * gi;
                        f1 += r[1] * gi;
                        f2 += r[2] * gi;
                    }
                    double v0 = vstar[0] + i00 * f0 + i01 * f1 + i02 * f2;
                    double v1 = vstar[1] + i01 * f0 + i11 * f1 + i12 * f2;
                    double v2 = vstar[2] + i02 * f0 + i12 * f1 + i22 * f2;
                    int ok = 1;
                    for (int t = 0; t < in.ns; t++) {
                        const double *r = rows[in.sl[t]];
                        double u = r[0] * v0 + r[1] * v1 + r[2] * v2;
                        if (!(in.pos[t] ? u > 0.0 : u < 0.0)) { ok = 0; break; }
                    }
                    if (ok) {
                        for (int i = 0; i < 4; i++) g[i] = gg[i];
                        *locked = 0;
                        vout[0] = v0; vout[1] = v1; vout[2] = v2;
                        return 0;
                    }
                } else {
                    int rc = partial(rows, minv, vstar, h, lo, hi, &in, g, vout);
                    if (rc == 2) return 1;
                    if (rc == 0) {
                        *locked = in.n >= 3;
                        return 0;
                    }
                }
            }
        }
    }
    double i00 = minv[0], i01 = minv[1], i02 = minv[2], i11 = minv[3], i12 = minv[4], i22 = minv[5];
    double n0 = vstar[0], n1 = vstar[1], n2 = vstar[2];
    double b[3] = {-R[0] / h, -R[1] / h, -R[2] / h};
    double us[4], ys[4][3];
    for (int i = 0; i < 4; i++) {
        const double *a = rows[i];
        us[i] = a[0] * n0 + a[1] * n1 + a[2] * n2;
        ys[i][0] = i00 * a[0] + i01 * a[1] + i02 * a[2];
        ys[i][1] = i01 * a[0] + i11 * a[1] + i12 * a[2];
        ys[i][2] = i02 * a[0] + i12 * a[1] + i22 * a[2];
    }
    double G[4][4];
    for (int i = 0; i < 4; i++) {
        const double *a = rows[i];
        for (int j = i; j < 4; j++) {
            G[i][j] = h * (a[0] * ys[j][0] + a[1] * ys[j][1] + a[2] * ys[j][2]);
            G[j][i] = G[i][j];
        }
    }
    int s[4], lk = 0;
    int rc = solve_coupled(us, G, lo, hi, rows, b, *has_hint, hint, g, s, &lk);
    if (rc) return 1;
    *has_hint = 1;
    for (int i = 0; i < 4; i++) hint[i] = s[i];
    if (lk) {
        *locked = 1;
        vout[0] = vout[1] = vout[2] = 0.0;
        return 0;
    }
    for (int j = 0; j < 4; j++) {
        double gj = h * g[j];
        if (gj != 0.0 || isnan(gj)) {
            n0 += ys[j][0] * gj;
            n1 += ys[j][1] * gj;
            n2 += ys[j][2] * gj;
        }
    }
    *locked = 0;
    vout[0] = n0; vout[1] = n1; vout[2] = n2;
    return 0;
}

/* ------------------------------------------------------------------------- environment */
/* packed by munin_cli/fast/__init__.py pack_environment: [n_springs, n_wrenches, n_hands,
 * springs (k, L0, ax, ay) ..., wrenches (kind, 7 values) ..., hands (k0, k1, k2, d0, d1, d2,
 * npts, t[npts], th[npts], x[npts], y[npts]) ...] */
static double interp(double x, const double *xp, const double *fp, long n)
{
    /* numpy.interp for one x (numpy/_core/src/multiarray/compiled_base.c arr_interp) */
    if (n == 1) return fp[0]; /* left, right and fp[0] are all fp[0] */
    if (isnan(x)) return x;
    long j;
    if (x > xp[n - 1]) return fp[n - 1];
    if (x < xp[0]) return fp[0];
    if (x == xp[n - 1]) return fp[n - 1];
    long lo = 0, hi = n - 1; /* xp[lo] <= x < xp[hi] */
    while (hi - lo > 1) {
        long mid = lo + (hi - lo) / 2;
        if (x >= xp[mid]) lo = mid;
        else hi = mid;
    }
    j = lo;
    if (xp[j] == x) return fp[j];
    double slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j]);
    double r = slope * (x - xp[j]) + fp[j];
    if (isnan(r)) {
        r = slope * (x - xp[j + 1]) + fp[j + 1];
        if (isnan(r) && fp[j] == fp[j + 1]) r = fp[j];
    }
    return r;
}

/* Environment.wrench; returns 1 where the reference raises (division by zero) */
static int env_wrench(const double *env, double t, const double p[3], const double pd[3], double W[3])
{
    double tz = 0.0, fx = 0.0, fy = 0.0;
    double x = p[1], y = p[2];
    long ns = (long)env[0], nw = (long)env[1], nh = (long)env[2];
    const double *e = env + 3;
    for (long i = 0; i < ns; i++, e += 4) {
        double k = e[0], L0 = e[1];
        double dx = x - e[2], dy = y - e[3];
        double a, b;
        if (L0 == 0.0) {
            a = -k * dx;
            b = -k * dy;
        } else {
            double d = sqrt(dx * dx + dy * dy);
            if (d == 0.0) {
                a = 0.0;
                b = 0.0;
            } else {
                double f = -k * (d - L0) / d;
                a = f * dx;
                b = f * dy;
            }
        }
        fx += a;
        fy += b;
    }
    for (long i = 0; i < nw; i++, e += 8) {
        int kind = (int)e[0];
        double a = 0.0, b = 0.0, c = 0.0;
        if (kind == 1) { /* step: w0 w1 w2 t_on t_off */
            if (e[4] <= t && t < e[5]) { a = e[1]; b = e[2]; c = e[3]; }
        } else if (kind == 2) { /* ramp: w0 w1 w2 t_start t_end */
            if (!(t <= e[4])) {
                double s;
                if (t >= e[5]) s = 1.0;
                else {
                    double den = e[5] - e[4];
                    if (den == 0.0) return 1;
                    s = (t - e[4]) / den;
                }
                a = s * e[1]; b = s * e[2]; c = s * e[3];
            }
        } else { /* chirp: a0 a1 a2 f0 f1 duration t_start */
            double tau = t - e[7];
            if (!(tau < 0.0 || tau > e[6])) {
                if (e[6] == 0.0) return 1;
                double s = sin(2.0 * M_PI * (e[4] * tau + 0.5 * (e[5] - e[4]) * tau * tau / e[6]));
                a = s * e[1]; b = s * e[2]; c = s * e[3];
            }
        }
        tz += a;
        fx += b;
        fy += c;
    }
    for (long i = 0; i < nh; i++) {
        const double *k = e, *d = e + 3;
        long n = (long)e[6];
        const double *tt = e + 7, *c0 = tt + n, *c1 = c0 + n, *c2 = c1 + n;
        double tg0 = interp(t, tt, c0, n), tg1 = interp(t, tt, c1, n), tg2 = interp(t, tt, c2, n);
        double tv0 = 0.0, tv1 = 0.0, tv2 = 0.0;
        if (!(n < 2 || t < tt[0] || t >= tt[n - 1])) {
            /* searchsorted(t, tt, side="right") - 1 */
            long lo = 0, hi = n; /* first index with tt[idx] > t */
            while (lo < hi) {
                long mid = lo + (hi - lo) / 2;
                if (tt[mid] <= t) lo = mid + 1;
                else hi = mid;
            }
            long j = lo - 1;
            double dt = tt[j + 1] - tt[j];
            if (dt == 0.0) return 1;
            tv0 = (c0[j + 1] - c0[j]) / dt;
            tv1 = (c1[j + 1] - c1[j]) / dt;
            tv2 = (c2[j + 1] - c2[j]) / dt;
        }
        tz += k[0] * (tg0 - p[0]) + d[0] * (tv0 - pd[0]);
        fx += k[1] * (tg1 - p[1]) + d[1] * (tv1 - pd[1]);
        fy += k[2] * (tg2 - p[2]) + d[2] * (tv2 - pd[2]);
        e += 7 + 4 * n;
    }
    W[0] = tz;
    W[1] = fx;
    W[2] = fy;
    return 0;
}

/* ------------------------------------------------------------------------- plant */
typedef struct {
    double side, bx, by, L1, d12, h1, es, i2;
} KinLeg;

typedef struct {
    double p[3], v[3], a[3], a_prev[3], fric[4], work[3], q[4], qd[4];
    long long n;
    int has_hint, hint[4];
    int core_valid;
    double key[6], rows[4][3], m[6], C[3];
    PinvCache pinv;
    long noise_idx; /* next row of the noise block (NOISE_BLOCK: used up) */
    double noise_row[4];
    int w_valid;
    double w[3];
} PlantState;

typedef struct {
    PyObject_HEAD
    CoreC core_t;       /* MuninModel._core_shifted (M + h J^T B J), no angles */
    KinLeg kin[4];      /* the true model's _kc (leg order), for _end_kinematics */
    double r;           /* ee half length */
    double h;
    int nsub;
    double b[4];
    int visc, dry, decoupled, quantized, env_on, noise_on;
    double lo_static[4], hi_static[4];
    double strib[4][4]; /* -F+, F-, ratio - 1, Stribeck velocity */
    int freem[4];
    double cpos[4], cneg[4], ratio[4], vs[4];
    double K1[4], q0[4], range;
    double cpr, phase[4], rad_per_count;
    PlantState st;
    Py_buffer noise;
    int noise_set;
    Py_buffer envbuf;
    int env_set;
    Py_buffer cbuf, qbuf; /* int64 (4,) counts, float64 (4,) angles: read() fills them */
    int bufs_set;
} PlantObject;

static void plant_release(PlantObject *self)
{
    if (self->noise_set) { PyBuffer_Release(&self->noise); self->noise_set = 0; }
    if (self->env_set) { PyBuffer_Release(&self->envbuf); self->env_set = 0; }
    if (self->bufs_set) { PyBuffer_Release(&self->cbuf); PyBuffer_Release(&self->qbuf); self->bufs_set = 0; }
}

static void Plant_dealloc(PlantObject *self)
{
    plant_release(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int get_int(PyObject *d, const char *key, int *out)
{
    PyObject *o = PyDict_GetItemString(d, key);
    if (o == NULL) { PyErr_Format(PyExc_KeyError, "%s", key); return -1; }
    long v = PyLong_AsLong(o);
    if (v == -1 && PyErr_Occurred()) return -1;
    *out = (int)v;
    return 0;
}

static int get_double(PyObject *d, const char *key, double *out)
{
    PyObject *o = PyDict_GetItemString(d, key);
    if (o == NULL) { PyErr_Format(PyExc_KeyError, "%s", key); return -1; }
    double v = PyFloat_AsDouble(o);
    if (v == -1.0 && PyErr_Occurred()) return -1;
    *out = v;
    return 0;
}

static int get_vec(PyObject *d, const char *key, double *out, Py_ssize_t n)
{
    PyObject *o = PyDict_GetItemString(d, key);
    if (o == NULL) { PyErr_Format(PyExc_KeyError, "%s", key); return -1; }
    return seq_doubles(o, out, n);
}

/* Plant(config dict): see munin_cli/fast/__init__.py plant_config */
static int Plant_init(PlantObject *self, PyObject *args, PyObject *kwds)
{
    PyObject *d;
    if (!PyArg_ParseTuple(args, "O!", &PyDict_Type, &d)) return -1;
    plant_release(self);
    memset(&self->st, 0, sizeof(self->st));
    PyObject *core_consts = PyDict_GetItemString(d, "core_consts");
    PyObject *core_groups = PyDict_GetItemString(d, "core_groups");
    PyObject *kc = PyDict_GetItemString(d, "kc");
    if (core_consts == NULL || core_groups == NULL || kc == NULL) {
        PyErr_SetString(PyExc_KeyError, "core_consts, core_groups, kc");
        return -1;
    }
    if (parse_core(&self->core_t, core_consts, core_groups, 0) < 0) return -1;
    if (!PyTuple_Check(kc) || PyTuple_GET_SIZE(kc) != 4) {
        PyErr_SetString(PyExc_ValueError, "kc: expected 4 legs");
        return -1;
    }
    for (int i = 0; i < 4; i++) {
        double v[8];
        if (seq_doubles(PyTuple_GET_ITEM(kc, i), v, 8) < 0) return -1;
        KinLeg *L = &self->kin[i];
        L->side = v[0]; L->bx = v[1]; L->by = v[2]; L->L1 = v[3]; L->d12 = v[4]; L->h1 = v[5]; L->es = v[6]; L->i2 = v[7];
    }
    double strib[16], fm[4];
    if (get_double(d, "r", &self->r) < 0 || get_double(d, "h", &self->h) < 0 || get_int(d, "nsub", &self->nsub) < 0
        || get_vec(d, "b", self->b, 4) < 0 || get_int(d, "visc", &self->visc) < 0 || get_int(d, "dry", &self->dry) < 0
        || get_int(d, "decoupled", &self->decoupled) < 0 || get_int(d, "quantized", &self->quantized) < 0
        || get_int(d, "env_on", &self->env_on) < 0 || get_int(d, "noise_on", &self->noise_on) < 0
        || get_vec(d, "lo_static", self->lo_static, 4) < 0 || get_vec(d, "hi_static", self->hi_static, 4) < 0
        || get_vec(d, "stribeck", strib, 16) < 0 || get_vec(d, "free", fm, 4) < 0 || get_vec(d, "cpos", self->cpos, 4) < 0
        || get_vec(d, "cneg", self->cneg, 4) < 0 || get_vec(d, "ratio", self->ratio, 4) < 0 || get_vec(d, "vs", self->vs, 4) < 0
        || get_vec(d, "K1", self->K1, 4) < 0 || get_vec(d, "q0", self->q0, 4) < 0 || get_double(d, "range", &self->range) < 0
        || get_double(d, "cpr", &self->cpr) < 0 || get_vec(d, "phase", self->phase, 4) < 0)
        return -1;
    for (int i = 0; i < 4; i++) {
        for (int k = 0; k < 4; k++) self->strib[i][k] = strib[4 * i + k];
        self->freem[i] = fm[i] != 0.0;
    }
    self->st.noise_idx = NOISE_BLOCK;
    return 0;
}

/* one semi-implicit substep (SimulatedMunin._substep); 1: the reference raises here */
static int substep(PlantObject *P, PlantState *s, const double tau[4], int *moved)
{
    double h = P->h;
    double hh = 0.5 * h;
    double th = s->p[0], x = s->p[1], y = s->p[2];
    double wt = s->v[0], vx = s->v[1], vy = s->v[2];
    double pm0 = th + hh * wt, pm1 = x + hh * vx, pm2 = y + hh * vy;
    double a[3] = {s->a[0], s->a[1], s->a[2]};
    int moving = wt != 0.0 || vx != 0.0 || vy != 0.0;
    double vm[3];
    if (moving) {
        const double *a2 = s->a_prev;
        vm[0] = wt + hh * (1.75 * a[0] - 0.75 * a2[0]);
        vm[1] = vx + hh * (1.75 * a[1] - 0.75 * a2[1]);
        vm[2] = vy + hh * (1.75 * a[2] - 0.75 * a2[2]);
    } else {
        vm[0] = vm[1] = vm[2] = 0.0;
    }
    double W0 = 0.0, W1 = 0.0, W2 = 0.0;
    if (P->env_on) {
        double pm[3] = {pm0, pm1, pm2}, W[3];
        if (env_wrench((const double *)P->envbuf.buf, ((double)s->n + 0.5) * h, pm, vm, W)) return 1;
        W0 = W[0]; W1 = W[1]; W2 = W[2];
    }
    if (!(s->core_valid && s->key[0] == pm0 && s->key[1] == pm1 && s->key[2] == pm2 && s->key[3] == vm[0]
          && s->key[4] == vm[1] && s->key[5] == vm[2])) {
        double qs[4];
        if (core_eval(&P->core_t, pm0, pm1, pm2, 1, vm[0], vm[1], vm[2], qs, s->rows, s->m, s->C)) return 1;
        s->core_valid = 1;
        s->key[0] = pm0; s->key[1] = pm1; s->key[2] = pm2; s->key[3] = vm[0]; s->key[4] = vm[1]; s->key[5] = vm[2];
        s->pinv.valid = 0;
    }
    double (*rows)[3] = s->rows;
    const double *m = s->m, *C = s->C;
    double r00 = rows[0][0], r01 = rows[0][1], r02 = rows[0][2];
    double r10 = rows[1][0], r11 = rows[1][1], r12 = rows[1][2];
    double r20 = rows[2][0], r21 = rows[2][1], r22 = rows[2][2];
    double r30 = rows[3][0], r31 = rows[3][1], r32 = rows[3][2];
    double t0 = tau[0], t1 = tau[1], t2 = tau[2], t3 = tau[3];
    double F0 = W0 - C[0] + r00 * t0 + r10 * t1 + r20 * t2 + r30 * t3;
    double F1 = W1 - C[1] + r01 * t0 + r11 * t1 + r21 * t2 + r31 * t3;
    double F2 = W2 - C[2] + r02 * t0 + r12 * t1 + r22 * t2 + r32 * t3;
    double m00 = m[0], m01 = m[1], m02 = m[2], m11 = m[3], m12 = m[4], m22 = m[5];
    double b0 = P->b[0], b1 = P->b[1], b2 = P->b[2], b3 = P->b[3];
    double u0, u1, u2, u3, R0, R1, R2;
    if (moving) {
        u0 = r00 * wt + r01 * vx + r02 * vy;
        u1 = r10 * wt + r11 * vx + r12 * vy;
        u2 = r20 * wt + r21 * vx + r22 * vy;
        u3 = r30 * wt + r31 * vx + r32 * vy;
        if (P->visc) {
            double e0 = b0 * u0, e1 = b1 * u1, e2 = b2 * u2, e3 = b3 * u3;
            F0 -= r00 * e0 + r10 * e1 + r20 * e2 + r30 * e3;
            F1 -= r01 * e0 + r11 * e1 + r21 * e2 + r31 * e3;
            F2 -= r02 * e0 + r12 * e1 + r22 * e2 + r32 * e3;
        }
        R0 = m00 * wt + m01 * vx + m02 * vy + h * F0;
        R1 = m01 * wt + m11 * vx + m12 * vy + h * F1;
        R2 = m02 * wt + m12 * vx + m22 * vy + h * F2;
    } else {
        u0 = u1 = u2 = u3 = 0.0;
        R0 = h * F0;
        R1 = h * F1;
        R2 = h * F2;
    }
    double c00 = m11 * m22 - m12 * m12;
    double c01 = m02 * m12 - m01 * m22;
    double c02 = m01 * m12 - m02 * m11;
    double c11 = m00 * m22 - m02 * m02;
    double c12 = m01 * m02 - m00 * m12;
    double c22 = m00 * m11 - m01 * m01;
    double det = m00 * c00 + m01 * c01 + m02 * c02;
    if (!(det > 0.0 && isfinite(det))) return 1;
    double inv = 1.0 / det;
    double minv[6] = {c00 * inv, c01 * inv, c02 * inv, c11 * inv, c12 * inv, c22 * inv};
    double i00 = minv[0], i01 = minv[1], i02 = minv[2], i11 = minv[3], i12 = minv[4], i22 = minv[5];
    double n0 = i00 * R0 + i01 * R1 + i02 * R2;
    double n1 = i01 * R0 + i11 * R1 + i12 * R2;
    double n2 = i02 * R0 + i12 * R1 + i22 * R2;
    double g[4] = {0.0, 0.0, 0.0, 0.0};
    if (P->dry) {
        double lo[4], hi[4];
        for (int k = 0; k < 4; k++) { lo[k] = P->lo_static[k]; hi[k] = P->hi_static[k]; }
        if (moving) {
            double us[4] = {u0, u1, u2, u3};
            for (int k = 0; k < 4; k++) {
                double u = us[k];
                if (u > 0.0) {
                    if (P->strib[k][3] == 0.0) return 1;
                    double z = u / P->strib[k][3];
                    lo[k] = P->strib[k][0] * (1.0 + P->strib[k][2] * exp(-z * z));
                } else if (u < 0.0) {
                    if (P->strib[k][3] == 0.0) return 1;
                    double z = u / P->strib[k][3];
                    hi[k] = P->strib[k][1] * (1.0 + P->strib[k][2] * exp(-z * z));
                }
            }
        }
        double vstar[3] = {n0, n1, n2}, R[3] = {R0, R1, R2}, vo[3];
        int locked = 0;
        if (h == 0.0) return 1;
        if (solve_step(rows, minv, vstar, h, lo, hi, R, &s->has_hint, s->hint, &s->pinv, P->freem, g, &locked, vo)) return 1;
        n0 = vo[0]; n1 = vo[1]; n2 = vo[2];
    }
    if (!(fabs(n0) < SPEED0 && fabs(n1) < SPEED1 && fabs(n2) < SPEED2)) return 1;
    if (!moving && n0 == 0.0 && n1 == 0.0 && n2 == 0.0) {
        for (int k = 0; k < 4; k++) s->fric[k] = g[k];
        for (int k = 0; k < 3; k++) { s->a_prev[k] = a[k]; s->a[k] = 0.0; }
        s->n += 1;
        return 0;
    }
    double w0 = r00 * n0 + r01 * n1 + r02 * n2;
    double w1 = r10 * n0 + r11 * n1 + r12 * n2;
    double w2 = r20 * n0 + r21 * n1 + r22 * n2;
    double w3 = r30 * n0 + r31 * n1 + r32 * n2;
    double f0 = g[0] - b0 * w0, f1 = g[1] - b1 * w1, f2 = g[2] - b2 * w2, f3 = g[3] - b3 * w3;
    s->fric[0] = f0; s->fric[1] = f1; s->fric[2] = f2; s->fric[3] = f3;
    double q0 = hh * (u0 + w0), q1 = hh * (u1 + w1), q2 = hh * (u2 + w2), q3 = hh * (u3 + w3);
    s->work[0] += t0 * q0 + t1 * q1 + t2 * q2 + t3 * q3;
    if (P->env_on) s->work[1] += hh * (W0 * (wt + n0) + W1 * (vx + n1) + W2 * (vy + n2));
    s->work[2] += f0 * q0 + f1 * q1 + f2 * q2 + f3 * q3;
    double ih = 1.0 / h;
    for (int k = 0; k < 3; k++) s->a_prev[k] = a[k];
    s->a[0] = (n0 - wt) * ih;
    s->a[1] = (n1 - vx) * ih;
    s->a[2] = (n2 - vy) * ih;
    s->p[0] = pm0 + hh * n0;
    s->p[1] = pm1 + hh * n1;
    s->p[2] = pm2 + hh * n2;
    s->v[0] = n0; s->v[1] = n1; s->v[2] = n2;
    s->n += 1;
    *moved = 1;
    return 0;
}

/* SimulatedMunin._end_kinematics; 1 where the reference raises */
static int end_kinematics(PlantObject *P, PlantState *s)
{
    double th = s->p[0], x = s->p[1], y = s->p[2];
    double wt = s->v[0], vx = s->v[1], vy = s->v[2];
    if (!isfinite(th + x + y + wt + vx + vy)) return 1;
    double c = cos(th), sn = sin(th);
    double ux = P->r * c, uy = P->r * sn;
    double lim = 1.0 / JINV_LIMIT;
    double qs[4], qd[4];
    for (int i = 0; i < 4; i++) {
        const KinLeg *L = &P->kin[i];
        double ox = L->side * ux, oy = L->side * uy;
        double dx = x + ox - L->bx, dy = y + oy - L->by;
        double rho2 = dx * dx + dy * dy;
        double rho = sqrt(rho2);
        double ca = rho > 0.0 ? (L->d12 + rho2) * L->h1 / rho : 2.0;
        if (!(-1.0 < ca && ca < 1.0)) return 1;
        double sa = L->es * sqrt(1.0 - ca * ca);
        double ex = dx / rho, ey = dy / rho;
        double cq = ex * ca - ey * sa;
        double sq = ey * ca + ex * sa;
        double fx = (dx - L->L1 * cq) * L->i2, fy = (dy - L->L1 * sq) * L->i2;
        double den = dx * fy - dy * fx;
        if (!(den > lim || den < -lim)) return 1;
        qs[i] = atan2(sq, cq);
        qd[i] = ((ox * fy - oy * fx) * wt + fx * vx + fy * vy) / den;
    }
    for (int i = 0; i < 4; i++) { s->q[i] = qs[i]; s->qd[i] = qd[i]; }
    return 0;
}

/* SimulatedMunin._substep_decoupled; 1 where the reference raises */
static int substep_decoupled(PlantObject *P, PlantState *s, const double tau[4])
{
    double h = P->h;
    double wm = 0.0, wf = 0.0;
    for (int i = 0; i < 4; i++) {
        double K = P->K1[i];
        double u = s->qd[i];
        double den = K + h * P->b[i];
        if (den == 0.0) return 1;
        double u_free = (K * u + h * tau[i]) / den;
        double un, g;
        if (P->dry) {
            double cpos = P->cpos[i], cneg = P->cneg[i], ratio = P->ratio[i], vs = P->vs[i];
            double lo, hi;
            if (u > 0.0) {
                if (vs == 0.0) return 1;
                lo = -cpos * (1.0 + (ratio - 1.0) * exp(-(u / vs) * (u / vs)));
                hi = cneg * ratio;
            } else if (u < 0.0) {
                if (vs == 0.0) return 1;
                lo = -cpos * ratio;
                hi = cneg * (1.0 + (ratio - 1.0) * exp(-(u / vs) * (u / vs)));
            } else {
                lo = -cpos * ratio;
                hi = cneg * ratio;
            }
            double G = h / den;
            if (u_free + G * lo > 0.0) {
                un = u_free + G * lo;
                g = lo;
            } else if (u_free + G * hi < 0.0) {
                un = u_free + G * hi;
                g = hi;
            } else {
                if (G == 0.0) return 1;
                un = 0.0;
                g = -u_free / G;
            }
        } else {
            un = u_free;
            g = 0.0;
        }
        s->fric[i] = g - P->b[i] * un;
        double dq = 0.5 * h * (u + un);
        double qn = s->q[i] + dq;
        if (!(isfinite(qn) && fabs(un) < SPEED0)) return 1;
        if (fabs(qn - P->q0[i]) > P->range) return 1;
        wm += tau[i] * dq;
        wf += s->fric[i] * dq;
        s->q[i] = qn;
        s->qd[i] = un;
    }
    s->work[0] += wm;
    s->work[2] += wf;
    s->n += 1;
    return 0;
}

/* step(tau, amplifier_enabled) -> 0 done, 1 needs a noise block (set_noise, then again), 2
 * the reference must run this control period (it raises there); nothing changes unless 0 */
static PyObject *Plant_step(PlantObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "step(tau, amplifier_enabled)");
        return NULL;
    }
    double t[4];
    if (seq_doubles(args[0], t, 4) < 0) {
        PyErr_Clear(); /* not four numbers: the reference says what is wrong */
        return PyLong_FromLong(RC_FALLBACK);
    }
    int amp = PyObject_IsTrue(args[1]);
    if (amp < 0) return NULL;
    PlantState s = self->st;
    double tau[4];
    if (self->noise_on) {
        if (!self->noise_set || s.noise_idx >= NOISE_BLOCK) return PyLong_FromLong(RC_NEED_NOISE);
        const double *row = (const double *)self->noise.buf + 4 * s.noise_idx;
        s.noise_idx += 1;
        if (amp) {
            for (int i = 0; i < 4; i++) { s.noise_row[i] = row[i]; tau[i] = t[i] + row[i]; }
        } else {
            for (int i = 0; i < 4; i++) { s.noise_row[i] = 0.0; tau[i] = t[i]; }
        }
    } else {
        for (int i = 0; i < 4; i++) tau[i] = t[i];
    }
    if (!isfinite(tau[0] + tau[1] + tau[2] + tau[3])) return PyLong_FromLong(RC_FALLBACK);
    s.w_valid = 0;
    if (self->decoupled) {
        for (int k = 0; k < self->nsub; k++)
            if (substep_decoupled(self, &s, tau)) return PyLong_FromLong(RC_FALLBACK);
        self->st = s;
        return PyLong_FromLong(RC_OK);
    }
    int moved = 0;
    for (int k = 0; k < self->nsub; k++)
        if (substep(self, &s, tau, &moved)) return PyLong_FromLong(RC_FALLBACK);
    if (moved) {
        if (end_kinematics(self, &s)) return PyLong_FromLong(RC_FALLBACK);
    } else {
        for (int i = 0; i < 4; i++) s.qd[i] = 0.0;
    }
    self->st = s;
    return PyLong_FromLong(RC_OK);
}

/* command(currents, enabled, current_limit, torque_per_amp, amplifier_enabled, applied_out) ->
 * code: SimDevice.command for finite set points (clip to the limit while enabled, zero
 * otherwise, into applied_out float64 (4,)) and step() with the torques torque_per_amp * applied.
 * code = 2 * step_rc + clipped; 8: not handled here (a set point not a finite number: the
 * caller's reference path latches the fault), nothing done. */
static PyObject *Plant_command(PlantObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "command(currents, enabled, limit, torque_per_amp, amplifier_enabled, applied_out)");
        return NULL;
    }
    double c[4];
    if (seq_doubles(args[0], c, 4) < 0) {
        PyErr_Clear();
        return PyLong_FromLong(8);
    }
    int enabled = PyObject_IsTrue(args[1]);
    double lim = PyFloat_AsDouble(args[2]);
    double k = PyFloat_AsDouble(args[3]);
    if (enabled < 0 || PyErr_Occurred()) return NULL;
    int clipped = 0;
    for (int i = 0; i < 4; i++) clipped |= c[i] > lim || c[i] < -lim;
    for (int i = 0; i < 4; i++)
        if (!isfinite(c[i])) return PyLong_FromLong(8);
    Py_buffer out;
    if (PyObject_GetBuffer(args[5], &out, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0) return NULL;
    if (out.len != 32 || strcmp(out.format, "d") != 0) {
        PyBuffer_Release(&out);
        PyErr_SetString(PyExc_ValueError, "applied_out: expected float64 (4,)");
        return NULL;
    }
    double *a = (double *)out.buf;
    for (int i = 0; i < 4; i++) {
        if (enabled) a[i] = c[i] > lim ? lim : (c[i] < -lim ? -lim : c[i]);
        else a[i] = 0.0;
    }
    PyObject *tau = PyTuple_New(4);
    if (tau == NULL) {
        PyBuffer_Release(&out);
        return NULL;
    }
    for (int i = 0; i < 4; i++) PyTuple_SET_ITEM(tau, i, PyFloat_FromDouble(a[i] * k));
    PyBuffer_Release(&out);
    PyObject *sargs[2] = {tau, args[4]};
    PyObject *rc = Plant_step(self, sargs, 2);
    Py_DECREF(tau);
    if (rc == NULL) return NULL;
    long r = PyLong_AsLong(rc);
    Py_DECREF(rc);
    return PyLong_FromLong(2 * r + clipped);
}

static PyObject *Plant_set_noise(PlantObject *self, PyObject *block)
{
    Py_buffer view;
    if (PyObject_GetBuffer(block, &view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return NULL;
    if (view.format == NULL || strcmp(view.format, "d") != 0 || view.len != (Py_ssize_t)(NOISE_BLOCK * 4 * sizeof(double))) {
        PyBuffer_Release(&view);
        PyErr_SetString(PyExc_ValueError, "noise block: expected float64 (NOISE_BLOCK, 4)");
        return NULL;
    }
    if (self->noise_set) PyBuffer_Release(&self->noise);
    self->noise = view;
    self->noise_set = 1;
    self->st.noise_idx = 0;
    Py_RETURN_NONE;
}

static PyObject *Plant_set_env(PlantObject *self, PyObject *arr)
{
    if (self->env_set) { PyBuffer_Release(&self->envbuf); self->env_set = 0; }
    if (arr == Py_None) {
        self->env_on = 0;
        Py_RETURN_NONE;
    }
    Py_buffer view;
    if (PyObject_GetBuffer(arr, &view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return NULL;
    if (view.format == NULL || strcmp(view.format, "d") != 0 || view.len < (Py_ssize_t)(3 * sizeof(double))) {
        PyBuffer_Release(&view);
        PyErr_SetString(PyExc_ValueError, "environment: expected a packed float64 array");
        return NULL;
    }
    self->envbuf = view;
    self->env_set = 1;
    self->env_on = 1;
    self->st.w_valid = 0;
    Py_RETURN_NONE;
}

static PyObject *Plant_bind(PlantObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "bind(counts int64 (4,), q float64 (4,), rad_per_count)");
        return NULL;
    }
    double rpc = PyFloat_AsDouble(args[2]);
    if (rpc == -1.0 && PyErr_Occurred()) return NULL;
    Py_buffer c, q;
    if (PyObject_GetBuffer(args[0], &c, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0) return NULL;
    if (PyObject_GetBuffer(args[1], &q, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0) {
        PyBuffer_Release(&c);
        return NULL;
    }
    if (c.itemsize != 8 || c.len != 32 || (strcmp(c.format, "l") != 0 && strcmp(c.format, "q") != 0) || q.len != 32
        || strcmp(q.format, "d") != 0) {
        PyBuffer_Release(&c);
        PyBuffer_Release(&q);
        PyErr_SetString(PyExc_ValueError, "bind: expected int64 (4,) and float64 (4,)");
        return NULL;
    }
    if (self->bufs_set) { PyBuffer_Release(&self->cbuf); PyBuffer_Release(&self->qbuf); }
    self->cbuf = c;
    self->qbuf = q;
    self->bufs_set = 1;
    self->rad_per_count = rpc;
    Py_RETURN_NONE;
}

/* the wrench at the current state with w_ext_true's cache; 1 where the reference raises */
static int plant_w(PlantObject *self, double W[3])
{
    PlantState *s = &self->st;
    if (!s->w_valid) {
        if (!self->env_on) {
            s->w[0] = s->w[1] = s->w[2] = 0.0;
        } else if (env_wrench((const double *)self->envbuf.buf, (double)s->n * self->h, s->p, s->v, s->w)) {
            return 1;
        }
        s->w_valid = 1;
    }
    W[0] = s->w[0]; W[1] = s->w[1]; W[2] = s->w[2];
    return 0;
}

/* read() -> (t_s, truth 21-tuple in TRUTH_COLUMNS order) or None (the reference must do it);
 * fills the bound counts and angle buffers as SimDevice.read does (no truth of the wrench
 * without an environment: zeros) */
static PyObject *Plant_read(PlantObject *self, PyObject *unused)
{
    PlantState *s = &self->st;
    if (!self->bufs_set) Py_RETURN_NONE;
    int64_t *cb = (int64_t *)self->cbuf.buf;
    double *qb = (double *)self->qbuf.buf;
    double k = self->cpr, rpc = self->rad_per_count;
    for (int i = 0; i < 4; i++) {
        if (self->quantized) {
            double f = floor(s->q[i] * k + self->phase[i]);
            if (!(fabs(f) < 9.0e15)) Py_RETURN_NONE;
            cb[i] = (int64_t)f;
            qb[i] = (double)cb[i] * rpc;
        } else {
            double cl = s->q[i] * k;
            double f = floor(cl + 0.5);
            if (!(fabs(f) < 9.0e15)) Py_RETURN_NONE;
            qb[i] = cl * rpc;
            cb[i] = (int64_t)f;
        }
    }
    PyObject *tv = PyTuple_New(21);
    if (tv == NULL) return NULL;
    int j = 0;
    if (self->decoupled) {
        for (; j < 9; j++) PyTuple_SET_ITEM(tv, j, PyFloat_FromDouble(NAN));
    } else {
        double W[3];
        if (plant_w(self, W)) {
            Py_DECREF(tv);
            Py_RETURN_NONE;
        }
        for (int i = 0; i < 3; i++) PyTuple_SET_ITEM(tv, j++, PyFloat_FromDouble(s->p[i]));
        for (int i = 0; i < 3; i++) PyTuple_SET_ITEM(tv, j++, PyFloat_FromDouble(s->v[i]));
        for (int i = 0; i < 3; i++) PyTuple_SET_ITEM(tv, j++, PyFloat_FromDouble(W[i]));
    }
    for (int i = 0; i < 4; i++) PyTuple_SET_ITEM(tv, j++, PyFloat_FromDouble(s->fric[i]));
    for (int i = 0; i < 4; i++) PyTuple_SET_ITEM(tv, j++, PyFloat_FromDouble(s->q[i]));
    for (int i = 0; i < 4; i++) PyTuple_SET_ITEM(tv, j++, PyFloat_FromDouble(s->qd[i]));
    PyObject *t = PyFloat_FromDouble((double)s->n * self->h);
    if (t == NULL) {
        Py_DECREF(tv);
        return NULL;
    }
    PyObject *out = PyTuple_Pack(2, t, tv);
    Py_DECREF(t);
    Py_DECREF(tv);
    return out;
}

/* w_ext() -> 3-tuple or None (the reference must do it) */
static PyObject *Plant_w_ext(PlantObject *self, PyObject *unused)
{
    double W[3];
    if (plant_w(self, W)) Py_RETURN_NONE;
    return tuple3(W[0], W[1], W[2]);
}

/* encoder_counts_list() -> 4 ints (quantized) or 4 floats, or None (the reference must) */
static PyObject *Plant_counts(PlantObject *self, PyObject *unused)
{
    PlantState *s = &self->st;
    PyObject *l = PyList_New(4);
    if (l == NULL) return NULL;
    for (int i = 0; i < 4; i++) {
        PyObject *v;
        if (self->quantized) {
            double f = floor(s->q[i] * self->cpr + self->phase[i]);
            if (!isfinite(f)) {
                Py_DECREF(l);
                Py_RETURN_NONE;
            }
            v = PyLong_FromDouble(f);
        } else {
            v = PyFloat_FromDouble(s->q[i] * self->cpr);
        }
        if (v == NULL) {
            Py_DECREF(l);
            return NULL;
        }
        PyList_SET_ITEM(l, i, v);
    }
    return l;
}

static PyObject *list_of(const double *v, int n)
{
    PyObject *l = PyList_New(n);
    if (l == NULL) return NULL;
    for (int i = 0; i < n; i++) PyList_SET_ITEM(l, i, PyFloat_FromDouble(v[i]));
    return l;
}

/* get_state() -> dict of the state (SimulatedMunin's attributes) */
static PyObject *Plant_get_state(PlantObject *self, PyObject *unused)
{
    PlantState *s = &self->st;
    PyObject *hint;
    if (s->has_hint) {
        hint = Py_BuildValue("(iiii)", s->hint[0], s->hint[1], s->hint[2], s->hint[3]);
    } else {
        hint = Py_NewRef(Py_None);
    }
    PyObject *w = s->w_valid ? tuple3(s->w[0], s->w[1], s->w[2]) : Py_NewRef(Py_None);
    PyObject *d = Py_BuildValue("{s:N,s:N,s:N,s:N,s:N,s:N,s:N,s:N,s:L,s:N,s:l,s:N,s:N}",
                                "p", list_of(s->p, 3), "v", list_of(s->v, 3), "a", list_of(s->a, 3),
                                "a_prev", list_of(s->a_prev, 3), "fric", list_of(s->fric, 4), "work", list_of(s->work, 3),
                                "q", list_of(s->q, 4), "qd", list_of(s->qd, 4), "n", s->n, "hint", hint,
                                "noise_idx", s->noise_idx, "noise_row", list_of(s->noise_row, 4), "w", w);
    return d;
}

static int dict_vec(PyObject *d, const char *key, double *out, Py_ssize_t n)
{
    PyObject *o = PyDict_GetItemString(d, key);
    if (o == NULL) return 0; /* absent: kept */
    return seq_doubles(o, out, n);
}

/* set_state(dict): the keys of get_state (absent ones are kept); caches cleared */
static PyObject *Plant_set_state(PlantObject *self, PyObject *d)
{
    if (!PyDict_Check(d)) {
        PyErr_SetString(PyExc_TypeError, "set_state(dict)");
        return NULL;
    }
    PlantState s = self->st;
    if (dict_vec(d, "p", s.p, 3) < 0 || dict_vec(d, "v", s.v, 3) < 0 || dict_vec(d, "a", s.a, 3) < 0
        || dict_vec(d, "a_prev", s.a_prev, 3) < 0 || dict_vec(d, "fric", s.fric, 4) < 0 || dict_vec(d, "work", s.work, 3) < 0
        || dict_vec(d, "q", s.q, 4) < 0 || dict_vec(d, "qd", s.qd, 4) < 0 || dict_vec(d, "noise_row", s.noise_row, 4) < 0)
        return NULL;
    PyObject *o = PyDict_GetItemString(d, "n");
    if (o != NULL) {
        s.n = PyLong_AsLongLong(o);
        if (s.n == -1 && PyErr_Occurred()) return NULL;
    }
    o = PyDict_GetItemString(d, "noise_idx");
    if (o != NULL) {
        s.noise_idx = PyLong_AsLong(o);
        if (s.noise_idx == -1 && PyErr_Occurred()) return NULL;
    }
    o = PyDict_GetItemString(d, "hint");
    if (o != NULL) {
        if (o == Py_None) {
            s.has_hint = 0;
        } else {
            double hv[4];
            if (seq_doubles(o, hv, 4) < 0) return NULL;
            s.has_hint = 1;
            for (int i = 0; i < 4; i++) s.hint[i] = (int)hv[i];
        }
    }
    o = PyDict_GetItemString(d, "w");
    if (o != NULL) {
        if (o == Py_None) {
            s.w_valid = 0;
        } else {
            if (seq_doubles(o, s.w, 3) < 0) return NULL;
            s.w_valid = 1;
        }
    }
    s.core_valid = 0;
    s.pinv.valid = 0;
    self->st = s;
    Py_RETURN_NONE;
}

static PyMethodDef Plant_methods[] = {
    {"step", (PyCFunction)(void (*)(void))Plant_step, METH_FASTCALL, "one control period"},
    {"command", (PyCFunction)(void (*)(void))Plant_command, METH_FASTCALL, "SimDevice.command, then step"},
    {"set_noise", (PyCFunction)Plant_set_noise, METH_O, "the next block of amplifier noise (torques)"},
    {"set_env", (PyCFunction)Plant_set_env, METH_O, "the packed environment (or None)"},
    {"bind", (PyCFunction)(void (*)(void))Plant_bind, METH_FASTCALL, "buffers read() fills"},
    {"read", (PyCFunction)Plant_read, METH_NOARGS, "(t_s, truth) and the bound buffers"},
    {"w_ext", (PyCFunction)Plant_w_ext, METH_NOARGS, "the environment's wrench now"},
    {"counts", (PyCFunction)Plant_counts, METH_NOARGS, "encoder_counts_list"},
    {"get_state", (PyCFunction)Plant_get_state, METH_NOARGS, "the state as a dict"},
    {"set_state", (PyCFunction)Plant_set_state, METH_O, "set the state from a dict"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject PlantType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "munin_cli.fast._kernels.Plant",
    .tp_basicsize = sizeof(PlantObject),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Plant_init,
    .tp_dealloc = (destructor)Plant_dealloc,
    .tp_methods = Plant_methods,
};

/* ------------------------------------------------------------------------- controller tick */
/* One tick of munin_cli/control/admittance.py AdmittanceController.step_pose for the thesis
 * design (Observer of munin_cli/control/observer.py, law _thesis_law, _apply without the
 * virtual model): observer estimate (filter B, direct form II transposed as Biquad.step),
 * model core (core_eval), Coriolis (complete / thesis difference / none), wrench estimate,
 * eq 2-42 and 5-4, minimum-norm torques (_solve_sym3), FrictionTable.torque_joint,
 * saturate_common, currents, observer update. The same operations in the same order as the
 * Python. The state stays in the Python objects (the observer's state lists, its filters' s1 and
 * s2, the TickOutput lists, the controller's p_ref / pdot_ref): read at the start of the tick,
 * written at its end, so the reference path, log_values and the linearization read the same
 * objects. Where the reference would raise (core, a zero determinant) nothing is written and
 * tick() returns None: the caller runs the reference on the same input. */
typedef struct {
    PyObject_HEAD
    PyObject *core;               /* the CoreObject of the controller's model */
    double l1[3], l2[3], Ts;
    int whole;
    double fb0, fb1, fb2, fa1, fa2;
    PyObject *filters[3];
    int fric;
    double *fv[4], *ft[4], *fs[4];
    long fn[4];
    double flo[4], fhi[4];
    double tlim, tpa;
    double kp[3], kd[3], imd[3];
    int coriolis, force_est, mass_comp;
    int have_mprev;
    double mprev[6];
    PyObject *lists[17];          /* see TICK_* */
    PyObject *out;                /* the TickOutput (saturation_gain) */
} TickObject;

enum { T_PREF, T_VREF, S_PHAT, S_V, S_EPREV, S_E, S_PDH, S_W, S_PDDH, S_ACC,
       O_P, O_PHAT, O_PDD, O_WC, O_TAU, O_TF, O_CUR };

static PyObject *str_s1, *str_s2, *str_sat;

static void tick_free_fric(TickObject *self)
{
    for (int j = 0; j < 4; j++) {
        PyMem_Free(self->fv[j]); PyMem_Free(self->ft[j]); PyMem_Free(self->fs[j]);
        self->fv[j] = self->ft[j] = self->fs[j] = NULL;
    }
}

static void Tick_dealloc(TickObject *self)
{
    Py_XDECREF(self->core);
    for (int i = 0; i < 3; i++) Py_XDECREF(self->filters[i]);
    for (int i = 0; i < 17; i++) Py_XDECREF(self->lists[i]);
    Py_XDECREF(self->out);
    tick_free_fric(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int get_list3(PyObject *l, double *out, Py_ssize_t n)
{
    if (PyList_GET_SIZE(l) != n) {
        PyErr_SetString(PyExc_ValueError, "controller state list changed size");
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *it = PyList_GET_ITEM(l, i);
        double v = PyFloat_CheckExact(it) ? PyFloat_AS_DOUBLE(it) : PyFloat_AsDouble(it);
        if (v == -1.0 && PyErr_Occurred()) return -1;
        out[i] = v;
    }
    return 0;
}

static int set_list(PyObject *l, const double *v, Py_ssize_t n)
{
    if (PyList_GET_SIZE(l) != n) {
        PyErr_SetString(PyExc_ValueError, "controller state list changed size");
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *f = PyFloat_FromDouble(v[i]);
        if (f == NULL) return -1;
        PyObject *old = PyList_GET_ITEM(l, i);
        PyList_SET_ITEM(l, i, f);
        Py_DECREF(old);
    }
    return 0;
}

static int attr_double(PyObject *o, PyObject *name, double *out)
{
    PyObject *v = PyObject_GetAttr(o, name);
    if (v == NULL) return -1;
    *out = PyFloat_AsDouble(v);
    Py_DECREF(v);
    return (*out == -1.0 && PyErr_Occurred()) ? -1 : 0;
}

static int set_attr_double(PyObject *o, PyObject *name, double v)
{
    PyObject *f = PyFloat_FromDouble(v);
    if (f == NULL) return -1;
    int rc = PyObject_SetAttr(o, name, f);
    Py_DECREF(f);
    return rc;
}

/* Tick(core, l1, l2, Ts, whole, (b0, b1, b2, a1, a2), filters, friction or None, torque_limit,
 *      torque_per_amp, lists (17), out); friction = 4 tuples (v knots, t knots, slopes, lo, hi) */
static int Tick_init(TickObject *self, PyObject *args, PyObject *kwds)
{
    PyObject *core, *l1, *l2, *coef, *filters, *fric, *lists, *out;
    int whole;
    double c[5];
    if (!PyArg_ParseTuple(args, "OOOdpOOOddOO", &core, &l1, &l2, &self->Ts, &whole, &coef, &filters, &fric, &self->tlim,
                          &self->tpa, &lists, &out))
        return -1;
    if (!PyObject_TypeCheck(core, &CoreType)) {
        PyErr_SetString(PyExc_TypeError, "expected a compiled Core");
        return -1;
    }
    if (seq_doubles(l1, self->l1, 3) < 0 || seq_doubles(l2, self->l2, 3) < 0 || seq_doubles(coef, c, 5) < 0) return -1;
    self->whole = whole;
    self->fb0 = c[0]; self->fb1 = c[1]; self->fb2 = c[2]; self->fa1 = c[3]; self->fa2 = c[4];
    if (!PyTuple_Check(filters) || PyTuple_GET_SIZE(filters) != 3 || !PyTuple_Check(lists) || PyTuple_GET_SIZE(lists) != 17) {
        PyErr_SetString(PyExc_ValueError, "expected 3 filters and 17 lists");
        return -1;
    }
    static const Py_ssize_t lens[17] = {3, 3, 3, 3, 3, 3, 3, 3, 3, 3, 3, 3, 3, 3, 4, 4, 4};
    for (int i = 0; i < 17; i++) {
        PyObject *l = PyTuple_GET_ITEM(lists, i);
        if (!PyList_CheckExact(l) || PyList_GET_SIZE(l) != lens[i]) {
            PyErr_Format(PyExc_ValueError, "list %d: expected a list of %zd", i, lens[i]);
            return -1;
        }
    }
    tick_free_fric(self);
    self->fric = fric != Py_None;
    if (self->fric) {
        if (!PyTuple_Check(fric) || PyTuple_GET_SIZE(fric) != 4) {
            PyErr_SetString(PyExc_ValueError, "expected 4 joints of friction knots");
            return -1;
        }
        for (int j = 0; j < 4; j++) {
            PyObject *jt = PyTuple_GET_ITEM(fric, j);
            if (!PyTuple_Check(jt) || PyTuple_GET_SIZE(jt) != 5) {
                PyErr_SetString(PyExc_ValueError, "expected (v, t, slopes, lo, hi)");
                return -1;
            }
            PyObject *v = PyTuple_GET_ITEM(jt, 0), *t = PyTuple_GET_ITEM(jt, 1), *s = PyTuple_GET_ITEM(jt, 2);
            Py_ssize_t n = PySequence_Size(v);
            if (n < 1 || PySequence_Size(t) != n || PySequence_Size(s) != n - 1) {
                PyErr_SetString(PyExc_ValueError, "friction knots: bad lengths");
                return -1;
            }
            self->fn[j] = (long)n;
            self->fv[j] = PyMem_Malloc(sizeof(double) * n);
            self->ft[j] = PyMem_Malloc(sizeof(double) * n);
            self->fs[j] = PyMem_Malloc(sizeof(double) * (n > 1 ? n - 1 : 1));
            if (!self->fv[j] || !self->ft[j] || !self->fs[j]) { PyErr_NoMemory(); return -1; }
            if (seq_doubles(v, self->fv[j], n) < 0 || seq_doubles(t, self->ft[j], n) < 0 || seq_doubles(s, self->fs[j], n - 1) < 0)
                return -1;
            self->flo[j] = PyFloat_AsDouble(PyTuple_GET_ITEM(jt, 3));
            self->fhi[j] = PyFloat_AsDouble(PyTuple_GET_ITEM(jt, 4));
            if (PyErr_Occurred()) return -1;
        }
    }
    Py_XSETREF(self->core, Py_NewRef(core));
    for (int i = 0; i < 3; i++) Py_XSETREF(self->filters[i], Py_NewRef(PyTuple_GET_ITEM(filters, i)));
    for (int i = 0; i < 17; i++) Py_XSETREF(self->lists[i], Py_NewRef(PyTuple_GET_ITEM(lists, i)));
    Py_XSETREF(self->out, Py_NewRef(out));
    self->have_mprev = 0;
    self->coriolis = 0; self->force_est = 1; self->mass_comp = 1;
    for (int i = 0; i < 3; i++) { self->kp[i] = 0.0; self->kd[i] = 0.0; self->imd[i] = 1.0; }
    return 0;
}

/* FrictionTable.torque_joint: bisect_right over the knots, then the segment or the ends */
static double fric_joint(const TickObject *T, int j, double x)
{
    const double *v = T->fv[j];
    long lo = 0, hi = T->fn[j];
    while (lo < hi) {
        long mid = (lo + hi) / 2;
        if (x < v[mid]) hi = mid;
        else lo = mid + 1;
    }
    long i = lo, n = T->fn[j];
    if (i == 0) return T->ft[j][0] + T->flo[j] * (x - v[0]);
    if (i == n) return T->ft[j][n - 1] + T->fhi[j] * (x - v[n - 1]);
    return T->ft[j][i - 1] + T->fs[j][i - 1] * (x - v[i - 1]);
}

/* _inv_sym3; 1 where the reference divides by zero */
static int inv_sym3(double a, double b, double c, double d, double e, double f, double r[3][3])
{
    double A = d * f - e * e;
    double B = c * e - b * f;
    double Cc = b * e - c * d;
    double det = a * A + b * B + c * Cc;
    double D = a * f - c * c;
    double E = b * c - a * e;
    double F = a * d - b * b;
    if (det == 0.0) return 1;
    double k = 1.0 / det;
    r[0][0] = A * k; r[0][1] = B * k; r[0][2] = Cc * k;
    r[1][0] = B * k; r[1][1] = D * k; r[1][2] = E * k;
    r[2][0] = Cc * k; r[2][1] = E * k; r[2][2] = F * k;
    return 0;
}

/* set_options(coriolis 0 complete / 1 thesis / 2 none, force_estimate, mass_compensation) */
static PyObject *Tick_set_options(TickObject *self, PyObject *args)
{
    int c, f, m;
    if (!PyArg_ParseTuple(args, "ipp", &c, &f, &m)) return NULL;
    self->coriolis = c; self->force_est = f; self->mass_comp = m;
    Py_RETURN_NONE;
}

/* set_gains(kp, kd, inv_md) */
static PyObject *Tick_set_gains(TickObject *self, PyObject *args)
{
    PyObject *kp, *kd, *imd;
    if (!PyArg_ParseTuple(args, "OOO", &kp, &kd, &imd)) return NULL;
    double a[3], b[3], c[3];
    if (seq_doubles(kp, a, 3) < 0 || seq_doubles(kd, b, 3) < 0 || seq_doubles(imd, c, 3) < 0) return NULL;
    memcpy(self->kp, a, sizeof a); memcpy(self->kd, b, sizeof b); memcpy(self->imd, c, sizeof c);
    Py_RETURN_NONE;
}

/* m_prev() -> 6-tuple or None; set_m_prev(6 numbers or None): the thesis Coriolis' last M */
static PyObject *Tick_m_prev(TickObject *self, PyObject *unused)
{
    if (!self->have_mprev) Py_RETURN_NONE;
    PyObject *t = PyTuple_New(6);
    if (t == NULL) return NULL;
    for (int i = 0; i < 6; i++) PyTuple_SET_ITEM(t, i, PyFloat_FromDouble(self->mprev[i]));
    return t;
}

static PyObject *Tick_set_m_prev(TickObject *self, PyObject *m)
{
    if (m == Py_None) {
        self->have_mprev = 0;
        Py_RETURN_NONE;
    }
    double v[6];
    if (seq_doubles(m, v, 6) < 0) return NULL;
    memcpy(self->mprev, v, sizeof v);
    self->have_mprev = 1;
    Py_RETURN_NONE;
}

static PyObject *Tick_tick(TickObject *self, PyObject *p)
{
    double P[3];
    if (seq_doubles(p, P, 3) < 0) {
        PyErr_Clear();
        Py_RETURN_NONE;
    }
    PyObject **L = self->lists;
    double ph[3], v[3], ep[3], pr[3], vr[3], s1[3], s2[3], tf[4];
    if (get_list3(L[S_PHAT], ph, 3) || get_list3(L[S_V], v, 3) || get_list3(L[S_EPREV], ep, 3) || get_list3(L[T_PREF], pr, 3)
        || get_list3(L[T_VREF], vr, 3) || get_list3(L[O_TF], tf, 4))
        return NULL;
    for (int i = 0; i < 3; i++)
        if (attr_double(self->filters[i], str_s1, &s1[i]) || attr_double(self->filters[i], str_s2, &s2[i])) return NULL;
    double th = P[0], x = P[1], y = P[2];
    if (!(isfinite(th) && isfinite(x) && isfinite(y))) Py_RETURN_NONE; /* the reference's math raises its own errors */
    const double Ts = self->Ts;
    /* observer phase 1 (Observer.estimate) */
    double e[3], pdh[3], acc[3];
    for (int i = 0; i < 3; i++) {
        double ei = P[i] - ph[i];
        e[i] = ei;
        pdh[i] = v[i] + self->l1[i] * ei;
        double d = self->l1[i] * (ei - ep[i]) / Ts;
        double u = self->whole ? self->l2[i] * ei + d : d;
        double yb = self->fb0 * u + s1[i];
        s1[i] = self->fb1 * u - self->fa1 * yb + s2[i];
        s2[i] = self->fb2 * u - self->fa2 * yb;
        acc[i] = self->whole ? yb : self->l2[i] * ei + yb;
    }
    /* model */
    double qs[4], rows[4][3], m[6], C[3] = {0.0, 0.0, 0.0};
    const CoreC *cc = &((CoreObject *)self->core)->c;
    int cor = self->coriolis;
    if (core_eval(cc, th, x, y, cor == 0, pdh[0], pdh[1], pdh[2], qs, rows, m, C)) Py_RETURN_NONE;
    if (cor != 0) {
        if (cor == 1 && self->have_mprev) {
            const double *mp = self->mprev;
            double k = 1.0 / Ts;
            double d[6];
            for (int j = 0; j < 6; j++) d[j] = (m[j] - mp[j]) * k;
            C[0] = d[0] * pdh[0] + d[1] * pdh[1] + d[2] * pdh[2];
            C[1] = d[1] * pdh[0] + d[3] * pdh[1] + d[4] * pdh[2];
            C[2] = d[2] * pdh[0] + d[4] * pdh[1] + d[5] * pdh[2];
        } else {
            C[0] = C[1] = C[2] = 0.0;
        }
    }
    double m00 = m[0], m01 = m[1], m02 = m[2], m11 = m[3], m12 = m[4], m22 = m[5];
    /* wrench estimate (Observer.wrench) */
    double W[3];
    W[0] = m00 * acc[0] + m01 * acc[1] + m02 * acc[2];
    W[1] = m01 * acc[0] + m11 * acc[1] + m12 * acc[2];
    W[2] = m02 * acc[0] + m12 * acc[1] + m22 * acc[2];
    double w[3] = {0.0, 0.0, 0.0};
    if (self->force_est) { w[0] = W[0]; w[1] = W[1]; w[2] = W[2]; }
    /* _thesis_law */
    const double *kp = self->kp, *kd = self->kd, *imd = self->imd;
    double wd0 = w[0] + kp[0] * (pr[0] - th) + kd[0] * (vr[0] - pdh[0]);
    double wd1 = w[1] + kp[1] * (pr[1] - x) + kd[1] * (vr[1] - pdh[1]);
    double wd2 = w[2] + kp[2] * (pr[2] - y) + kd[2] * (vr[2] - pdh[2]);
    double a[3] = {imd[0] * wd0, imd[1] * wd1, imd[2] * wd2};
    double c0, c1, c2;
    if (self->mass_comp) {
        c0 = m00 * a[0] + m01 * a[1] + m02 * a[2] + C[0] - w[0];
        c1 = m01 * a[0] + m11 * a[1] + m12 * a[2] + C[1] - w[1];
        c2 = m02 * a[0] + m12 * a[1] + m22 * a[2] + C[2] - w[2];
    } else {
        c0 = wd0 + C[0] - w[0];
        c1 = wd1 + C[1] - w[1];
        c2 = wd2 + C[2] - w[2];
    }
    /* _apply: minimum-norm torques */
    double g00 = 0.0, g01 = 0.0, g02 = 0.0, g11 = 0.0, g12 = 0.0, g22 = 0.0;
    for (int i = 0; i < 4; i++) {
        double r0 = rows[i][0], r1 = rows[i][1], r2 = rows[i][2];
        g00 += r0 * r0; g01 += r0 * r1; g02 += r0 * r2;
        g11 += r1 * r1; g12 += r1 * r2; g22 += r2 * r2;
    }
    double gi[3][3], Minv[3][3];
    if (inv_sym3(g00, g01, g02, g11, g12, g22, gi) || inv_sym3(m00, m01, m02, m11, m12, m22, Minv) || self->tpa == 0.0)
        Py_RETURN_NONE;
    double y0 = gi[0][0] * c0 + gi[0][1] * c1 + gi[0][2] * c2;
    double y1 = gi[1][0] * c0 + gi[1][1] * c1 + gi[1][2] * c2;
    double y2 = gi[2][0] * c0 + gi[2][1] * c1 + gi[2][2] * c2;
    double tau[4];
    for (int i = 0; i < 4; i++) tau[i] = rows[i][0] * y0 + rows[i][1] * y1 + rows[i][2] * y2;
    if (self->fric) {
        for (int i = 0; i < 4; i++) {
            double qd = rows[i][0] * pdh[0] + rows[i][1] * pdh[1] + rows[i][2] * pdh[2];
            tf[i] = fric_joint(self, i, qd);
            tau[i] += tf[i];
        }
    }
    /* saturate_common */
    double peak = fabs(tau[0]);
    for (int i = 1; i < 4; i++)
        if (fabs(tau[i]) > peak) peak = fabs(tau[i]);
    double s = 1.0;
    if (!(peak <= self->tlim || peak == 0.0)) {
        s = self->tlim / peak;
        for (int i = 0; i < 4; i++) tau[i] *= s;
    }
    if (s != 1.0)
        for (int i = 0; i < 4; i++) tf[i] *= s;
    double wc[3] = {s * c0, s * c1, s * c2};
    double cur[4];
    double kc = 1.0 / self->tpa;
    for (int i = 0; i < 4; i++) cur[i] = tau[i] * kc;
    /* observer phase 2 (Observer.update) */
    double r0 = wc[0], r1 = wc[1], r2 = wc[2];
    if (cor != 2) { r0 = wc[0] - C[0]; r1 = wc[1] - C[1]; r2 = wc[2] - C[2]; }
    double pdd[3], vn[3], phn[3];
    for (int i = 0; i < 3; i++) pdd[i] = Minv[i][0] * r0 + Minv[i][1] * r1 + Minv[i][2] * r2 + self->l2[i] * e[i];
    for (int i = 0; i < 3; i++) {
        vn[i] = v[i] + Ts * pdd[i];
        phn[i] = ph[i] + Ts * pdh[i];
    }
    /* write the state back */
    if (cor != 0) {
        memcpy(self->mprev, m, sizeof(double) * 6);
        self->have_mprev = 1;
    }
    if (set_list(L[O_P], P, 3) || set_list(L[O_PHAT], ph, 3) || set_list(L[S_E], e, 3) || set_list(L[S_PDH], pdh, 3)
        || set_list(L[S_ACC], acc, 3) || set_list(L[S_EPREV], e, 3) || set_list(L[S_W], W, 3) || set_list(L[O_PDD], a, 3)
        || set_list(L[O_TAU], tau, 4) || set_list(L[O_TF], tf, 4) || set_list(L[O_WC], wc, 3) || set_list(L[O_CUR], cur, 4)
        || set_list(L[S_PDDH], pdd, 3) || set_list(L[S_V], vn, 3) || set_list(L[S_PHAT], phn, 3)
        || set_attr_double(self->out, str_sat, s))
        return NULL;
    for (int i = 0; i < 3; i++)
        if (set_attr_double(self->filters[i], str_s1, s1[i]) || set_attr_double(self->filters[i], str_s2, s2[i])) return NULL;
    return Py_NewRef(L[O_CUR]);
}

/* log_values() -> AdmittanceSession.log_values' tuple (p_hat used, pdot_hat, w_ext_hat, p_ref,
 * pdot_ref, pddot_d, w_c, tau_fric_comp, saturation_gain) from the same objects */
static PyObject *Tick_log_values(TickObject *self, PyObject *unused)
{
    static const int order[8] = {O_PHAT, S_PDH, S_W, T_PREF, T_VREF, O_PDD, O_WC, O_TF};
    PyObject *t = PyTuple_New(26);
    if (t == NULL) return NULL;
    Py_ssize_t k = 0;
    for (int j = 0; j < 8; j++) {
        PyObject *l = self->lists[order[j]];
        Py_ssize_t n = PyList_GET_SIZE(l);
        if (k + n > 25) { Py_DECREF(t); PyErr_SetString(PyExc_ValueError, "log lists changed size"); return NULL; }
        for (Py_ssize_t i = 0; i < n; i++) PyTuple_SET_ITEM(t, k++, Py_NewRef(PyList_GET_ITEM(l, i)));
    }
    PyObject *s = PyObject_GetAttr(self->out, str_sat);
    if (s == NULL) { Py_DECREF(t); return NULL; }
    PyTuple_SET_ITEM(t, k++, s);
    if (k != 26) { Py_DECREF(t); PyErr_SetString(PyExc_ValueError, "log lists changed size"); return NULL; }
    return t;
}

static PyMethodDef Tick_methods[] = {
    {"tick", (PyCFunction)Tick_tick, METH_O, "AdmittanceController.step_pose (thesis design), compiled; None: run the reference"},
    {"log_values", (PyCFunction)Tick_log_values, METH_NOARGS, "AdmittanceSession.log_values"},
    {"set_options", (PyCFunction)Tick_set_options, METH_VARARGS, "coriolis code, force_estimate, mass_compensation"},
    {"set_gains", (PyCFunction)Tick_set_gains, METH_VARARGS, "kp, kd, inv_md"},
    {"m_prev", (PyCFunction)Tick_m_prev, METH_NOARGS, "the thesis Coriolis' last mass matrix or None"},
    {"set_m_prev", (PyCFunction)Tick_set_m_prev, METH_O, "set it (None: none yet)"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject TickType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "munin_cli.fast._kernels.Tick",
    .tp_basicsize = sizeof(TickObject),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Tick_init,
    .tp_dealloc = (destructor)Tick_dealloc,
    .tp_methods = Tick_methods,
};

/* ------------------------------------------------------------------------- supervisor check */
/* munin_cli/session.py Supervisor.check for the usual tick: the status is the running (or,
 * motors not expected on, the idle) one, the angles and pose are plain finite floats and no
 * limit is crossed; then the speed history advances as the reference advances it and the call
 * returns None. Anything else (another status, a limit crossed, not plain numbers) goes to the
 * reference with the same history (written into the Supervisor's lists first, read back after),
 * which returns its reason and message. */
#define SUP_MAXW 64
typedef struct {
    PyObject_HEAD
    PyObject *running, *idle, *reference, *owner;
    double lo[3], hi[3], span, vmax, wmax, qdmax;
    long w;
    long long k;
    int hq[SUP_MAXW], hp[SUP_MAXW];
    double q[SUP_MAXW][4], p[SUP_MAXW][3];
} SupObject;

static PyObject *str_hist_q, *str_hist_p, *str_k;

static void Sup_dealloc(SupObject *self)
{
    Py_XDECREF(self->running); Py_XDECREF(self->idle); Py_XDECREF(self->reference); Py_XDECREF(self->owner);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* Supervise(running, idle, lo, hi, window, span_s, vmax, wmax, qdmax, reference, owner_weakref):
 * reference(owner, status, q, p[, enabled_expected]) is the plain-Python check */
static int Sup_init(SupObject *self, PyObject *args, PyObject *kwds)
{
    PyObject *running, *idle, *lo, *hi, *ref, *owner;
    long w;
    if (!PyArg_ParseTuple(args, "OOOOlddddOO", &running, &idle, &lo, &hi, &w, &self->span, &self->vmax, &self->wmax, &self->qdmax,
                          &ref, &owner))
        return -1;
    if (w < 1 || w > SUP_MAXW) {
        PyErr_SetString(PyExc_ValueError, "speed window out of range for the compiled check");
        return -1;
    }
    if (seq_doubles(lo, self->lo, 3) < 0 || seq_doubles(hi, self->hi, 3) < 0) return -1;
    self->w = w;
    self->k = 0;
    memset(self->hq, 0, sizeof self->hq);
    memset(self->hp, 0, sizeof self->hp);
    Py_XSETREF(self->running, Py_NewRef(running));
    Py_XSETREF(self->idle, Py_NewRef(idle));
    Py_XSETREF(self->reference, Py_NewRef(ref));
    Py_XSETREF(self->owner, Py_NewRef(owner));
    return 0;
}

static PyObject *Sup_reset(SupObject *self, PyObject *unused)
{
    self->k = 0;
    memset(self->hq, 0, sizeof self->hq);
    memset(self->hp, 0, sizeof self->hp);
    Py_RETURN_NONE;
}

static PyObject *sup_owner(SupObject *self);

/* the history into the owner's _hist_q, _hist_p (lists of tuples or None) and _k */
static int sup_export(SupObject *self)
{
    PyObject *lq = PyList_New(self->w), *lp = PyList_New(self->w), *k = PyLong_FromLongLong(self->k);
    if (lq == NULL || lp == NULL || k == NULL) goto fail;
    for (long i = 0; i < self->w; i++) {
        PyObject *a = Py_None, *b = Py_None;
        if (self->hq[i]) {
            a = PyTuple_New(4);
            if (a == NULL) goto fail;
            for (int j = 0; j < 4; j++) PyTuple_SET_ITEM(a, j, PyFloat_FromDouble(self->q[i][j]));
        } else Py_INCREF(a);
        PyList_SET_ITEM(lq, i, a);
        if (self->hp[i]) {
            b = tuple3(self->p[i][0], self->p[i][1], self->p[i][2]);
            if (b == NULL) goto fail;
        } else Py_INCREF(b);
        PyList_SET_ITEM(lp, i, b);
    }
    PyObject *own = sup_owner(self);
    if (own == NULL || PyObject_SetAttr(own, str_hist_q, lq) < 0 || PyObject_SetAttr(own, str_hist_p, lp) < 0
        || PyObject_SetAttr(own, str_k, k) < 0)
        goto fail;
    Py_DECREF(lq); Py_DECREF(lp); Py_DECREF(k);
    return 0;
fail:
    Py_XDECREF(lq); Py_XDECREF(lp); Py_XDECREF(k);
    return -1;
}

static int sup_import(SupObject *self)
{
    PyObject *own = sup_owner(self);
    if (own == NULL) return -1;
    PyObject *lq = PyObject_GetAttr(own, str_hist_q), *lp = PyObject_GetAttr(own, str_hist_p);
    PyObject *k = PyObject_GetAttr(own, str_k);
    int rc = -1;
    if (lq == NULL || lp == NULL || k == NULL) goto done;
    if (!PyList_Check(lq) || !PyList_Check(lp) || PyList_GET_SIZE(lq) != self->w || PyList_GET_SIZE(lp) != self->w) {
        PyErr_SetString(PyExc_ValueError, "supervisor history changed size");
        goto done;
    }
    long long kv = PyLong_AsLongLong(k);
    if (kv == -1 && PyErr_Occurred()) goto done;
    for (long i = 0; i < self->w; i++) {
        PyObject *a = PyList_GET_ITEM(lq, i), *b = PyList_GET_ITEM(lp, i);
        self->hq[i] = a != Py_None;
        if (self->hq[i] && seq_doubles(a, self->q[i], 4) < 0) goto done;
        self->hp[i] = b != Py_None;
        if (self->hp[i] && seq_doubles(b, self->p[i], 3) < 0) goto done;
    }
    self->k = kv;
    rc = 0;
done:
    Py_XDECREF(lq); Py_XDECREF(lp); Py_XDECREF(k);
    return rc;
}

static PyObject *sup_owner(SupObject *self)
{
    PyObject *o = PyWeakref_GetObject(self->owner); /* borrowed */
    if (o == NULL) return NULL;
    if (o == Py_None) {
        PyErr_SetString(PyExc_RuntimeError, "the supervisor is gone");
        return NULL;
    }
    return o;
}

static int sup_export(SupObject *self);
static int sup_import(SupObject *self);

static PyObject *sup_fallback(SupObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    PyObject *o = sup_owner(self);
    if (o == NULL) return NULL;
    Py_INCREF(o);
    PyObject *a[5] = {o, NULL, NULL, NULL, NULL};
    for (Py_ssize_t i = 0; i < nargs; i++) a[i + 1] = args[i];
    PyObject *r = NULL;
    if (sup_export(self) == 0) {
        r = PyObject_Vectorcall(self->reference, a, nargs + 1, NULL);
        if (sup_import(self) < 0) Py_CLEAR(r);
    }
    Py_DECREF(o);
    return r;
}

static int list_floats(PyObject *o, double *out, Py_ssize_t n)
{
    /* 1: not a list / tuple of n exact floats */
    if (!(PyList_CheckExact(o) || PyTuple_CheckExact(o)) || PySequence_Fast_GET_SIZE(o) != n) return 1;
    PyObject **it = PySequence_Fast_ITEMS(o);
    for (Py_ssize_t i = 0; i < n; i++) {
        if (!PyFloat_CheckExact(it[i])) return 1;
        out[i] = PyFloat_AS_DOUBLE(it[i]);
    }
    return 0;
}

/* check(status, q, p, enabled_expected=True) */
static PyObject *Sup_check(SupObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs < 3 || nargs > 4) {
        PyErr_SetString(PyExc_TypeError, "check(status, q, p, enabled_expected=True)");
        return NULL;
    }
    int en = 1;
    if (nargs == 4) {
        en = PyObject_IsTrue(args[3]);
        if (en < 0) return NULL;
    }
    if (args[0] != (en ? self->running : self->idle)) return sup_fallback(self, args, nargs);
    double q[4], p[3];
    int has_p = args[2] != Py_None;
    if (list_floats(args[1], q, 4) || (has_p && list_floats(args[2], p, 3))) return sup_fallback(self, args, nargs);
    if (!(isfinite(q[0]) && isfinite(q[1]) && isfinite(q[2]) && isfinite(q[3]))) return sup_fallback(self, args, nargs);
    long i = (long)(self->k % self->w);
    if (self->hq[i]) {
        const double *o = self->q[i];
        double dmax = fabs(q[0] - o[0]);
        for (int j = 1; j < 4; j++) {
            double d = fabs(q[j] - o[j]);
            if (d > dmax) dmax = d;
        }
        if (dmax > self->qdmax * self->span) return sup_fallback(self, args, nargs);
    }
    if (has_p) {
        double th = p[0], x = p[1], y = p[2];
        if (!(isfinite(th) && isfinite(x) && isfinite(y))) return sup_fallback(self, args, nargs);
        if (!(self->lo[0] <= th && th <= self->hi[0] && self->lo[1] <= x && x <= self->hi[1] && self->lo[2] <= y && y <= self->hi[2]))
            return sup_fallback(self, args, nargs);
        if (self->hp[i]) {
            const double *o = self->p[i];
            double dx = x - o[1], dy = y - o[2];
            double v = sqrt(dx * dx + dy * dy) / self->span;
            if (v > self->vmax) return sup_fallback(self, args, nargs);
            double wv = fabs(th - o[0]) / self->span;
            if (wv > self->wmax) return sup_fallback(self, args, nargs);
        }
        memcpy(self->p[i], p, sizeof p);
        self->hp[i] = 1;
    }
    memcpy(self->q[i], q, sizeof q);
    self->hq[i] = 1;
    self->k++;
    Py_RETURN_NONE;
}

static PyObject *Sup_export(SupObject *self, PyObject *unused)
{
    if (sup_export(self) < 0) return NULL;
    Py_RETURN_NONE;
}

static PyObject *Sup_import(SupObject *self, PyObject *unused)
{
    if (sup_import(self) < 0) return NULL;
    Py_RETURN_NONE;
}

static PyMethodDef Sup_methods[] = {
    {"check", (PyCFunction)(void (*)(void))Sup_check, METH_FASTCALL, "Supervisor.check, compiled"},
    {"reset", (PyCFunction)Sup_reset, METH_NOARGS, "empty history"},
    {"export", (PyCFunction)Sup_export, METH_NOARGS, "history into the Supervisor's attributes"},
    {"import_", (PyCFunction)Sup_import, METH_NOARGS, "history from the Supervisor's attributes"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject SupType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "munin_cli.fast._kernels.Supervise",
    .tp_basicsize = sizeof(SupObject),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Sup_init,
    .tp_dealloc = (destructor)Sup_dealloc,
    .tp_methods = Sup_methods,
};

/* ------------------------------------------------------------------------- oscillation detector */
/* munin_cli/oscillation.py OscillationWatch.step: the wrapped controller's step, then
 * _half_periods (velocity estimate, reference) and _windows / _close_window (commanded
 * currents, measured angles), line by line with the same operations in the same order. The
 * state lives here while the compiled step is bound; export() writes it into the
 * OscillationWatch's attributes (the reference's layout, so the Python code can go on from
 * it), import_() reads it back. A stop calls stop(owner, code, axis, x, y, n), the Python method
 * that composes the message and raises ControllerStop, with the numbers the reference puts in
 * its message. Inputs that are not plain (lists or tuples of floats, float64 vectors), or an
 * observer without state.pdot_hat, go to the reference (reference(owner, cmd, sample): the
 * rest of OscillationWatch.step after the controller's step) with the same state, which does
 * and raises what it always did. */
#define W_HALF 1
#define W_HELD 2
#define W_BUZZ 3
#define W_GROWTH 4

typedef struct {
    PyObject_HEAD
    PyObject *inner, *obs, *ref, *reference, *stop, *owner, *f64, *ndarray;
    /* constants (OscillationWatch.__init__) */
    long long n, max_half, quiet;
    double ts, di_max, growth, v_min, i_lim, half_growth, h[3], alpha;
    /* half-period state */
    int sign[3];
    double peak[3], prev[3], mean[3], ref_prev[3];
    long long prev_len[3], k0[3], tick, k_step, k_free;
    /* window state */
    long long k, alt, sat, held, rev_hist[4], jrev[4];
    int has_i, has_d, n_hist;
    double pi[4], pd[4], pq[4], v2, hist[4], v_prev, jsign[4];
    int py;  /* 1: the state is in the attributes, not plain (see watch_import); the reference runs */
    /* the Python type each float of the state has in the reference: 0 float, 1 numpy.float64 (a
     * result is a float64 when an operand is; it matters to the reference's arithmetic when an
     * input of another numpy type comes, which the reference then gets with these types) */
    unsigned char tpeak[3], tprev[3], tmean[3], tref[3], tpi[4], tpd[4], tpq[4], tv2;
} WatchObject;

static PyObject *str_state, *str_pdot_hat, *str_q_rad;

static void Watch_dealloc(WatchObject *self)
{
    Py_XDECREF(self->inner); Py_XDECREF(self->obs); Py_XDECREF(self->ref); Py_XDECREF(self->reference);
    Py_XDECREF(self->stop); Py_XDECREF(self->owner); Py_XDECREF(self->f64); Py_XDECREF(self->ndarray);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* Watch(step, observer or None, p_ref or None, (n, ts, di_max, growth, v_min, i_lim, half_growth,
 *       h0, h1, h2, max_half, alpha, quiet), reference, stop, owner_weakref, numpy.float64 or None,
 *       numpy.ndarray or None) */
static int Watch_init(WatchObject *self, PyObject *args, PyObject *kwds)
{
    PyObject *inner, *obs, *ref, *reference, *stop, *owner, *f64, *nda;
    long long n, max_half, quiet;
    double ts, di, gr, vm, il, hg, h0, h1, h2, al;
    if (!PyArg_ParseTuple(args, "OOO(LdddddddddLdL)OOOOO", &inner, &obs, &ref, &n, &ts, &di, &gr, &vm, &il, &hg, &h0, &h1, &h2,
                          &max_half, &al, &quiet, &reference, &stop, &owner, &f64, &nda))
        return -1;
    if (n < 2 || max_half < 1) {
        PyErr_SetString(PyExc_ValueError, "window or half-period length out of range");
        return -1;
    }
    self->n = n; self->max_half = max_half; self->quiet = quiet;
    self->ts = ts; self->di_max = di; self->growth = gr; self->v_min = vm; self->i_lim = il; self->half_growth = hg;
    self->h[0] = h0; self->h[1] = h1; self->h[2] = h2; self->alpha = al;
    Py_XSETREF(self->inner, Py_NewRef(inner));
    Py_XSETREF(self->obs, obs == Py_None ? NULL : Py_NewRef(obs));
    Py_XSETREF(self->ref, ref == Py_None ? NULL : Py_NewRef(ref));
    Py_XSETREF(self->reference, Py_NewRef(reference));
    Py_XSETREF(self->stop, Py_NewRef(stop));
    Py_XSETREF(self->owner, Py_NewRef(owner));
    Py_XSETREF(self->f64, f64 == Py_None ? NULL : Py_NewRef(f64));
    Py_XSETREF(self->ndarray, nda == Py_None || self->f64 == NULL ? NULL : Py_NewRef(nda));
    self->py = 1;  /* (until import_) */
    return 0;
}

/* n doubles from a list or tuple of floats (float or numpy.float64: the same arithmetic as the
 * reference's) or a one-dimensional C-contiguous float64 numpy.ndarray (not a subclass: its
 * items are numpy.float64); 1 (no exception set) for anything else */
static int watch_plain(WatchObject *W, PyObject *o, double *out, unsigned char *t, Py_ssize_t n)
{
    if (PyList_CheckExact(o) || PyTuple_CheckExact(o)) {
        if (PySequence_Fast_GET_SIZE(o) != n) return 1;
        PyObject **it = PySequence_Fast_ITEMS(o);
        for (Py_ssize_t i = 0; i < n; i++) {
            PyObject *v = it[i];
            if (PyFloat_CheckExact(v)) t[i] = 0;
            else if (W->f64 != NULL && (PyObject *)Py_TYPE(v) == W->f64) t[i] = 1;
            else return 1;
            out[i] = PyFloat_AS_DOUBLE(v);
        }
        return 0;
    }
    if (W->ndarray == NULL || (PyObject *)Py_TYPE(o) != W->ndarray) return 1;
    Py_buffer view;
    if (PyObject_GetBuffer(o, &view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
        PyErr_Clear();
        return 1;
    }
    int ok = view.format != NULL && strcmp(view.format, "d") == 0 && view.ndim == 1 && view.shape[0] == n
             && view.itemsize == (Py_ssize_t)sizeof(double);
    if (ok) {
        memcpy(out, view.buf, (size_t)n * sizeof(double));
        memset(t, 1, (size_t)n);  /* (its items are numpy.float64) */
    }
    PyBuffer_Release(&view);
    return ok ? 0 : 1;
}

static PyObject *watch_owner(WatchObject *self)
{
    PyObject *o = PyWeakref_GetObject(self->owner); /* borrowed */
    if (o == NULL) return NULL;
    if (o == Py_None) {
        PyErr_SetString(PyExc_RuntimeError, "the oscillation watch is gone");
        return NULL;
    }
    return o;
}

static PyObject *list_ll(const long long *v, int n)
{
    PyObject *l = PyList_New(n);
    if (l == NULL) return NULL;
    for (int i = 0; i < n; i++) {
        PyObject *x = PyLong_FromLongLong(v[i]);
        if (x == NULL) { Py_DECREF(l); return NULL; }
        PyList_SET_ITEM(l, i, x);
    }
    return l;
}

/* a float of the state as the reference holds it (float or numpy.float64) */
static PyObject *typed(WatchObject *W, double v, unsigned char t)
{
    PyObject *f = PyFloat_FromDouble(v);
    if (f == NULL || !t || W->f64 == NULL) return f;
    PyObject *r = PyObject_CallOneArg(W->f64, f);
    Py_DECREF(f);
    return r;
}

static PyObject *list_typed(WatchObject *W, const double *v, const unsigned char *t, int n)
{
    PyObject *l = PyList_New(n);
    if (l == NULL) return NULL;
    for (int i = 0; i < n; i++) {
        PyObject *x = typed(W, v[i], t[i]);
        if (x == NULL) { Py_DECREF(l); return NULL; }
        PyList_SET_ITEM(l, i, x);
    }
    return l;
}

static int set_owned(PyObject *o, const char *name, PyObject *v) /* steals v */
{
    if (v == NULL) return -1;
    int rc = PyObject_SetAttrString(o, name, v);
    Py_DECREF(v);
    return rc;
}

/* the state into the OscillationWatch's attributes */
static int watch_export(WatchObject *self)
{
    if (self->py) return 0;  /* the attributes are the state */
    PyObject *o = watch_owner(self);
    if (o == NULL) return -1;
    long long sg[3] = {self->sign[0], self->sign[1], self->sign[2]};
    if (set_owned(o, "_sign", list_ll(sg, 3)) || set_owned(o, "_peak", list_typed(self, self->peak, self->tpeak, 3))
        || set_owned(o, "_prev", list_typed(self, self->prev, self->tprev, 3)) || set_owned(o, "_prev_len", list_ll(self->prev_len, 3))
        || set_owned(o, "_k0", list_ll(self->k0, 3)) || set_owned(o, "_tick", PyLong_FromLongLong(self->tick))
        || set_owned(o, "_mean", list_typed(self, self->mean, self->tmean, 3))
        || set_owned(o, "_ref_prev", list_typed(self, self->ref_prev, self->tref, 3))
        || set_owned(o, "_k_step", PyLong_FromLongLong(self->k_step)) || set_owned(o, "_k_free", PyLong_FromLongLong(self->k_free))
        || set_owned(o, "_k", PyLong_FromLongLong(self->k)) || set_owned(o, "_alt", PyLong_FromLongLong(self->alt))
        || set_owned(o, "_has_i", PyBool_FromLong(self->has_i)) || set_owned(o, "_has_d", PyBool_FromLong(self->has_d))
        || set_owned(o, "_pi", list_typed(self, self->pi, self->tpi, 4)) || set_owned(o, "_pd", list_typed(self, self->pd, self->tpd, 4))
        || set_owned(o, "_pq", list_typed(self, self->pq, self->tpq, 4)) || set_owned(o, "_v2", typed(self, self->v2, self->tv2))
        || set_owned(o, "_hist", list_of(self->hist, 4)) || set_owned(o, "_rev_hist", list_ll(self->rev_hist, 4))
        || set_owned(o, "_jsign", list_of(self->jsign, 4)) || set_owned(o, "_jrev", list_ll(self->jrev, 4))
        || set_owned(o, "_n_hist", PyLong_FromLong(self->n_hist))
        || set_owned(o, "_sat", PyLong_FromLongLong(self->sat)) || set_owned(o, "_held", PyLong_FromLongLong(self->held))
        || set_owned(o, "_v_prev", PyFloat_FromDouble(self->v_prev)))
        return -1;
    return 0;
}

/* Reading the state back: 0 read, 1 not plain (the reference's state holds values whose
 * arithmetic is not the kernel's: a float32, an int beyond 2^53, a list of another size...; the
 * reference then goes on with it), -1 an error (an attribute missing). */
static int plain_num(WatchObject *W, PyObject *v, double *out, unsigned char *t)
{
    if (PyFloat_CheckExact(v)) *t = 0;
    else if (W->f64 != NULL && (PyObject *)Py_TYPE(v) == W->f64) *t = 1;
    else return 1;  /* (an int, a float32 ...: left by an input that was not plain) */
    *out = PyFloat_AS_DOUBLE(v);
    return 0;
}

static int get_attr(PyObject *o, const char *name, PyObject **out)
{
    *out = PyObject_GetAttrString(o, name);
    return *out == NULL ? -1 : 0;
}

static int get_d(WatchObject *W, PyObject *o, const char *name, double *out, unsigned char *t)
{
    PyObject *v;
    if (get_attr(o, name, &v)) return -1;
    int rc = plain_num(W, v, out, t);
    Py_DECREF(v);
    return rc;
}

static int get_ll(PyObject *o, const char *name, long long *out)
{
    PyObject *v;
    if (get_attr(o, name, &v)) return -1;
    int rc = 1;
    if (PyLong_CheckExact(v)) {
        int ovf;
        long long x = PyLong_AsLongLongAndOverflow(v, &ovf);
        if (x == -1 && PyErr_Occurred()) rc = -1;
        else if (!ovf && x > -(1LL << 62) && x < (1LL << 62)) { *out = x; rc = 0; }
    }
    Py_DECREF(v);
    return rc;
}

static int get_truth(PyObject *o, const char *name, int *out)
{
    PyObject *v;
    if (get_attr(o, name, &v)) return -1;
    int x = PyBool_Check(v) ? v == Py_True : -2;
    Py_DECREF(v);
    if (x == -2) return 1;
    *out = x;
    return 0;
}

static int get_vd(WatchObject *W, PyObject *o, const char *name, double *out, unsigned char *t, Py_ssize_t n)
{
    PyObject *v;
    if (get_attr(o, name, &v)) return -1;
    int rc = 0;
    if (!PyList_CheckExact(v) || PyList_GET_SIZE(v) != n) rc = 1;
    for (Py_ssize_t i = 0; i < n && rc == 0; i++) rc = plain_num(W, PyList_GET_ITEM(v, i), &out[i], &t[i]);
    Py_DECREF(v);
    return rc;
}

static int get_vll(PyObject *o, const char *name, long long *out, Py_ssize_t n)
{
    PyObject *v;
    if (get_attr(o, name, &v)) return -1;
    int rc = 0;
    if (!PyList_CheckExact(v) || PyList_GET_SIZE(v) != n) rc = 1;
    for (Py_ssize_t i = 0; i < n && rc == 0; i++) {
        PyObject *it = PyList_GET_ITEM(v, i);
        rc = 1;
        if (PyLong_CheckExact(it)) {
            int ovf;
            long long x = PyLong_AsLongLongAndOverflow(it, &ovf);
            if (x == -1 && PyErr_Occurred()) rc = -1;
            else if (!ovf && x > -(1LL << 62) && x < (1LL << 62)) { out[i] = x; rc = 0; }
        }
    }
    Py_DECREF(v);
    return rc;
}

/* the state from the OscillationWatch's attributes (all or nothing): 0 the kernel has it,
 * 1 not plain (self->py: the reference runs every tick on the attributes until they are
 * plain again), -1 an error */
static int watch_import(WatchObject *self)
{
    PyObject *o = watch_owner(self);
    if (o == NULL) return -1;
    double peak[3], prev[3], mean[3], ref_prev[3], pi[4], pd[4], pq[4], hist[4], v2, v_prev, js[4];
    unsigned char tpeak[3], tprev[3], tmean[3], tref[3], tpi[4], tpd[4], tpq[4], tv2, th[4], tvp, tjs[4];
    long long sg[3], prev_len[3], k0[3], tick, k_step, k_free, k, alt, nh, sat, held, rh[4], jr[4];
    int has_i, has_d, rc;
#define W_GET(call) do { if ((rc = (call)) != 0) goto out; } while (0)
    W_GET(get_vll(o, "_sign", sg, 3)); W_GET(get_vd(self, o, "_peak", peak, tpeak, 3)); W_GET(get_vd(self, o, "_prev", prev, tprev, 3));
    W_GET(get_vll(o, "_prev_len", prev_len, 3)); W_GET(get_vll(o, "_k0", k0, 3)); W_GET(get_ll(o, "_tick", &tick));
    W_GET(get_vd(self, o, "_mean", mean, tmean, 3)); W_GET(get_vd(self, o, "_ref_prev", ref_prev, tref, 3));
    W_GET(get_ll(o, "_k_step", &k_step)); W_GET(get_ll(o, "_k_free", &k_free)); W_GET(get_ll(o, "_k", &k)); W_GET(get_ll(o, "_alt", &alt));
    W_GET(get_truth(o, "_has_i", &has_i)); W_GET(get_truth(o, "_has_d", &has_d)); W_GET(get_vd(self, o, "_pi", pi, tpi, 4));
    W_GET(get_vd(self, o, "_pd", pd, tpd, 4)); W_GET(get_vd(self, o, "_pq", pq, tpq, 4)); W_GET(get_d(self, o, "_v2", &v2, &tv2));
    W_GET(get_vd(self, o, "_hist", hist, th, 4)); W_GET(get_vll(o, "_rev_hist", rh, 4));
    W_GET(get_vd(self, o, "_jsign", js, tjs, 4)); W_GET(get_vll(o, "_jrev", jr, 4)); W_GET(get_ll(o, "_n_hist", &nh)); W_GET(get_ll(o, "_sat", &sat));
    W_GET(get_ll(o, "_held", &held));
    W_GET(get_d(self, o, "_v_prev", &v_prev, &tvp));
#undef W_GET
    for (int i = 0; i < 3; i++)
        if (sg[i] < -1 || sg[i] > 1) rc = 1;
    if (nh < 0 || nh > 4) rc = 1;
    for (int i = 0; i < 4; i++)
        if (th[i] || tjs[i]) rc = 1;  /* (the reference's hist, jsign and v_prev are always floats) */
    if (tvp) rc = 1;
    if (rc) goto out;
    for (int i = 0; i < 3; i++) self->sign[i] = (int)sg[i];
    memcpy(self->peak, peak, sizeof peak); memcpy(self->prev, prev, sizeof prev);
    memcpy(self->mean, mean, sizeof mean); memcpy(self->ref_prev, ref_prev, sizeof ref_prev);
    memcpy(self->prev_len, prev_len, sizeof prev_len); memcpy(self->k0, k0, sizeof k0);
    self->tick = tick; self->k_step = k_step; self->k_free = k_free;
    self->k = k; self->alt = alt; self->sat = sat; self->held = held;
    self->has_i = has_i; self->has_d = has_d; self->n_hist = (int)nh;
    memcpy(self->pi, pi, sizeof pi); memcpy(self->pd, pd, sizeof pd); memcpy(self->pq, pq, sizeof pq);
    memcpy(self->hist, hist, sizeof hist);
    memcpy(self->rev_hist, rh, sizeof rh);
    memcpy(self->jsign, js, sizeof js);
    memcpy(self->jrev, jr, sizeof jr);
    self->v2 = v2; self->v_prev = v_prev;
    memcpy(self->tpeak, tpeak, 3); memcpy(self->tprev, tprev, 3); memcpy(self->tmean, tmean, 3); memcpy(self->tref, tref, 3);
    memcpy(self->tpi, tpi, 4); memcpy(self->tpd, tpd, 4); memcpy(self->tpq, tpq, 4);
    self->tv2 = tv2;
out:
    if (rc >= 0) self->py = rc;
    return rc;
}

/* the reference on this tick (after the controller's step), with the same state (exported
 * first unless the reference has it already) */
static PyObject *watch_fallback(WatchObject *self, PyObject *cmd, PyObject *sample)
{
    PyObject *o = watch_owner(self);
    if (o == NULL || watch_export(self) < 0) { Py_DECREF(cmd); return NULL; }
    Py_INCREF(o);
    PyObject *r = PyObject_CallFunctionObjArgs(self->reference, o, cmd, sample, NULL);
    Py_DECREF(o);
    /* the state as the reference left it, also when it raised */
    PyObject *et, *ev, *tb;
    PyErr_Fetch(&et, &ev, &tb);
    int rc = watch_import(self);
    if (et != NULL) {
        if (rc < 0) PyErr_Clear();
        PyErr_Restore(et, ev, tb);
    }
    if (r == NULL || rc < 0) {
        Py_XDECREF(r);
        Py_DECREF(cmd);
        return NULL;
    }
    Py_DECREF(r);
    return cmd;
}

/* a stop: the owner's stop(code, axis, x, y, n) raises ControllerStop */
static PyObject *watch_stop(WatchObject *self, PyObject *cmd, int code, int axis, double x, double y, long long n)
{
    Py_DECREF(cmd);
    PyObject *o = watch_owner(self);
    if (o == NULL) return NULL;
    Py_INCREF(o);
    PyObject *r = PyObject_CallFunction(self->stop, "OiiddL", o, code, axis, x, y, n);
    Py_DECREF(o);
    if (r != NULL) {
        Py_DECREF(r);
        PyErr_SetString(PyExc_RuntimeError, "the oscillation watch's stop did not raise");
    }
    return NULL;
}

/* step(sample) -> the wrapped controller's currents */
static PyObject *Watch_step(WatchObject *self, PyObject *sample)
{
    PyObject *cmd = PyObject_CallOneArg(self->inner, sample);
    if (cmd == NULL) return NULL;
    if (self->py) return watch_fallback(self, cmd, sample);
    double c[4], q[4], v[3], r[3];
    unsigned char tc[4], tq[4], tv[3], tr[3];
    /* the inputs first (reading them has no effect on the state): anything not plain goes to the reference */
    if (watch_plain(self, cmd, c, tc, 4)) return watch_fallback(self, cmd, sample);
    PyObject *qo = PyObject_GetAttr(sample, str_q_rad);
    if (qo == NULL) { PyErr_Clear(); return watch_fallback(self, cmd, sample); }
    int bad = watch_plain(self, qo, q, tq, 4);
    Py_DECREF(qo);
    if (bad) return watch_fallback(self, cmd, sample);
    if (self->obs != NULL) {
        PyObject *st = PyObject_GetAttr(self->obs, str_state);
        PyObject *pv = st == NULL ? NULL : PyObject_GetAttr(st, str_pdot_hat);
        Py_XDECREF(st);
        if (pv == NULL) { PyErr_Clear(); return watch_fallback(self, cmd, sample); }
        bad = watch_plain(self, pv, v, tv, 3);
        Py_DECREF(pv);
        if (bad || (self->ref != NULL && watch_plain(self, self->ref, r, tr, 3))) return watch_fallback(self, cmd, sample);
    }
    self->tick += 1;
    /* _half_periods */
    if (self->obs != NULL) {
        long long k = self->tick;
        const double ts = self->ts, a_m = self->alpha;
        for (int i = 0; i < 3; i++) {
            double m = self->mean[i] + a_m * (v[i] - self->mean[i]);
            self->mean[i] = m;
            unsigned char tm = self->tmean[i] | tv[i];
            self->tmean[i] = tm;
            double x = v[i] - m;
            unsigned char tx = tv[i] | tm;
            double hi = self->h[i];
            if (self->ref != NULL) {
                double ri = r[i];
                if (fabs(ri - self->ref_prev[i]) > hi * ts && k > 1) {
                    self->k_step = k;
                    self->k_free = k + self->quiet;
                }
                self->ref_prev[i] = ri;
                self->tref[i] = tr[i];
            }
            int s;
            if (x > hi) s = 1;
            else if (x < -hi) s = -1;
            else s = 0;
            if (s != 0 && s != self->sign[i]) {
                long long n = k - self->k0[i];
                if (self->sign[i] != 0 && n <= self->max_half && self->k0[i] > self->k_step && self->k0[i] >= self->k_free) {
                    self->prev[i] = self->peak[i];
                    self->tprev[i] = self->tpeak[i];
                } else {
                    self->prev[i] = 0.0;
                    self->tprev[i] = 0;
                }
                self->prev_len[i] = n;
                self->sign[i] = s;
                self->peak[i] = 0.0;
                self->tpeak[i] = 0;
                self->k0[i] = k;
            }
            if (s != 0 && s == self->sign[i]) {
                double a = x > 0 ? x : -x;
                if (a > self->peak[i]) {
                    self->peak[i] = a;
                    self->tpeak[i] = tx;
                    double p = self->prev[i];
                    if (p > 0.0 && a >= self->half_growth * p && k - self->k0[i] <= self->max_half)
                        return watch_stop(self, cmd, W_HALF, i, p, a, self->prev_len[i]);
                }
            }
        }
    }
    /* _windows */
    double *pi = self->pi, *pd = self->pd, *pq = self->pq;
    if (self->has_i) {
        double d0 = c[0] - pi[0], d1 = c[1] - pi[1], d2 = c[2] - pi[2], d3 = c[3] - pi[3];
        if (self->has_d) {
            double lim = self->di_max;
            if ((d0 * pd[0] < 0 && fabs(d0) > lim) || (d1 * pd[1] < 0 && fabs(d1) > lim) || (d2 * pd[2] < 0 && fabs(d2) > lim)
                || (d3 * pd[3] < 0 && fabs(d3) > lim))
                self->alt += 1;
        }
        pd[0] = d0; pd[1] = d1; pd[2] = d2; pd[3] = d3;
        for (int j = 0; j < 4; j++) self->tpd[j] = tc[j] | self->tpi[j];
        self->has_d = 1;
        double v0 = q[0] - pq[0], v1 = q[1] - pq[1], v2 = q[2] - pq[2], v3 = q[3] - pq[3];
        double a0 = fabs(v0), a1 = fabs(v1), a2 = fabs(v2), a3 = fabs(v3);
        double am = a0;
        int jm = 0;
        if (a1 > am) { am = a1; jm = 1; }
        if (a2 > am) { am = a2; jm = 2; }
        if (a3 > am) { am = a3; jm = 3; }
        self->v2 += am * am;
        self->tv2 |= tq[jm] | self->tpq[jm];
        double vj[4] = {v0, v1, v2, v3};
        for (int j = 0; j < 4; j++) {  /* each joint's own reversals */
            if (vj[j] != 0.0) {
                double sj = vj[j] > 0 ? 1.0 : -1.0;
                if (self->jsign[j] != 0.0 && sj != self->jsign[j]) self->jrev[j] += 1;
                self->jsign[j] = sj;
            }
        }
    }
    /* max(abs(c0), abs(c1), abs(c2), abs(c3)): the first of the largest (a NaN first stays) */
    double mx = fabs(c[0]);
    for (int j = 1; j < 4; j++)
        if (fabs(c[j]) > mx) mx = fabs(c[j]);
    if (mx >= self->i_lim) self->sat += 1;
    memcpy(pi, c, sizeof c);
    memcpy(pq, q, sizeof q);
    memcpy(self->tpi, tc, 4);
    memcpy(self->tpq, tq, 4);
    self->has_i = 1;
    self->k += 1;
    if (self->k >= self->n) {
        /* _close_window */
        long long alt = self->alt, nw = self->n, *jr = self->jrev;
        long long rev = jr[0];
        for (int j = 1; j < 4; j++)
            if (jr[j] > rev) rev = jr[j];
        jr[0] = jr[1] = jr[2] = jr[3] = 0;
        double vw = sqrt(self->v2 / (double)nw) / self->ts;
        int held = self->sat > nw / 2 && rev >= 2 && vw > self->v_min && vw >= 0.8 * self->v_prev;
        self->held = held ? self->held + 1 : 0;
        self->v_prev = vw;
        self->k = 0; self->alt = 0; self->v2 = 0.0; self->tv2 = 0; self->sat = 0;
        if (self->held >= 3) return watch_stop(self, cmd, W_HELD, 0, vw, 0.0, 0);
        if (alt > nw / 2) return watch_stop(self, cmd, W_BUZZ, 0, 0.0, 0.0, alt);
        double *h = self->hist;
        h[0] = h[1]; h[1] = h[2]; h[2] = h[3]; h[3] = vw;
        long long *rh = self->rev_hist;
        rh[0] = rh[1]; rh[1] = rh[2]; rh[2] = rh[3]; rh[3] = rev;
        self->n_hist = self->n_hist + 1 < 4 ? self->n_hist + 1 : 4;
        if (self->n_hist == 4 && h[3] > self->v_min && h[0] > 0 && h[1] >= self->growth * h[0] && h[2] >= self->growth * h[1]
            && h[3] >= self->growth * h[2] && rh[1] + rh[2] + rh[3] >= 2)
            return watch_stop(self, cmd, W_GROWTH, 0, h[0], h[3], 0);
    }
    return cmd;
}

static PyObject *Watch_export(WatchObject *self, PyObject *unused)
{
    if (watch_export(self) < 0) return NULL;
    Py_RETURN_NONE;
}

static PyObject *Watch_import(WatchObject *self, PyObject *unused)
{
    int rc = watch_import(self);
    if (rc < 0) return NULL;
    return PyBool_FromLong(rc == 0);
}

static PyMethodDef Watch_methods[] = {
    {"step", (PyCFunction)Watch_step, METH_O, "OscillationWatch.step, compiled"},
    {"export", (PyCFunction)Watch_export, METH_NOARGS, "the state into the OscillationWatch's attributes"},
    {"import_", (PyCFunction)Watch_import, METH_NOARGS,
     "the state from the OscillationWatch's attributes (False: not plain numbers, the reference goes on with them)"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject WatchType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "munin_cli.fast._kernels.Watch",
    .tp_basicsize = sizeof(WatchObject),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Watch_init,
    .tp_dealloc = (destructor)Watch_dealloc,
    .tp_methods = Watch_methods,
};

/* ------------------------------------------------------------------------- joint PD (control/joint_pd.py) */
/* JointPD.step_k of munin_cli/control/joint_pd.py (the friction sweeps' per-joint PD), the
 * same operations in the same order: the reference tables (n x 4 float64, C order) are the
 * Python object's own, held by buffer views for the kernel's life. */
typedef struct {
    PyObject_HEAD
    Py_buffer qtab, qdtab;
    int have_q, have_qd;
    Py_ssize_t n;
    double kp[4], kd[4], q_start[4];
    double alpha, ts, tpa, lim;
    long long lead;
    int has_prev;
    double q_prev[4], offset[4], qdot_hat[4], q_ref[4], qd_ref[4], tau[4], cur[4];
    double max_lag;          /* the tracking check (0 ticks: off) */
    long long lag_ticks, lag_n;
    int lag_joint;
    double lag_val;
} JPDObject;

static void jpd_reset(JPDObject *self)
{
    self->has_prev = 0;
    self->lag_n = 0;
    self->lag_joint = 0;
    self->lag_val = 0.0;
    for (int j = 0; j < 4; j++) {
        self->q_prev[j] = 0.0;
        self->offset[j] = 0.0;
        self->qdot_hat[j] = 0.0;
        self->q_ref[j] = 0.0;
        self->qd_ref[j] = 0.0;
        self->tau[j] = 0.0;
        self->cur[j] = 0.0;
    }
}

static int jpd_table(PyObject *o, Py_buffer *view, Py_ssize_t *n)
{
    if (PyObject_GetBuffer(o, view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return -1;
    if (view->format == NULL || strcmp(view->format, "d") != 0 || view->ndim != 2 || view->shape[1] != 4 || view->shape[0] < 1) {
        PyBuffer_Release(view);
        PyErr_SetString(PyExc_ValueError, "expected a C-ordered float64 table of shape (n, 4), n >= 1");
        return -1;
    }
    *n = view->shape[0];
    return 0;
}

static int JPD_init(JPDObject *self, PyObject *args, PyObject *kwds)
{
    PyObject *qt, *qdt, *kp, *kd, *q0;
    double alpha, ts, tpa, lim, max_lag;
    long long lead, lag_ticks;
    if (!PyArg_ParseTuple(args, "OOOOOddddLdL", &qt, &qdt, &kp, &kd, &q0, &alpha, &ts, &tpa, &lim, &lead, &max_lag, &lag_ticks))
        return -1;
    if (self->have_q) { PyBuffer_Release(&self->qtab); self->have_q = 0; }
    if (self->have_qd) { PyBuffer_Release(&self->qdtab); self->have_qd = 0; }
    Py_ssize_t n1, n2;
    if (jpd_table(qt, &self->qtab, &n1) < 0) return -1;
    self->have_q = 1;
    if (jpd_table(qdt, &self->qdtab, &n2) < 0) return -1;
    self->have_qd = 1;
    if (n1 != n2) {
        PyErr_SetString(PyExc_ValueError, "expected position and velocity tables of the same length");
        return -1;
    }
    if (seq_doubles(kp, self->kp, 4) < 0 || seq_doubles(kd, self->kd, 4) < 0 || seq_doubles(q0, self->q_start, 4) < 0) return -1;
    self->n = n1;
    self->alpha = alpha;
    self->ts = ts;
    self->tpa = tpa;
    self->lim = lim;
    self->lead = lead;
    self->max_lag = max_lag;
    self->lag_ticks = lag_ticks;
    jpd_reset(self);
    return 0;
}

static void JPD_dealloc(JPDObject *self)
{
    if (self->have_q) PyBuffer_Release(&self->qtab);
    if (self->have_qd) PyBuffer_Release(&self->qdtab);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyObject *list4(const double v[4])
{
    PyObject *l = PyList_New(4);
    if (l == NULL) return NULL;
    for (int j = 0; j < 4; j++) {
        PyObject *f = PyFloat_FromDouble(v[j]);
        if (f == NULL) {
            Py_DECREF(l);
            return NULL;
        }
        PyList_SET_ITEM(l, j, f);
    }
    return l;
}

/* step_k(k, q_rad) -> the currents [A] as a list of 4 floats */
static PyObject *JPD_step_k(JPDObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "step_k(k, q_rad)");
        return NULL;
    }
    if (!self->have_q || !self->have_qd) {
        PyErr_SetString(PyExc_RuntimeError, "JointPD kernel not initialised");
        return NULL;
    }
    long long k = PyLong_AsLongLong(args[0]);
    if (k == -1 && PyErr_Occurred()) return NULL;
    double q[4];
    if (seq_doubles(args[1], q, 4) < 0) return NULL;
    if (!self->has_prev) {
        memcpy(self->q_prev, q, sizeof q);
        self->has_prev = 1;
        if (self->lead > 0)
            for (int j = 0; j < 4; j++) self->offset[j] = q[j] - self->q_start[j];
    }
    Py_ssize_t kk = k < (long long)self->n ? (Py_ssize_t)k : self->n - 1;
    if (kk < 0) kk += self->n; /* numpy's negative index, as the reference's table[kk] */
    if (kk < 0) {
        PyErr_SetString(PyExc_IndexError, "tick index out of the reference table");
        return NULL;
    }
    const double *qr = (const double *)self->qtab.buf + 4 * kk;
    const double *qdr = (const double *)self->qdtab.buf + 4 * kk;
    double r[4], rd[4];
    if (self->lead > 0 && k < self->lead) {
        double w = 1.0 - (double)k / (double)self->lead;
        double den = (double)self->lead * self->ts;
        for (int j = 0; j < 4; j++) {
            r[j] = qr[j] + w * self->offset[j];
            rd[j] = qdr[j] - self->offset[j] / den;
        }
    } else {
        for (int j = 0; j < 4; j++) {
            r[j] = qr[j];
            rd[j] = qdr[j];
        }
    }
    double lim = self->lim;
    for (int j = 0; j < 4; j++) {
        double raw = (q[j] - self->q_prev[j]) / self->ts;
        self->qdot_hat[j] = self->qdot_hat[j] + self->alpha * (raw - self->qdot_hat[j]);
        self->q_prev[j] = q[j];
        double t = self->kp[j] * (r[j] - q[j]) + self->kd[j] * (rd[j] - self->qdot_hat[j]);
        self->tau[j] = t;
        self->q_ref[j] = r[j];
        self->qd_ref[j] = rd[j];
        double c = t / self->tpa;
        /* np.clip: max with the lower bound, then min with the upper; NaN stays NaN */
        if (!isnan(c)) {
            c = c > -lim ? c : -lim;
            c = c < lim ? c : lim;
        }
        self->cur[j] = c;
    }
    if (self->lag_ticks > 0) {
        /* JointPD._step_k: lag = |q_ref - q|, its max (NaN if any is NaN, as numpy's), argmax */
        double worst = 0.0;
        int jw = 0;
        for (int j = 0; j < 4; j++) {
            double a = fabs(r[j] - q[j]);
            if (isnan(a)) {
                worst = a;
                jw = j;
                break;
            }
            if (j == 0 || a > worst) {
                worst = a;
                jw = j;
            }
        }
        if (worst > self->max_lag) {
            self->lag_n += 1;
            if (self->lag_n >= self->lag_ticks) {
                self->lag_joint = jw;
                self->lag_val = worst;
                Py_RETURN_NONE; /* the caller raises the reference's ControllerStop */
            }
        } else {
            self->lag_n = 0;
        }
    }
    return list4(self->cur);
}

/* lag() -> (joint index, lag [rad]) of the tick the tracking check tripped */
static PyObject *JPD_lag(JPDObject *self, PyObject *unused)
{
    return Py_BuildValue("(id)", self->lag_joint, self->lag_val);
}

/* log_values() -> (q_ref x4, qdot_ref x4, qdot_hat x4, tau_cmd x4) */
static PyObject *JPD_log_values(JPDObject *self, PyObject *unused)
{
    PyObject *t = PyTuple_New(16);
    if (t == NULL) return NULL;
    const double *parts[4] = {self->q_ref, self->qd_ref, self->qdot_hat, self->tau};
    for (int i = 0; i < 4; i++)
        for (int j = 0; j < 4; j++) {
            PyObject *f = PyFloat_FromDouble(parts[i][j]);
            if (f == NULL) {
                Py_DECREF(t);
                return NULL;
            }
            PyTuple_SET_ITEM(t, 4 * i + j, f);
        }
    return t;
}

/* values() -> (q_ref, qdot_ref, qdot_hat, tau_cmd, current): five lists of 4 */
static PyObject *JPD_values(JPDObject *self, PyObject *unused)
{
    return Py_BuildValue("(NNNNN)", list4(self->q_ref), list4(self->qd_ref), list4(self->qdot_hat), list4(self->tau), list4(self->cur));
}

static PyObject *JPD_reset_py(JPDObject *self, PyObject *unused)
{
    jpd_reset(self);
    Py_RETURN_NONE;
}

static PyMethodDef JPD_methods[] = {
    {"step_k", (PyCFunction)(void (*)(void))JPD_step_k, METH_FASTCALL, "JointPD.step_k, compiled (currents as a list)"},
    {"log_values", (PyCFunction)JPD_log_values, METH_NOARGS, "JointPD.log_values"},
    {"values", (PyCFunction)JPD_values, METH_NOARGS, "the last tick's q_ref, qdot_ref, qdot_hat, tau_cmd, current"},
    {"reset", (PyCFunction)JPD_reset_py, METH_NOARGS, "JointPD.reset's state"},
    {"lag", (PyCFunction)JPD_lag, METH_NOARGS, "(joint, lag) where the tracking check tripped"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject JPDType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "munin_cli.fast._kernels.JointPD",
    .tp_basicsize = sizeof(JPDObject),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)JPD_init,
    .tp_dealloc = (destructor)JPD_dealloc,
    .tp_methods = JPD_methods,
};

/* ------------------------------------------------------------------------- session log row */
/* The parts of a log row (at most 16): tuples and lists as they are; float64 arrays of one
 * dimension by a buffer view (their values as floats, as ndarray.tolist() makes them); anything
 * else what its tolist() gives (other arrays) or its items, as a tuple. Sets the count of
 * numbers; 0, or -1 with an exception (release with row_parts_release either way). */
typedef struct {
    PyObject *seq[16]; /* converted parts (new references) */
    Py_buffer views[16];
    int isbuf[16];
    Py_ssize_t np;
    Py_ssize_t n;
} RowParts;

static int row_parts(RowParts *rp, PyObject *const *parts, Py_ssize_t np_)
{
    memset(rp, 0, sizeof *rp);
    if (np_ > 16) {
        PyErr_SetString(PyExc_TypeError, "row: at most 16 parts");
        return -1;
    }
    rp->np = np_;
    for (Py_ssize_t i = 0; i < np_; i++) {
        PyObject *a = parts[i];
        if (PyTuple_CheckExact(a) || PyList_CheckExact(a)) {
            rp->n += PySequence_Fast_GET_SIZE(a);
            continue;
        }
        if (PyObject_CheckBuffer(a) && PyObject_GetBuffer(a, &rp->views[i], PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) == 0) {
            if (rp->views[i].format != NULL && strcmp(rp->views[i].format, "d") == 0 && rp->views[i].ndim == 1) {
                rp->isbuf[i] = 1;
                rp->n += rp->views[i].shape[0];
                continue;
            }
            PyBuffer_Release(&rp->views[i]);
        }
        PyErr_Clear();
        PyObject *tl = PyObject_GetAttrString(a, "tolist");
        PyObject *o;
        if (tl != NULL) {
            o = PyObject_CallNoArgs(tl);
            Py_DECREF(tl);
        } else {
            PyErr_Clear();
            o = Py_NewRef(a);
        }
        if (o == NULL) return -1;
        rp->seq[i] = PySequence_Tuple(o);
        Py_DECREF(o);
        if (rp->seq[i] == NULL) return -1;
        rp->n += PyTuple_GET_SIZE(rp->seq[i]);
    }
    return 0;
}

static void row_parts_release(RowParts *rp)
{
    for (Py_ssize_t j = 0; j < rp->np; j++) {
        if (rp->isbuf[j]) PyBuffer_Release(&rp->views[j]);
        Py_XDECREF(rp->seq[j]);
    }
}

/* row(parts...) -> tuple: the session loop's log row, the items of each part in order (see
 * row_parts). The same row as the loop's (*a, *b, ...) with .tolist() on arrays. */
static PyObject *row_py(PyObject *mod, PyObject *const *args, Py_ssize_t nargs)
{
    RowParts rp;
    PyObject *t = NULL;
    if (row_parts(&rp, args, nargs) < 0) goto done;
    t = PyTuple_New(rp.n);
    if (t == NULL) goto done;
    Py_ssize_t k = 0;
    for (Py_ssize_t j = 0; j < nargs; j++) {
        if (rp.isbuf[j]) {
            const double *dv = (const double *)rp.views[j].buf;
            for (Py_ssize_t m = 0; m < rp.views[j].shape[0]; m++) {
                PyObject *f = PyFloat_FromDouble(dv[m]);
                if (f == NULL) { Py_CLEAR(t); goto done; }
                PyTuple_SET_ITEM(t, k++, f);
            }
        } else {
            PyObject *src = rp.seq[j] != NULL ? rp.seq[j] : args[j];
            PyObject **it = PySequence_Fast_ITEMS(src);
            Py_ssize_t len = PySequence_Fast_GET_SIZE(src);
            for (Py_ssize_t m = 0; m < len; m++) PyTuple_SET_ITEM(t, k++, Py_NewRef(it[m]));
        }
    }
done:
    row_parts_release(&rp);
    return t;
}

/* row_into(mem, offset, n, parts...) -> None: the session's log row packed straight into the
 * writer's buffer, as RunWriter.append(row(parts...)) packs it (struct "=nd": each item as
 * PyFloat_AsDouble gives it, float64 arrays as they are), without the tuple of n numbers.
 * ValueError (nothing counted) when the parts do not hold n numbers. */
static PyObject *row_into_py(PyObject *mod, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs < 3) {
        PyErr_SetString(PyExc_TypeError, "row_into(mem, offset, n, parts...)");
        return NULL;
    }
    Py_ssize_t off = PyLong_AsSsize_t(args[1]);
    if (off == -1 && PyErr_Occurred()) return NULL;
    Py_ssize_t want = PyLong_AsSsize_t(args[2]);
    if (want == -1 && PyErr_Occurred()) return NULL;
    PyObject *const *parts = args + 3;
    RowParts rp;
    Py_buffer out;
    int have_out = 0;
    PyObject *res = NULL;
    if (row_parts(&rp, parts, nargs - 3) < 0) goto done;
    if (rp.n != want) {
        PyErr_Format(PyExc_ValueError, "row_into: the parts hold %zd numbers, expected %zd", rp.n, want);
        goto done;
    }
    if (PyObject_GetBuffer(args[0], &out, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS) < 0) goto done;
    have_out = 1;
    if (off < 0 || off + 8 * rp.n > out.len) {
        PyErr_SetString(PyExc_ValueError, "row_into: the row does not fit the buffer");
        goto done;
    }
    char *dst = (char *)out.buf + off;
    for (Py_ssize_t j = 0; j < rp.np; j++) {
        if (rp.isbuf[j]) {
            size_t len = (size_t)rp.views[j].shape[0] * sizeof(double);
            memcpy(dst, rp.views[j].buf, len);
            dst += len;
        } else {
            PyObject *src = rp.seq[j] != NULL ? rp.seq[j] : parts[j];
            PyObject **it = PySequence_Fast_ITEMS(src);
            Py_ssize_t len = PySequence_Fast_GET_SIZE(src);
            for (Py_ssize_t m = 0; m < len; m++) {
                PyObject *o = it[m];
                double v = PyFloat_CheckExact(o) ? PyFloat_AS_DOUBLE(o) : PyFloat_AsDouble(o);
                if (v == -1.0 && PyErr_Occurred()) goto done;
                memcpy(dst, &v, sizeof v);
                dst += sizeof v;
            }
        }
    }
    res = Py_NewRef(Py_None);
done:
    if (have_out) PyBuffer_Release(&out);
    row_parts_release(&rp);
    return res;
}

/* ------------------------------------------------------------------------- module */
static PyObject *env_wrench_py(PyObject *mod, PyObject *const *args, Py_ssize_t nargs)
{
    /* env_wrench(packed, t, p, pdot) -> 3-tuple or None: for tests */
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "env_wrench(packed, t, p, pdot)");
        return NULL;
    }
    Py_buffer view;
    if (PyObject_GetBuffer(args[0], &view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return NULL;
    double t = PyFloat_AsDouble(args[1]);
    double p[3], pd[3], W[3];
    PyObject *out = NULL;
    if (!(t == -1.0 && PyErr_Occurred()) && seq_doubles(args[2], p, 3) == 0 && seq_doubles(args[3], pd, 3) == 0) {
        if (env_wrench((const double *)view.buf, t, p, pd, W)) out = Py_NewRef(Py_None);
        else out = tuple3(W[0], W[1], W[2]);
    }
    PyBuffer_Release(&view);
    return out;
}

static PyMethodDef module_methods[] = {
    {"env_wrench", (PyCFunction)(void (*)(void))env_wrench_py, METH_FASTCALL, "Environment.wrench on a packed environment"},
    {"row", (PyCFunction)(void (*)(void))row_py, METH_FASTCALL, "the session's log row from its parts"},
    {"row_into", (PyCFunction)(void (*)(void))row_into_py, METH_FASTCALL, "the session's log row packed into a writer's buffer"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef kernels_module = {
    PyModuleDef_HEAD_INIT, "_kernels", "Compiled hot paths of munin_cli (see munin_cli/fast/__init__.py).", -1, module_methods,
};

PyMODINIT_FUNC PyInit__kernels(void)
{
    if (PyType_Ready(&CoreType) < 0 || PyType_Ready(&FKType) < 0 || PyType_Ready(&PlantType) < 0 || PyType_Ready(&TickType) < 0
        || PyType_Ready(&SupType) < 0 || PyType_Ready(&WatchType) < 0 || PyType_Ready(&JPDType) < 0) return NULL;
    str_hist_q = PyUnicode_InternFromString("_hist_q");
    str_hist_p = PyUnicode_InternFromString("_hist_p");
    str_k = PyUnicode_InternFromString("_k");
    if (str_hist_q == NULL || str_hist_p == NULL || str_k == NULL) return NULL;
    str_s1 = PyUnicode_InternFromString("s1");
    str_s2 = PyUnicode_InternFromString("s2");
    str_sat = PyUnicode_InternFromString("saturation_gain");
    if (str_s1 == NULL || str_s2 == NULL || str_sat == NULL) return NULL;
    str_state = PyUnicode_InternFromString("state");
    str_pdot_hat = PyUnicode_InternFromString("pdot_hat");
    str_q_rad = PyUnicode_InternFromString("q_rad");
    if (str_state == NULL || str_pdot_hat == NULL || str_q_rad == NULL) return NULL;
    PyObject *m = PyModule_Create(&kernels_module);
    if (m == NULL) return NULL;
    if (PyModule_AddObjectRef(m, "Core", (PyObject *)&CoreType) < 0 || PyModule_AddObjectRef(m, "FK", (PyObject *)&FKType) < 0
        || PyModule_AddObjectRef(m, "Plant", (PyObject *)&PlantType) < 0 || PyModule_AddObjectRef(m, "Tick", (PyObject *)&TickType) < 0 || PyModule_AddObjectRef(m, "Supervise", (PyObject *)&SupType) < 0
        || PyModule_AddObjectRef(m, "Watch", (PyObject *)&WatchType) < 0
        || PyModule_AddObjectRef(m, "JointPD", (PyObject *)&JPDType) < 0
        || PyModule_AddIntConstant(m, "VERSION", KERNELS_VERSION) < 0 || PyModule_AddIntConstant(m, "NOISE_BLOCK", NOISE_BLOCK) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
