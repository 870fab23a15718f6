/*
 * _ikc: the single-pose closed-form IK of app/kinematics/ik.py (`_solve_py`) as a C kernel.
 *
 * This is a transcription, not a new solver: every expression is evaluated in the same order as in
 * `_solve_py`, with the same IEEE doubles and the same libm functions that Python's math module calls,
 * so the two give the same solutions, bit for bit.  Where they could differ, the comments say why
 * they do not.  Read `_solve_py` first; the names here are its names.
 *
 * Built by `python -m app.build` (which also turns off FMA contraction: a fused a*b + c
 * rounds once where Python rounds twice).
 *
 * Interface (used by ik.py only):
 *   init(IKSolution, Unreachable, ndarray, fallback, constants)  once, at import of ik.py
 *   pack(solver) -> capsule        once per model (by ik._Solver): its constants, unpacked to C doubles
 *   solve(model, pose, frame, ref) -> list[IKSolution]
 * solve() gets a model's capsule from `constants(model)` (= ik._solver(model).kernel) when the model is
 * not the one of the previous call, so a call for the same model looks nothing up.  Poses that are
 * neither a float64 4x4 ndarray nor a list/tuple of lists/tuples of floats go to `fallback`
 * (= _solve_py) untouched, so odd inputs keep the reference's behaviour exactly.
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#if defined(__clang__)
#pragma clang fp contract(off)
#elif defined(__GNUC__)
#pragma GCC optimize("fp-contract=off")
#endif

#define PI 3.141592653589793      /* math.pi */
#define TWO_PI 6.283185307179586  /* 2.0 * math.pi (exact: a doubling) */
#define SING 1e-9                 /* ik._SING */
#define CAPSULE_NAME "app.kinematics._ikc.constants"
#ifndef IKC_SOURCE_SHA256 /* set by build.py: ik.py uses no build of another version of this file */
#define IKC_SOURCE_SHA256 ""
#endif

/* Set by init(), once; strong references. */
static PyTypeObject *IKSolution_type = NULL;
static PyObject *Unreachable_exc = NULL;
static PyTypeObject *ndarray_type = NULL;
static PyObject *fallback = NULL;
static PyObject *constants_of = NULL;
static PyObject *str_tool = NULL, *str_flange = NULL;
static PyObject *small_int[8]; /* 0..7: the branch numbers, and the indices 0 and 3 of ref */

/* The constants of one model: the fields of ik._Solver, plus the subexpressions of `_solve_py` that
 * involve only them (each computed exactly as Python computes it, so hoisting them changes nothing). */
typedef struct {
    double a2, a3, d1, d3, d4, d6;
    double off[6], lo[6], hi[6];
    int nwide, wide[6];
    int rot_tool;
    double rtf[3][3], wvec[3];
    double reach_lo, reach_hi; /* model.reach, for the Unreachable message */
    double a2a2, a3a3, d3d3, d4d4; /* a2 * a2, ... */
    double two_a2;                 /* 2.0 * a2 */
    double fore2;                  /* a3 * a3 + d4 * d4 */
    double base3;                  /* atan2(a3, d4) */
} Consts;

/* ------------------------------------------------------------------------------------------------ */
/* Python's float arithmetic where C's differs                                                      */

/* math.atan2: CPython's m_atan2 special-cases NaNs, infinities and zeros before calling libm. */
static inline double py_atan2(double y, double x)
{
    if (isnan(x) || isnan(y))
        return NAN;
    if (isinf(y)) {
        if (isinf(x)) {
            if (copysign(1., x) == 1.)
                return copysign(0.25 * PI, y);
            return copysign(0.75 * PI, y);
        }
        return copysign(0.5 * PI, y);
    }
    if (isinf(x) || y == 0.) {
        if (copysign(1., x) == 1.)
            return copysign(0., y);
        return copysign(PI, y);
    }
    return atan2(y, x);
}

/* x % TWO_PI with Python's float semantics (float_rem): fmod, then moved to the divisor's sign, and a
 * zero remainder is +0.0.  fmod is exact (x - n·TWO_PI without rounding), and for |x| < 4·TWO_PI the
 * same exact value comes from at most two subtractions, each exact by Sterbenz's lemma (the operands
 * are within a factor 2 of each other); that is the common case here and much cheaper than fmod. */
static double py_mod_2pi_fmod(double x)
{
    double m = fmod(x, TWO_PI); /* NaN for NaN and infinities, as in Python */
    if (m != 0.0) {             /* true for NaN too, as `if (mod)` in float_rem */
        if (m < 0.0)
            m += TWO_PI;
    }
    else {
        m = 0.0;
    }
    return m;
}

static inline double py_mod_2pi(double x)
{
    double a = fabs(x);
    if (!(a < 4.0 * TWO_PI))
        return py_mod_2pi_fmod(x);
    /* Selects of a constant, which a compiler can do without branches (the angles are random). */
    a -= a >= 2.0 * TWO_PI ? 2.0 * TWO_PI : 0.0;
    a -= a >= TWO_PI ? TWO_PI : 0.0;
    /* fmod(x) is a with x's sign; Python adds TWO_PI to a negative remainder (TWO_PI + -a is TWO_PI - a,
     * the same rounding) and makes a zero one +0.0 (a is +0.0 then). */
    return x < 0.0 && a != 0.0 ? TWO_PI - a : a;
}

/* (x + PI) % TWO_PI - PI */
static inline double wrap(double x) { return py_mod_2pi(x + PI) - PI; }

/* ik._fit: x wrapped into [-pi, pi), then moved one turn into [lo, hi] where that fits. */
static inline double fit(double x, double lo, double hi, int *ok)
{
    x = wrap(x);
    if (x < lo)
        x += TWO_PI;
    else if (x > hi)
        x -= TWO_PI;
    if (lo <= x && x <= hi) {
        *ok = 1;
        return x;
    }
    *ok = 0;
    return wrap(x);
}

/* math.cos / math.sin raise ValueError("math domain error") for an infinite argument. */
static int check_trig_arg(double x)
{
    if (isinf(x)) {
        PyErr_SetString(PyExc_ValueError, "math domain error");
        return -1;
    }
    return 0;
}

/* ------------------------------------------------------------------------------------------------ */
/* Reading the arguments                                                                            */

/* The first three rows of the pose into e[12] = r00 r01 r02 px r10 r11 r12 py r20 r21 r22 pz.
 * 1 = read, 0 = leave the pose to the fallback, -1 = exception set (the reference's ValueError). */
static int read_pose(PyObject *pose, double *e)
{
    if (Py_IS_TYPE(pose, ndarray_type)) {
        /* `pose.tolist()` of a float64 (4, 4) array holds exactly the buffer's doubles; other dtypes,
         * shapes and subclasses (which may override tolist) are the fallback's: it raises the
         * reference's errors for them. */
        Py_buffer view;
        if (PyObject_GetBuffer(pose, &view, PyBUF_RECORDS_RO) < 0) {
            PyErr_Clear();
            return 0;
        }
        const char *f = view.format;
        int is_f64 = view.itemsize == 8 && f != NULL &&
                     ((f[0] == 'd' && f[1] == '\0') || strcmp(f, "=d") == 0 ||
#if PY_LITTLE_ENDIAN
                      strcmp(f, "<d") == 0
#else
                      strcmp(f, ">d") == 0
#endif
                     );
        if (!is_f64 || view.ndim != 2 || view.shape[0] != 4 || view.shape[1] != 4) {
            PyBuffer_Release(&view);
            return 0;
        }
        const char *base = (const char *)view.buf;
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 4; j++)
                memcpy(&e[4 * i + j], base + i * view.strides[0] + j * view.strides[1], sizeof(double));
        PyBuffer_Release(&view);
        return 1;
    }
    if (PyList_CheckExact(pose) || PyTuple_CheckExact(pose)) {
        /* `[list(r) for r in pose]` and its length checks.  list(r) of a list or tuple is a plain copy;
         * any other row type (an iterator, say) is the fallback's, untouched, and so is any element
         * that is not a float. */
        Py_ssize_t n = PySequence_Fast_GET_SIZE(pose);
        PyObject **rows = PySequence_Fast_ITEMS(pose);
        for (Py_ssize_t i = 0; i < n; i++)
            if (!PyList_CheckExact(rows[i]) && !PyTuple_CheckExact(rows[i]))
                return 0;
        if (n != 4 || PySequence_Fast_GET_SIZE(rows[0]) != 4 || PySequence_Fast_GET_SIZE(rows[1]) != 4 ||
            PySequence_Fast_GET_SIZE(rows[2]) != 4) {
            PyErr_SetString(PyExc_ValueError, "pose must be a 4\xc3\x97" "4 homogeneous transform");
            return -1;
        }
        for (int i = 0; i < 3; i++) {
            PyObject **row = PySequence_Fast_ITEMS(rows[i]);
            for (int j = 0; j < 4; j++) {
                /* Floats only: ints behave differently in Python (-0 is +0, so `-r20` is not -0.0). */
                if (!PyFloat_CheckExact(row[j]))
                    return 0;
                e[4 * i + j] = PyFloat_AS_DOUBLE(row[j]);
            }
        }
        return 1;
    }
    return 0;
}

/* float(ref[i]) */
static int ref_item(PyObject *ref, PyObject *index, Py_ssize_t i, double *out)
{
    PyObject *item;
    /* (The size is checked again: the __float__ of ref[0] may have shortened a list.) */
    if ((PyList_CheckExact(ref) || PyTuple_CheckExact(ref)) && i < PySequence_Fast_GET_SIZE(ref)) {
        item = PySequence_Fast_GET_ITEM(ref, i);
        Py_INCREF(item);
    }
    else {
        item = PyObject_GetItem(ref, index);
        if (item == NULL)
            return -1;
    }
    if (PyFloat_CheckExact(item)) {
        *out = PyFloat_AS_DOUBLE(item);
        Py_DECREF(item);
        return 0;
    }
    PyObject *f = PyNumber_Float(item);
    Py_DECREF(item);
    if (f == NULL)
        return -1;
    *out = PyFloat_AS_DOUBLE(f);
    Py_DECREF(f);
    return 0;
}

/* ------------------------------------------------------------------------------------------------ */
/* Building the result                                                                              */

/* One of the eight branches, as `_solve_py` appends it: q fitted into the ranges where every joint
 * fits (within_limits), else the wrapped angles. */
typedef struct {
    double q[6];
    int within_limits;
    int branch;
    /* Where within_limits: the turns of each wide joint that stay in range (see representatives()). */
    int turns[6][3], nturns[6];
    Py_ssize_t count; /* solutions it gives: 1, or the number of representatives */
} Branch;

/* The wrist part of a branch: J4-J6 wrapped (w4, w5, w6) or flipped (f4, f5, f6), each moved a turn
 * into its range where that helps, as the inner loop of `_solve_py`. */
static void fit_wrist(Branch *b, const Consts *c, const double arm[3], int arm_ok, const double bv[3], int branch)
{
    const double *lo = c->lo, *hi = c->hi;
    double q4 = bv[0], q5 = bv[1], q6 = bv[2];
    if (q4 < lo[3])
        q4 += TWO_PI;
    else if (q4 > hi[3])
        q4 -= TWO_PI;
    if (q5 < lo[4])
        q5 += TWO_PI;
    else if (q5 > hi[4])
        q5 -= TWO_PI;
    if (q6 < lo[5])
        q6 += TWO_PI;
    else if (q6 > hi[5])
        q6 -= TWO_PI;
    int ok = arm_ok && lo[3] <= q4 && q4 <= hi[3] && lo[4] <= q5 && q5 <= hi[4] && lo[5] <= q6 && q6 <= hi[5];
    b->q[0] = arm[0], b->q[1] = arm[1], b->q[2] = arm[2];
    b->q[3] = ok ? q4 : bv[0], b->q[4] = ok ? q5 : bv[1], b->q[5] = ok ? q6 : bv[2];
    b->within_limits = ok;
    b->branch = branch;
}

/* The turns (-1, 0, +1) of the wide joints (ranges over 2·pi) that keep them in range, in the order of
 * ik._representatives: a turn down, as is, a turn up.  Returns how many variants of q that makes. */
static Py_ssize_t representatives(const Consts *c, const double q[6], int turns[6][3], int nturns[6])
{
    Py_ssize_t n = 1;
    for (int k = 0; k < c->nwide; k++) {
        int j = c->wide[k], m = 0;
        if (q[j] - TWO_PI >= c->lo[j])
            turns[k][m++] = -1;
        turns[k][m++] = 0;
        if (q[j] + TWO_PI <= c->hi[j])
            turns[k][m++] = 1;
        nturns[k] = m;
        n *= m;
    }
    return n;
}

/* IKSolution(q, within_limits, branch) from six float objects (borrowed). */
static PyObject *solution(PyObject *const q[6], int within_limits, int branch)
{
    PyObject *qt = PyTuple_New(6);
    if (qt == NULL)
        return NULL;
    for (int i = 0; i < 6; i++) {
        Py_INCREF(q[i]);
        PyTuple_SET_ITEM(qt, i, q[i]);
    }
    /* IKSolution is a NamedTuple, i.e. a tuple subclass: allocated as tuple.__new__ does. */
    PyObject *sol = IKSolution_type->tp_alloc(IKSolution_type, 3);
    if (sol == NULL) {
        Py_DECREF(qt);
        return NULL;
    }
    PyTuple_SET_ITEM(sol, 0, qt);
    PyObject *ok = within_limits ? Py_True : Py_False;
    Py_INCREF(ok);
    PyTuple_SET_ITEM(sol, 1, ok);
    Py_INCREF(small_int[branch]);
    PyTuple_SET_ITEM(sol, 2, small_int[branch]);
    return sol;
}

/* The solutions of branch b into out[*pos...]: once where it leaves the ranges, else once per
 * representative (ik._representatives: the earlier wide joint varies slowest).  arm[3] are q1, q2, q3
 * as float objects (borrowed), shared with the other branches as in `_solve_py`. */
static int put_branch(PyObject *out, Py_ssize_t *pos, const Consts *c, const Branch *b, PyObject *const arm[3])
{
    PyObject *base[6] = {arm[0], arm[1], arm[2], NULL, NULL, NULL};
    int rc = -1;
    for (int i = 3; i < 6; i++)
        if ((base[i] = PyFloat_FromDouble(b->q[i])) == NULL)
            goto done;
    if (!b->within_limits) {
        PyObject *sol = solution(base, 0, b->branch);
        if (sol == NULL)
            goto done;
        PyList_SET_ITEM(out, (*pos)++, sol);
        rc = 0;
        goto done;
    }
    int idx[6] = {0, 0, 0, 0, 0, 0};
    for (Py_ssize_t r = 0; r < b->count; r++) {
        PyObject *q[6] = {base[0], base[1], base[2], base[3], base[4], base[5]};
        PyObject *turned[6] = {NULL, NULL, NULL, NULL, NULL, NULL};
        int failed = 0;
        for (int k = 0; k < c->nwide && !failed; k++) {
            int j = c->wide[k], t = b->turns[k][idx[k]];
            if (t != 0) {
                turned[k] = PyFloat_FromDouble(t < 0 ? b->q[j] - TWO_PI : b->q[j] + TWO_PI);
                failed = turned[k] == NULL;
                q[j] = turned[k];
            }
        }
        PyObject *sol = failed ? NULL : solution(q, 1, b->branch);
        for (int k = 0; k < c->nwide; k++)
            Py_XDECREF(turned[k]);
        if (sol == NULL)
            goto done;
        PyList_SET_ITEM(out, (*pos)++, sol);
        /* Next combination: the last wide joint turns fastest. */
        for (int k = c->nwide - 1; k >= 0; k--) {
            if (++idx[k] < b->nturns[k])
                break;
            idx[k] = 0;
        }
    }
    rc = 0;
done:
    for (int i = 3; i < 6; i++)
        Py_XDECREF(base[i]);
    return rc;
}

/* Raise Unreachable(fmt % (x0, x1, x2)) with each x formatted as f"{x:.4f}". */
static void unreachable(const char *fmt, int n, double x0, double x1, double x2)
{
    double xs[3] = {x0, x1, x2};
    char *s[3] = {NULL, NULL, NULL};
    for (int i = 0; i < n; i++)
        if ((s[i] = PyOS_double_to_string(xs[i], 'f', 4, 0, NULL)) == NULL)
            goto done;
    if (n == 2)
        PyErr_Format(Unreachable_exc, fmt, s[0], s[1]);
    else
        PyErr_Format(Unreachable_exc, fmt, s[0], s[1], s[2]);
done:
    for (int i = 0; i < n; i++)
        PyMem_Free(s[i]);
}

/* ------------------------------------------------------------------------------------------------ */
/* solve(model, pose, frame, ref)                                                                   */

/* The model of the previous call and its constants (strong references: the capsule owns the Consts). */
static PyObject *last_model = NULL, *last_capsule = NULL;
static const Consts *last_consts = NULL;

static const Consts *consts_of(PyObject *model)
{
    if (model == last_model)
        return last_consts;
    PyObject *capsule = PyObject_CallOneArg(constants_of, model);
    if (capsule == NULL)
        return NULL;
    const Consts *c = PyCapsule_GetPointer(capsule, CAPSULE_NAME);
    if (c == NULL) {
        Py_DECREF(capsule);
        return NULL;
    }
    Py_INCREF(model);
    Py_XSETREF(last_model, model);
    Py_XSETREF(last_capsule, capsule);
    last_consts = c;
    return c;
}

static PyObject *ikc_solve(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "solve(model, pose, frame, ref) takes 4 arguments");
        return NULL;
    }
    if (IKSolution_type == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "app.kinematics._ikc.init() has not been called");
        return NULL;
    }
    PyObject *model = args[0], *pose = args[1], *frame = args[2], *ref = args[3];
    const Consts *c = consts_of(model); /* first, as _solve_py's _solver(model): its errors come first */
    if (c == NULL)
        return NULL;

    double e[12];
    int got = read_pose(pose, e);
    if (got < 0)
        return NULL;
    if (got == 0)
        return PyObject_Vectorcall(fallback, args, 4, NULL);
    double r00 = e[0], r01 = e[1], r02 = e[2], px = e[3];
    double r10 = e[4], r11 = e[5], r12 = e[6], py = e[7];
    double r20 = e[8], r21 = e[9], r22 = e[10], pz = e[11];
    /* Summed left to right as in the reference: a finite pose whose sum overflows is refused too. */
    double chk = r00 + r01 + r02 + r10 + r11 + r12 + r20 + r21 + r22 + px + py + pz;
    if (chk - chk != 0.0) { /* true for NaN as well */
        PyErr_SetString(PyExc_ValueError, "pose contains NaN or infinite values");
        return NULL;
    }

    /* The frame and ref, checked in the reference's order.  Comparing the frame and reading ref can run
     * Python code (a custom __eq__, __len__, __float__), which could even solve for another model and
     * so free this one's constants: they are fetched again after it, before any use. */
    int is_tool = frame == str_tool;
    if (!is_tool && frame != str_flange) {
        if ((is_tool = PyObject_RichCompareBool(frame, str_tool, Py_EQ)) < 0)
            return NULL;
    }
    if (!is_tool) {
        int is_flange = frame == str_flange;
        if (!is_flange && (is_flange = PyObject_RichCompareBool(frame, str_flange, Py_EQ)) < 0)
            return NULL;
        if (!is_flange) {
            PyErr_Format(PyExc_ValueError, "frame must be 'tool' or 'flange', got %R", frame);
            return NULL;
        }
    }
    double ref1, ref4;
    if (ref == Py_None) {
        ref1 = ref4 = 0.0;
    }
    else {
        Py_ssize_t n = PyObject_Size(ref);
        if (n < 0)
            return NULL;
        if (n != 6) {
            PyErr_Format(PyExc_ValueError, "expected 6 joint angles for the current state, got %zd", n);
            return NULL;
        }
        if (ref_item(ref, small_int[0], 0, &ref1) < 0 || ref_item(ref, small_int[3], 3, &ref4) < 0)
            return NULL;
    }
    if ((c = consts_of(model)) == NULL) /* a pointer comparison, unless that Python code switched models */
        return NULL;

    double wx, wy, wz;
    if (is_tool) {
        /* Wrist centre: p_tool + R_tool·w; flange axes: R_tool·R_tool_flange. */
        const double w0 = c->wvec[0], w1 = c->wvec[1], w2 = c->wvec[2];
        wx = px + r00 * w0 + r01 * w1 + r02 * w2;
        wy = py + r10 * w0 + r11 * w1 + r12 * w2;
        wz = pz + r20 * w0 + r21 * w1 + r22 * w2 - c->d1;
        if (c->rot_tool) {
            const double(*t)[3] = c->rtf;
            double n00 = r00 * t[0][0] + r01 * t[1][0] + r02 * t[2][0];
            double n01 = r00 * t[0][1] + r01 * t[1][1] + r02 * t[2][1];
            double n02 = r00 * t[0][2] + r01 * t[1][2] + r02 * t[2][2];
            double n10 = r10 * t[0][0] + r11 * t[1][0] + r12 * t[2][0];
            double n11 = r10 * t[0][1] + r11 * t[1][1] + r12 * t[2][1];
            double n12 = r10 * t[0][2] + r11 * t[1][2] + r12 * t[2][2];
            double n20 = r20 * t[0][0] + r21 * t[1][0] + r22 * t[2][0];
            double n21 = r20 * t[0][1] + r21 * t[1][1] + r22 * t[2][1];
            double n22 = r20 * t[0][2] + r21 * t[1][2] + r22 * t[2][2];
            r00 = n00, r01 = n01, r02 = n02, r10 = n10, r11 = n11, r12 = n12, r20 = n20, r21 = n21, r22 = n22;
        }
    }
    else {
        const double d6 = c->d6;
        wx = px - d6 * r02, wy = py - d6 * r12, wz = pz - d6 * r22 - c->d1;
    }

    const double a2 = c->a2, a3 = c->a3, d3 = c->d3, d4 = c->d4;
    const double *off = c->off, *lo = c->lo, *hi = c->hi;

    /* Shoulder: J1. */
    double rho2 = wx * wx + wy * wy - c->d3d3;
    if (rho2 < -1e-12) {
        unreachable("wrist centre is %s m from the J1 axis, closer than the shoulder offset %s m", 2,
                    sqrt(wx * wx + wy * wy), fabs(d3), 0.0);
        return NULL;
    }
    double rho = rho2 > 0.0 ? sqrt(rho2) : 0.0;
    double t1s[2];
    if (rho < SING && fabs(d3) < SING) { /* wrist centre on the J1 axis: J1 = ref[0] (and + pi) */
        t1s[0] = ref1 + off[0];
        t1s[1] = ref1 + off[0] + PI;
    }
    else {
        double phi = py_atan2(wy, wx);
        t1s[0] = phi - py_atan2(d3, rho);
        t1s[1] = phi - py_atan2(d3, -rho);
    }
    /* Elbow: J3. */
    double k = (wx * wx + wy * wy + wz * wz - c->a2a2 - c->a3a3 - c->d3d3 - c->d4d4) / c->two_a2;
    double root2 = c->fore2 - k * k;
    if (root2 < 0.0) {
        if (root2 < -1e-10) {
            unreachable("wrist centre is %s m from the shoulder; the arm reaches %s to %s m", 3,
                        sqrt(wx * wx + wy * wy + wz * wz), c->reach_lo, c->reach_hi);
            return NULL;
        }
        root2 = 0.0;
    }
    double root = sqrt(root2);
    double t3s[2] = {c->base3 - py_atan2(k, root), c->base3 - py_atan2(k, -root)};
    double c3s[2], s3s[2], q3s[2];
    int ok3s[2];
    for (int ie = 0; ie < 2; ie++) {
        c3s[ie] = cos(t3s[ie]);
        s3s[ie] = sin(t3s[ie]);
        q3s[ie] = fit(t3s[ie] - off[2], lo[2], hi[2], &ok3s[ie]);
    }

    /* R03ᵀ·R06·Rx(π/2) = Rz(θ23)ᵀ·A with A = Rx(π/2)·Rz(θ1)ᵀ·R06·Rx(π/2) (see _solve_py). */
    const double a10 = -r20, a11 = -r22, a12 = r21;
    Branch br[8]; /* in the order `_solve_py` appends them: shoulder, elbow, then wrist slowest */
    int nb = 0;
    for (int ib = 0; ib < 2; ib++) {
        double t1 = t1s[ib];
        if (check_trig_arg(t1) < 0) /* an infinite ref[0] at the shoulder singularity */
            return NULL;
        double c1 = cos(t1), s1 = sin(t1);
        int ok1;
        double q1 = fit(t1 - off[0], lo[0], hi[0], &ok1);
        double u = c1 * wx + s1 * wy;
        double a00 = c1 * r00 + s1 * r10, a01 = c1 * r02 + s1 * r12, a02 = -(c1 * r01 + s1 * r11);
        double a21 = c1 * r12 - s1 * r02;
        for (int ie = 0; ie < 2; ie++) {
            double t3 = t3s[ie], c3 = c3s[ie], s3 = s3s[ie];
            double t23 = py_atan2((-a3 - a2 * c3) * wz - u * (d4 - a2 * s3), (a2 * s3 - d4) * wz + (a3 + a2 * c3) * u);
            double q2 = wrap(t23 - t3 - off[1]);
            if (q2 < lo[1])
                q2 += TWO_PI;
            else if (q2 > hi[1])
                q2 -= TWO_PI;
            int ok2 = lo[1] <= q2 && q2 <= hi[1];
            if (!ok2)
                q2 = wrap(q2);
            double c23 = cos(t23), s23 = sin(t23);
            double m10 = c23 * a10 - s23 * a00;
            double m11 = c23 * a11 - s23 * a01;
            double m12 = c23 * a12 - s23 * a02;
            double sb = sqrt(m10 * m10 + m12 * m12);
            double t4, t5, t6;
            if (sb > SING) {
                t5 = py_atan2(sb, m11);
                t4 = py_atan2(a21, -(c23 * a01 + s23 * a11));
                t6 = py_atan2(m12, m10);
            }
            else { /* wrist singularity: only θ4 ± θ6 is fixed; θ4 = ref[3] */
                double m00 = c23 * a00 + s23 * a10;
                double m02 = c23 * a02 + s23 * a12;
                t4 = ref4 + off[3];
                if (m11 > 0.0) { /* Ry(θ4 + θ6) */
                    t5 = 0.0;
                    t6 = py_atan2(m02, m00) - t4;
                }
                else { /* Rz(π)·Ry(θ6 − θ4) */
                    t5 = PI;
                    t6 = py_atan2(-m02, -m00) + t4;
                }
            }
            int arm_ok = ok1 && ok2 && ok3s[ie];
            double w4 = wrap(t4 - off[3]);
            double w5 = wrap(t5 - off[4]);
            double w6 = wrap(t6 - off[5]);
            double w[3] = {w4, w5, w6};
            double f[3] = {w4 >= 0.0 ? w4 - PI : w4 + PI, py_mod_2pi(PI - t5 - off[4]) - PI,
                           w6 >= 0.0 ? w6 - PI : w6 + PI};
            double arm[3] = {q1, q2, q3s[ie]};
            int branch = ib | (ie << 1);
            fit_wrist(&br[nb++], c, arm, arm_ok, w, branch);
            fit_wrist(&br[nb++], c, arm, arm_ok, f, branch | 4);
        }
    }

    /* The list, sized once: each branch once, or once per representative where within the ranges. */
    Py_ssize_t n = 0;
    for (int i = 0; i < 8; i++) {
        Branch *b = &br[i];
        b->count = b->within_limits ? representatives(c, b->q, b->turns, b->nturns) : 1;
        n += b->count;
    }
    PyObject *out = PyList_New(n);
    if (out == NULL)
        return NULL;
    /* q1 of each shoulder, q3 of each elbow, q2 of each of their four pairs: one float object each. */
    PyObject *q1o[2] = {NULL, NULL}, *q2o[4] = {NULL, NULL, NULL, NULL}, *q3o[2] = {NULL, NULL};
    Py_ssize_t pos = 0;
    int failed = 0;
    for (int i = 0; i < 2 && !failed; i++)
        failed = (q1o[i] = PyFloat_FromDouble(br[4 * i].q[0])) == NULL ||
                 (q3o[i] = PyFloat_FromDouble(br[2 * i].q[2])) == NULL;
    for (int i = 0; i < 4 && !failed; i++)
        failed = (q2o[i] = PyFloat_FromDouble(br[2 * i].q[1])) == NULL;
    for (int i = 0; i < 8 && !failed; i++) {
        PyObject *arm[3] = {q1o[i / 4], q2o[i / 2], q3o[(i / 2) % 2]};
        failed = put_branch(out, &pos, c, &br[i], arm) < 0;
    }
    for (int i = 0; i < 2; i++) {
        Py_XDECREF(q1o[i]);
        Py_XDECREF(q3o[i]);
    }
    for (int i = 0; i < 4; i++)
        Py_XDECREF(q2o[i]);
    if (failed) {
        Py_DECREF(out); /* the slots not yet filled are NULL, which list_dealloc skips */
        return NULL;
    }
    return out;
}

/* ------------------------------------------------------------------------------------------------ */
/* pack(solver) and init(...)                                                                       */

static void consts_free(PyObject *capsule)
{
    Consts *c = PyCapsule_GetPointer(capsule, CAPSULE_NAME);
    if (c != NULL)
        PyMem_Free(c);
}

static int get_double(PyObject *obj, const char *name, double *out)
{
    PyObject *v = PyObject_GetAttrString(obj, name);
    if (v == NULL)
        return -1;
    *out = PyFloat_AsDouble(v);
    Py_DECREF(v);
    return (*out == -1.0 && PyErr_Occurred()) ? -1 : 0;
}

/* n doubles from a sequence (flattening one level of nesting when rows > 0: rows × n/rows). */
static int get_doubles(PyObject *seq, double *out, Py_ssize_t n, Py_ssize_t rows)
{
    PyObject *fast = PySequence_Fast(seq, "expected a sequence");
    if (fast == NULL)
        return -1;
    int rc = -1;
    Py_ssize_t len = PySequence_Fast_GET_SIZE(fast);
    if (rows > 0) {
        if (len != rows) {
            PyErr_SetString(PyExc_ValueError, "pack: bad matrix shape");
            goto done;
        }
        for (Py_ssize_t i = 0; i < rows; i++)
            if (get_doubles(PySequence_Fast_GET_ITEM(fast, i), out + i * (n / rows), n / rows, 0) < 0)
                goto done;
        rc = 0;
        goto done;
    }
    if (len != n) {
        PyErr_SetString(PyExc_ValueError, "pack: bad vector length");
        goto done;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        out[i] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(fast, i));
        if (out[i] == -1.0 && PyErr_Occurred())
            goto done;
    }
    rc = 0;
done:
    Py_DECREF(fast);
    return rc;
}

static int get_attr_doubles(PyObject *obj, const char *name, double *out, Py_ssize_t n, Py_ssize_t rows)
{
    PyObject *v = PyObject_GetAttrString(obj, name);
    if (v == NULL)
        return -1;
    int rc = get_doubles(v, out, n, rows);
    Py_DECREF(v);
    return rc;
}

/* pack(solver): the constants of an ik._Solver (and its model.reach) as a capsule for solve(). */
static PyObject *ikc_pack(PyObject *self, PyObject *solver)
{
    Consts *c = PyMem_Calloc(1, sizeof(Consts));
    if (c == NULL)
        return PyErr_NoMemory();
    PyObject *model = NULL, *wide = NULL, *reach = NULL, *rot = NULL;
    if ((model = PyObject_GetAttrString(solver, "model")) == NULL)
        goto fail;
    if (get_double(solver, "a2", &c->a2) < 0 || get_double(solver, "a3", &c->a3) < 0 ||
        get_double(solver, "d1", &c->d1) < 0 || get_double(solver, "d3", &c->d3) < 0 ||
        get_double(solver, "d4", &c->d4) < 0 || get_double(solver, "d6", &c->d6) < 0 ||
        get_attr_doubles(solver, "off", c->off, 6, 0) < 0 || get_attr_doubles(solver, "lo", c->lo, 6, 0) < 0 ||
        get_attr_doubles(solver, "hi", c->hi, 6, 0) < 0 || get_attr_doubles(solver, "wvec", c->wvec, 3, 0) < 0 ||
        get_attr_doubles(solver, "rtf", &c->rtf[0][0], 9, 3) < 0)
        goto fail;
    if ((rot = PyObject_GetAttrString(solver, "rot_tool")) == NULL || (c->rot_tool = PyObject_IsTrue(rot)) < 0)
        goto fail;
    if ((wide = PyObject_GetAttrString(solver, "wide")) == NULL)
        goto fail;
    {
        double w[6];
        Py_ssize_t n = PyObject_Size(wide);
        if (n < 0 || n > 6 || get_doubles(wide, w, n, 0) < 0) {
            if (!PyErr_Occurred())
                PyErr_SetString(PyExc_ValueError, "pack: bad wide");
            goto fail;
        }
        c->nwide = (int)n;
        for (Py_ssize_t i = 0; i < n; i++)
            c->wide[i] = (int)w[i];
    }
    if ((reach = PyObject_GetAttrString(model, "reach")) == NULL)
        goto fail;
    {
        double rr[2];
        if (get_doubles(reach, rr, 2, 0) < 0)
            goto fail;
        c->reach_lo = rr[0], c->reach_hi = rr[1];
    }
    c->a2a2 = c->a2 * c->a2, c->a3a3 = c->a3 * c->a3, c->d3d3 = c->d3 * c->d3, c->d4d4 = c->d4 * c->d4;
    c->two_a2 = 2.0 * c->a2;
    c->fore2 = c->a3 * c->a3 + c->d4 * c->d4;
    c->base3 = py_atan2(c->a3, c->d4);
    Py_DECREF(model);
    Py_DECREF(wide);
    Py_DECREF(reach);
    Py_DECREF(rot);
    PyObject *cap = PyCapsule_New(c, CAPSULE_NAME, consts_free);
    if (cap == NULL)
        PyMem_Free(c);
    return cap;
fail:
    Py_XDECREF(model);
    Py_XDECREF(wide);
    Py_XDECREF(reach);
    Py_XDECREF(rot);
    PyMem_Free(c);
    return NULL;
}

/* init(IKSolution, Unreachable, ndarray, fallback, constants) */
static PyObject *ikc_init(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "init(IKSolution, Unreachable, ndarray, fallback, constants) takes 5 arguments");
        return NULL;
    }
    if (!PyType_Check(args[0]) || !PyType_IsSubtype((PyTypeObject *)args[0], &PyTuple_Type) ||
        !PyExceptionClass_Check(args[1]) || !PyType_Check(args[2]) || !PyCallable_Check(args[3]) ||
        !PyCallable_Check(args[4])) {
        PyErr_SetString(PyExc_TypeError,
                        "init: expected a tuple subclass, an exception class, a type and two callables");
        return NULL;
    }
    Py_INCREF(args[0]);
    Py_XSETREF(IKSolution_type, (PyTypeObject *)args[0]);
    Py_INCREF(args[1]);
    Py_XSETREF(Unreachable_exc, args[1]);
    Py_INCREF(args[2]);
    Py_XSETREF(ndarray_type, (PyTypeObject *)args[2]);
    Py_INCREF(args[3]);
    Py_XSETREF(fallback, args[3]);
    Py_INCREF(args[4]);
    Py_XSETREF(constants_of, args[4]);
    /* Constants cached under the old resolver are forgotten. */
    Py_CLEAR(last_model);
    Py_CLEAR(last_capsule);
    last_consts = NULL;
    Py_RETURN_NONE;
}

static PyMethodDef ikc_methods[] = {
    {"init", (PyCFunction)(void (*)(void))ikc_init, METH_FASTCALL,
     "init(IKSolution, Unreachable, ndarray, fallback, constants): what solve() builds, raises and calls."},
    {"pack", ikc_pack, METH_O, "pack(solver): the constants of an ik._Solver, for solve()."},
    {"solve", (PyCFunction)(void (*)(void))ikc_solve, METH_FASTCALL,
     "solve(model, pose, frame, ref): ik._solve_py(model, pose, frame, ref), in C."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef ikc_module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "_ikc",
    .m_doc = "C kernel of app.kinematics.ik.solve (see _ikc.c).",
    .m_size = -1,
    .m_methods = ikc_methods,
};

PyMODINIT_FUNC PyInit__ikc(void)
{
    if (str_tool == NULL) {
        str_tool = PyUnicode_InternFromString("tool");
        str_flange = PyUnicode_InternFromString("flange");
        if (str_tool == NULL || str_flange == NULL)
            return NULL;
        for (int i = 0; i < 8; i++)
            if ((small_int[i] = PyLong_FromLong(i)) == NULL)
                return NULL;
    }
    PyObject *m = PyModule_Create(&ikc_module);
    if (m != NULL && PyModule_AddStringConstant(m, "SOURCE_SHA256", IKC_SOURCE_SHA256) < 0)
        Py_CLEAR(m);
    return m;
}
