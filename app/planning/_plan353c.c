/*
 * _plan353c: the inner loop of the 3-5-3 particle swarm (app/planning/poly353.py, pso.py) as a C kernel.
 *
 * For P time triples it computes what poly353 computes with numpy: the exact joint peaks (so the joint
 * scale) and the sampled TCP peak speed; and for the swarm its lazy fitness (pso._fitness_py), or a
 * whole iteration of pso.swarm's loop, in one call.  The numpy functions stay the readable reference
 * and the fallback; read them first, the names here are theirs.
 *
 * - The coefficients (poly353.coefficients), the TCP speed (fk.tool_velocity_batch and the norm), the
 *   sample points and the swarm's update are transcribed expression by expression, in numpy's order
 *   of evaluation, with the libm functions numpy uses (its sin and cos are libm's; the reference takes
 *   no pow, whose SIMD code in numpy rounds differently): the same doubles, as far as tested.
 * - The velocity extrema of the quintic are found differently: the reference solves the cubic
 *   acceleration in closed form; here the jerk's roots (the quadratic, solved as the reference does)
 *   split [0, 1] into intervals on which the acceleration is monotone, and each interval whose ends
 *   differ in sign holds one root, found by bracketed Newton iteration.  A root's small error moves
 *   the extremum's value only to second order; the interval ends are candidates as well.
 * - Work whose result cannot matter is skipped, never approximated: a maximum's term that a rigorous
 *   bound keeps below the maximum so far, or a particle's remaining terms once its fitness so far
 *   (a lower bound) is not below its bound.  Each such place says why its bound holds.
 *
 * Built by `python -m app.build` (-O3; and FMA contraction off: a fused a*b + c rounds once
 * where numpy rounds twice).
 *
 * Interface (used by poly353.py and pso.py only).  Every array is a C-contiguous float64 buffer:
 *   move: 37 values (poly353._move): waypoints (4x6, row-major), velocity limits (6), acceleration
 *         limits (6), TCP speed limit
 *   chain: 34 + S values (poly353._chain): per joint cos(alpha), sin(alpha), a, d, offset (5x6, by
 *          field), the tool origin in the flange (3), S, then the S sample points u in [0, 1]
 *   times: P x 3 segment times
 *   peaks(move, times, vmax, amax)           vmax, amax: P x 6, written (poly353.joint_peaks)
 *   joint_scale(move, times, out)            out: P, written (poly353.joint_scale)
 *   tcp_peak(move, chain, times, out)        out: P, written (poly353.tcp_peak)
 *   grid_tcp_peak(move, chain, times, rate) -> the max TCP speed where JointTrajectory.grid(rate)
 *                                            samples one triple's trajectory (poly353.stretch_for_tcp)
 *   fitness(move, chain, times, bound, out) -> n
 *                                            out: P, written (pso._fitness_py); n: how many particles
 *                                            needed the TCP speed
 *   step(move, chain, x, v, pbest, pfit, r, omega, c1, c2, vmax, lo, hi, g) -> (g, n)
 *                                            one iteration of pso.swarm, in place (see k_step)
 * fitness() stops early where a particle cannot come below its bound: such a particle gets a lower
 * bound of its fitness that is not below `bound` (as the reference gives its joint-only value), and
 * whether a particle needs the TCP speed is decided exactly as in the reference.  The swarm uses a
 * value only where it is below the bound.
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

#ifndef PLAN353C_SOURCE_SHA256 /* set by build.py: poly353.py uses no build of another version of this file */
#define PLAN353C_SOURCE_SHA256 ""
#endif

#define MOVE_LEN 37
#define CHAIN_HEAD 34

/* np.maximum: the larger, NaN if either is NaN. */
static inline double npmax(double a, double b)
{
    return (a >= b || isnan(a)) ? a : b;
}

/* ---- the move: waypoints and limits ------------------------------------------------------------- */

typedef struct {
    double q0[6], q1[6], q2[6];
    double h1[6], h3[6], h[6];  /* q1 - q0, q3 - q2, q2 - q1 */
    double ah1[6], ah3[6];      /* |q1 - q0|, |q3 - q2| (joint_peaks) */
    double vlim[6], alim[6], tcp;
} Move;

static void move_of(const double *m, Move *mv)
{
    for (int j = 0; j < 6; j++) {
        double q0 = m[j], q1 = m[6 + j], q2 = m[12 + j], q3 = m[18 + j];
        mv->q0[j] = q0;
        mv->q1[j] = q1;
        mv->q2[j] = q2;
        mv->h1[j] = q1 - q0;
        mv->h3[j] = q3 - q2;
        mv->h[j] = q2 - q1;
        mv->ah1[j] = fabs(q1 - q0);
        mv->ah3[j] = fabs(q3 - q2);
        mv->vlim[j] = m[24 + j];
        mv->alim[j] = m[30 + j];
    }
    mv->tcp = m[36];
}

/* ---- one time triple: the powers that coefficients() and quintic_peaks() take ------------------ */

typedef struct {
    double t1, t2, t3;
    double t1s, t3s, T2; /* t1**2, t3**2, T**2: numpy squares these (x * x) */
    double pw[6];        /* T**k (quintic_peaks), also the coefficients' T**3 .. T**5 */
    double t1c, t3c;     /* t1**3, t3**3 (the cubics' coefficients, for the TCP speed only) */
    int have_pw, have_cubic;
} Times;

static void times_of(const double *x, Times *t)
{
    double t1 = x[0], T = x[1], t3 = x[2];
    t->t1 = t1;
    t->t2 = T;
    t->t3 = t3;
    t->t1s = t1 * t1;
    t->t3s = t3 * t3;
    t->T2 = T * T;
    t->have_pw = t->have_cubic = 0;
}

/* The powers of T, once per triple where a quintic is needed: the products T * T * ... of the
 * reference (`coefficients`, the cumulative product in `quintic_peaks`), in its order. */
static void need_pw(Times *t)
{
    if (t->have_pw)
        return;
    double T = t->t2;
    t->pw[0] = 1.0;
    t->pw[1] = T;
    for (int k = 2; k < 6; k++)
        t->pw[k] = t->pw[k - 1] * T;
    t->have_pw = 1;
}

static void need_cubic(Times *t)
{
    if (t->have_cubic)
        return;
    t->t1c = t->t1 * t->t1 * t->t1;
    t->t3c = t->t3 * t->t3 * t->t3;
    t->have_cubic = 1;
}

/* poly353.coefficients for joint j, the quintic: ascending powers of local time. */
static void quintic_coefficients(const Move *m, Times *t, int j, double c2[6])
{
    need_pw(t);
    double h1 = m->h1[j], h3 = m->h3[j], h = m->h[j], T = t->t2;
    double v1 = 3.0 * h1 / t->t1, a1 = 6.0 * h1 / t->t1s;
    double v2 = 3.0 * h3 / t->t3, a2 = -6.0 * h3 / t->t3s;
    c2[0] = m->q1[j];
    c2[1] = v1;
    c2[2] = a1 / 2.0;
    c2[3] = (20.0 * h - (8.0 * v2 + 12.0 * v1) * T - (3.0 * a1 - a2) * t->T2) / (2.0 * t->pw[3]);
    c2[4] = (-30.0 * h + (14.0 * v2 + 16.0 * v1) * T + (3.0 * a1 - 2.0 * a2) * t->T2) / (2.0 * t->pw[4]);
    c2[5] = (12.0 * h - 6.0 * (v2 + v1) * T + (a2 - a1) * t->T2) / (2.0 * t->pw[5]);
}

/* poly353.coefficients for joint j, the two cubics. */
static void cubic_coefficients(const Move *m, Times *t, int j, double c1[4], double c3[4])
{
    need_cubic(t);
    double k1 = m->h1[j] / t->t1c, k3 = m->h3[j] / t->t3c;
    c1[0] = m->q0[j];
    c1[1] = 0.0;
    c1[2] = 0.0;
    c1[3] = k1;
    c3[0] = m->q2[j];
    c3[1] = 3.0 * k3 * t->t3s;
    c3[2] = -3.0 * k3 * t->t3;
    c3[3] = k3;
}

/* ---- the quintic's peaks (poly353.quintic_peaks) ----------------------------------------------- */

/* poly353._poly_at: ascending coefficients c[0..n-1] at x, Horner from the top. */
static inline double poly_at(const double *c, int n, double x)
{
    double y = 0.0;
    for (int k = n - 1; k >= 0; k--)
        y = y * x + c[k];
    return y;
}

/* The real roots in (0, 1) of the quadratic c[0] + c[1] u + c[2] u^2, as poly353._real_roots_01 finds
 * them (normalised, the stable pair, a degenerate leading coefficient falling back to the line). */
static int quadratic_roots_01(const double c[3], double out[2])
{
    double scale = npmax(npmax(fabs(c[0]), fabs(c[1])), fabs(c[2]));
    double s = scale > 0.0 ? scale : 1.0;
    double c0 = c[0] / s, b1 = c[1] / s, qa = c[2] / s;
    double r[2] = {NAN, NAN};
    if (fabs(qa) > 1e-9) {
        double disc = b1 * b1 - 4.0 * qa * c0;
        double sq = disc >= 0.0 ? sqrt(disc) : NAN;
        double qq = -0.5 * (b1 + copysign(sq, b1));
        r[0] = qq / qa;
        r[1] = qq != 0.0 ? c0 / qq : NAN;
    } else if (fabs(b1) > 1e-12) {
        r[0] = -c0 / b1;
    }
    int n = 0;
    for (int k = 0; k < 2; k++)
        if (r[k] > 0.0 && r[k] < 1.0)
            out[n++] = r[k];
    return n;
}

/* The root in (l, r) of the cubic acc, monotone there, with acc(l) = fl and acc(r) = fr of opposite
 * signs: Newton's method on the derivative jerk, kept inside the shrinking bracket; where a Newton step
 * would leave it, the secant through the bracket's ends (and where that fails, its middle) instead.
 * It stops after a Newton step below 1e-9 (of the unit interval): Newton's error after such a step is
 * of the order of its square, and a root's error moves the extremum's value only to second order
 * (third, near a double root, where the velocity is flat). */
static double bracketed_root(const double acc[4], const double jerk[3], double l, double r, double fl,
                             double fr)
{
    double x = l + (r - l) * (fl / (fl - fr)); /* the secant through the ends */
    if (!(x > l && x < r))
        x = 0.5 * (l + r);
    for (int it = 0; it < 100; it++) {
        double f = poly_at(acc, 4, x);
        if (f == 0.0)
            return x;
        if ((f < 0.0) == (fl < 0.0)) {
            l = x;
            fl = f;
        } else {
            r = x;
            fr = f;
        }
        double xn = x - f / poly_at(jerk, 3, x);
        if (fabs(xn - x) <= 1e-9) /* converged (outside the bracket only by rounding: then x) */
            return xn > l && xn < r ? xn : x;
        if (!(xn > l && xn < r)) {
            xn = l + (r - l) * (fl / (fl - fr));
            if (!(xn > l && xn < r)) {
                xn = 0.5 * (l + r);
                if (!(xn > l && xn < r)) /* l and r adjacent doubles */
                    return xn;
            }
        }
        x = xn;
    }
    return x;
}

/* One joint's quintic in normalised time u = tau / T (poly353.quintic_peaks), in two steps:
 * quintic_prepare() finds the exact acceleration peak and a lower bound of the velocity peak (its value
 * at the ends, at the jerk's roots, at the secant estimates of the acceleration's roots), without any
 * iteration; quintic_vpeak() then finds the velocity's interior extrema. */
typedef struct {
    double vel[5], acc[4], jerk[3]; /* d/du of q, ... */
    double pts[4], fs[4], vs[4];    /* 0, the jerk's roots (sorted), 1; acc and |vel| there */
    int np;
    double vlow; /* the largest |vel| found so far */
    double amax; /* max |acc|, exact */
} Quintic;

static void quintic_prepare(const double c2[6], const Times *t, Quintic *qn)
{
    double cu[6], *vel = qn->vel, *acc = qn->acc, *jerk = qn->jerk;
    for (int k = 0; k < 6; k++)
        cu[k] = c2[k] * t->pw[k];
    for (int k = 0; k < 5; k++)
        vel[k] = cu[k + 1] * (double)(k + 1);
    for (int k = 0; k < 4; k++)
        acc[k] = vel[k + 1] * (double)(k + 1);
    for (int k = 0; k < 3; k++)
        jerk[k] = acc[k + 1] * (double)(k + 1);

    /* Acceleration: at the ends or at a root of the jerk. */
    double crit[2], fc[2];
    int nc = quadratic_roots_01(jerk, crit);
    double f0 = poly_at(acc, 4, 0.0), f1 = poly_at(acc, 4, 1.0);
    double amax = npmax(fabs(f0), fabs(f1));
    for (int k = 0; k < nc; k++) {
        fc[k] = poly_at(acc, 4, crit[k]);
        amax = npmax(amax, fabs(fc[k]));
    }
    qn->amax = amax;

    /* Velocity: at the ends or at a root of the acceleration.  Between the jerk's roots (sorted) the
     * acceleration is monotone, so a sign change between two of these points brackets one root. */
    int np = 0;
    qn->pts[np] = 0.0;
    qn->fs[np++] = f0;
    if (nc == 2 && crit[1] < crit[0]) {
        qn->pts[np] = crit[1];
        qn->fs[np++] = fc[1];
        nc = 1;
    }
    for (int k = 0; k < nc; k++) {
        qn->pts[np] = crit[k];
        qn->fs[np++] = fc[k];
    }
    qn->pts[np] = 1.0;
    qn->fs[np++] = f1;
    qn->np = np;
    /* Any point's |vel| is at most the peak: the points above (the jerk's roots, where the velocity is
     * flattest, are harmless and make it robust), and where the secant puts each root. */
    double vlow = -INFINITY;
    for (int k = 0; k < np; k++) {
        qn->vs[k] = fabs(poly_at(vel, 5, qn->pts[k]));
        vlow = npmax(vlow, qn->vs[k]);
    }
    for (int k = 0; k + 1 < np; k++) {
        double fl = qn->fs[k], fr = qn->fs[k + 1], l = qn->pts[k], r = qn->pts[k + 1];
        if ((fl < 0.0 && fr > 0.0) || (fl > 0.0 && fr < 0.0)) {
            double x = l + (r - l) * (fl / (fl - fr));
            if (x > l && x < r)
                vlow = npmax(vlow, fabs(poly_at(vel, 5, x)));
        }
    }
    qn->vlow = vlow;
}

/* The exact max |vel| of a prepared quintic, in physical units (/ T), or with vfloor > 0 a value not
 * above vfloor where the exact one is not above it either: an interior extremum that cannot pass the
 * max so far nor vfloor is not looked for.  On each bracket the acceleration is monotone, so at its
 * root u* |acc| is at most its value at either end, and |vel(u*)| <= |vel(end)| + |acc(end)| (r - l);
 * the margin covers rounding. */
static double quintic_vpeak(const Quintic *qn, const Times *t, double vfloor)
{
    double vmax = qn->vlow;
    double floor_u = vfloor * t->t2 / (1.0 + 1e-12); /* vfloor in the units of vel (d/du) */
    for (int k = 0; k + 1 < qn->np; k++) {
        double fl = qn->fs[k], fr = qn->fs[k + 1];
        if ((fl < 0.0 && fr > 0.0) || (fl > 0.0 && fr < 0.0)) {
            double w = qn->pts[k + 1] - qn->pts[k];
            double bound = fmin(qn->vs[k] + fabs(fl) * w, qn->vs[k + 1] + fabs(fr) * w);
            if (bound * (1.0 + 1e-12) <= npmax(vmax, floor_u))
                continue;
            double u = bracketed_root(qn->acc, qn->jerk, qn->pts[k], qn->pts[k + 1], fl, fr);
            vmax = npmax(vmax, fabs(poly_at(qn->vel, 5, u)));
        }
    }
    return vmax / t->t2;
}

/* The cubics' peaks of joint j, as joint_peaks takes them: 3|h|/t and 6|h|/t^2, the larger end. */
static inline double cubic_vpeak(const Move *m, const Times *t, int j)
{
    return npmax(3.0 * m->ah1[j] / t->t1, 3.0 * m->ah3[j] / t->t3);
}

static inline double cubic_apeak(const Move *m, const Times *t, int j)
{
    return npmax(6.0 * m->ah1[j] / t->t1s, 6.0 * m->ah3[j] / t->t3s);
}

/* poly353.joint_peaks for joint j; with vfloor > 0, *vmax is exact only where it exceeds vfloor. */
static void joint_peak(const Move *m, Times *t, int j, double vfloor, double *vmax, double *amax)
{
    double c2[6];
    Quintic qn;
    quintic_coefficients(m, t, j, c2);
    quintic_prepare(c2, t, &qn);
    *vmax = npmax(cubic_vpeak(m, t, j), quintic_vpeak(&qn, t, vfloor));
    *amax = npmax(cubic_apeak(m, t, j), qn.amax / t->T2);
}

/* poly353.joint_scale of one triple: the max over the joints of vmax / v_lim, and of amax / a_lim under
 * a root.  Dividing each term before taking the max gives the same (division by a positive number keeps
 * the order), which lets the terms come one by one: a joint's velocity need only be exact where it
 * would raise the max so far. */
static double joint_scale(const Move *m, Times *t)
{
    double lv = -INFINITY, la = -INFINITY;
    for (int j = 0; j < 6; j++)
        lv = npmax(lv, cubic_vpeak(m, t, j) / m->vlim[j]);
    for (int j = 0; j < 6; j++) {
        double vmax, amax;
        joint_peak(m, t, j, lv * m->vlim[j], &vmax, &amax);
        lv = npmax(lv, vmax / m->vlim[j]);
        la = npmax(la, amax / m->alim[j]);
    }
    return npmax(lv, sqrt(la));
}

/* ---- the TCP speed (poly353.tcp_peak, fk.tool_velocity_batch) ---------------------------------- */

typedef struct {
    double ca[6], sa[6], a[6], nsad[6], cad[6], off[6]; /* nsad = -sa * d, cad = ca * d */
    double tx, ty, tz;
    double reach[6]; /* a bound of |tool - origin of frame i|, with a margin; see tcp_peak() */
    Py_ssize_t ns;
    const double *u;
} Chain;

static void chain_of(const double *c, Py_ssize_t ns, Chain *ch)
{
    for (int i = 0; i < 6; i++) {
        double ca = c[i], sa = c[6 + i], d = c[18 + i];
        ch->ca[i] = ca;
        ch->sa[i] = sa;
        ch->a[i] = c[12 + i];
        ch->nsad[i] = -sa * d;
        ch->cad[i] = ca * d;
        ch->off[i] = c[24 + i];
    }
    ch->tx = c[30];
    ch->ty = c[31];
    ch->tz = c[32];
    /* The tool from frame i's origin: the links after i, (a, -sa d, ca d) turned, then the tool offset. */
    double beyond = sqrt(ch->tx * ch->tx + ch->ty * ch->ty + ch->tz * ch->tz);
    for (int i = 5; i >= 0; i--) {
        ch->reach[i] = beyond * (1.0 + 1e-9);
        beyond += sqrt(ch->a[i] * ch->a[i] + ch->nsad[i] * ch->nsad[i] + ch->cad[i] * ch->cad[i]);
    }
    ch->ns = ns;
    ch->u = c + CHAIN_HEAD;
}

/* |J_v(q) q̇| at the tool origin: the MD-H chain as tool_velocity_batch carries it.  Where rho is not
 * NULL, also |tool - o_i| for each joint's frame origin o_i. */
static double tool_speed(const Chain *ch, const double q[6], const double qd[6], double rho[6])
{
    double r[9] = {1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0};
    double p[3] = {0.0, 0.0, 0.0};
    double o[6][3], z[6][3];
    for (int i = 0; i < 6; i++) {
        double ca = ch->ca[i], sa = ch->sa[i], a = ch->a[i], nsad = ch->nsad[i], cad = ch->cad[i];
        double th = q[i] + ch->off[i];
        double ct = cos(th), st = sin(th);
        for (int k = 0; k < 3; k++)
            p[k] = p[k] + r[3 * k] * a + r[3 * k + 1] * nsad + r[3 * k + 2] * cad;
        for (int k = 0; k < 3; k++) {
            double r0 = r[3 * k], r1 = r[3 * k + 1], r2 = r[3 * k + 2];
            double y = r1 * ca + r2 * sa;
            double zz = r2 * ca - r1 * sa;
            r[3 * k] = r0 * ct + y * st;
            r[3 * k + 1] = y * ct - r0 * st;
            r[3 * k + 2] = zz;
        }
        for (int k = 0; k < 3; k++) {
            o[i][k] = p[k];
            z[i][k] = r[3 * k + 2];
        }
    }
    double pt[3];
    for (int k = 0; k < 3; k++)
        pt[k] = p[k] + r[3 * k] * ch->tx + r[3 * k + 1] * ch->ty + r[3 * k + 2] * ch->tz;
    double vx = 0.0, vy = 0.0, vz = 0.0;
    for (int i = 0; i < 6; i++) {
        double dx = pt[0] - o[i][0], dy = pt[1] - o[i][1], dz = pt[2] - o[i][2];
        double w = qd[i];
        vx += (z[i][1] * dz - z[i][2] * dy) * w;
        vy += (z[i][2] * dx - z[i][0] * dz) * w;
        vz += (z[i][0] * dy - z[i][1] * dx) * w;
        if (rho != NULL)
            rho[i] = sqrt(dx * dx + dy * dy + dz * dz);
    }
    return sqrt(vx * vx + vy * vy + vz * vz);
}

#define MAX_HELD 64 /* points per segment whose states tcp_peak holds (on the stack); beyond, in turn */

/* q and qd of the six joints at local time tau, from coefficients c[power][joint] of degree deg - 1:
 * the Horner steps of poly353.tcp_peak, the joints side by side. */
static inline void joint_states(const double (*c)[6], int deg, double tau, double q[6], double qd[6])
{
    for (int j = 0; j < 6; j++)
        q[j] = qd[j] = 0.0;
    for (int e = deg - 1; e >= 0; e--)
        for (int j = 0; j < 6; j++) {
            qd[j] = qd[j] * tau + q[j];
            q[j] = q[j] * tau + c[e][j];
        }
}

/* Max TCP speed over the samples of one triple (poly353.tcp_peak), the quintics' coefficients given
 * where known (else NULL).  With lam > 0 (fitness()), the max is exact only where it exceeds lam times
 * the limit (it enters npmax(lam, max / limit) only), and the samples stop early, with the max so far,
 * once npmax(lam, max / limit) * total >= bound.  The exact peak: lam = 0, bound = INFINITY.
 *
 * The max does not depend on the order of the samples, and a sample's speed is at most
 * sum_i |qd_i| * reach_i (|z_i x (tool - o_i)| <= |tool - o_i| <= reach_i, whose margin is far above
 * rounding): so the sample with the largest such bound comes first, and of the others only those whose
 * bound reaches the max so far (and lam times the limit) are computed. */
static double tcp_peak(const Move *m, const Chain *ch, Times *t, double (*quintics)[6], double lam,
                       double total, double bound)
{
    double c1[4][6], c2[6][6], c3[4][6];
    for (int j = 0; j < 6; j++) {
        double a1[4], a2[6], a3[4];
        if (quintics == NULL)
            quintic_coefficients(m, t, j, a2);
        cubic_coefficients(m, t, j, a1, a3);
        for (int e = 0; e < 6; e++)
            c2[e][j] = quintics == NULL ? a2[e] : quintics[j][e];
        for (int e = 0; e < 4; e++) {
            c1[e][j] = a1[e];
            c3[e][j] = a3[e];
        }
    }
    const double seg_t[3] = {t->t1, t->t2, t->t3};
    const double (*seg_c[3])[6] = {c1, c2, c3};
    const int seg_deg[3] = {4, 6, 4};
    Py_ssize_t ns = ch->ns;
    double smax = -INFINITY, floor = lam * m->tcp * (1.0 - 1e-12);
    if (ns > MAX_HELD) { /* every sample, in turn */
        for (int s = 0; s < 3; s++)
            for (Py_ssize_t k = 0; k < ns; k++) {
                double q[6], qd[6];
                joint_states(seg_c[s], seg_deg[s], seg_t[s] * ch->u[k], q, qd);
                smax = npmax(smax, tool_speed(ch, q, qd, NULL));
                if (npmax(lam, smax / m->tcp) * total >= bound)
                    return smax;
            }
        return smax;
    }
    double qs[3 * MAX_HELD][6], qds[3 * MAX_HELD][6], key[3 * MAX_HELD];
    Py_ssize_t n = 0, first = 0;
    for (int s = 0; s < 3; s++)
        for (Py_ssize_t k = 0; k < ns; k++, n++) {
            joint_states(seg_c[s], seg_deg[s], seg_t[s] * ch->u[k], qs[n], qds[n]);
            double b = 0.0;
            for (int j = 0; j < 6; j++)
                b += fabs(qds[n][j]) * ch->reach[j];
            key[n] = isnan(b) ? INFINITY : b; /* NaN: computed */
            if (key[n] > key[first])
                first = n;
        }
    /* The last computed sample (q_ref, its rho) bounds the others more tightly: |tool - o_i| depends on
     * the joints after i only, and turning joint m by dq moves the tool by at most |dq| reach_m, so
     * |tool - o_i| <= rho_i + sum_{m > i} |q_m - q_ref_m| reach_m. */
    double rho[6], qref[6];
    int have_ref = 0;
    for (Py_ssize_t i = -1; i < n; i++) {
        Py_ssize_t k = i < 0 ? first : i;
        double need = npmax(smax, floor); /* a sample whose speed is below this has no effect */
        if (k == first ? i >= 0 : key[k] < need)
            continue;
        if (have_ref) {
            double after = 0.0, b = 0.0;
            for (int j = 5; j >= 0; j--) {
                b += fabs(qds[k][j]) * fmin(ch->reach[j], rho[j] + after);
                after += fabs(qs[k][j] - qref[j]) * ch->reach[j];
            }
            if (b * (1.0 + 1e-9) < need)
                continue;
        }
        smax = npmax(smax, tool_speed(ch, qs[k], qds[k], rho));
        memcpy(qref, qs[k], sizeof qref);
        have_ref = 1;
        if (npmax(lam, smax / m->tcp) * total >= bound)
            return smax;
    }
    return smax;
}

/* ---- the swarm's fitness (pso._fitness_py) ------------------------------------------------------ */

/* The joint scale so far: the largest velocity ratio and acceleration ratio, and whose they are. */
typedef struct {
    double lv, la;
    int jv, ja;
} Scale;

static inline double scale_of(const Scale *sc)
{
    return npmax(sc->lv, sqrt(sc->la));
}

static inline void add_v(Scale *sc, int j, double v)
{
    if (!(sc->lv >= v)) {
        sc->lv = npmax(sc->lv, v);
        sc->jv = j;
    }
}

static inline void add_a(Scale *sc, int j, double a)
{
    if (!(sc->la >= a)) {
        sc->la = npmax(sc->la, a);
        sc->ja = j;
    }
}

/* Joint j's terms: its cubics' peaks, and its quintic's (coefficients into c2).  quintic_terms()
 * returns 1 as soon as the scale so far times `total` is not below `bound`, before the velocity's
 * interior extrema where it can. */
static inline void cubic_terms(const Move *m, const Times *t, int j, Scale *sc)
{
    add_v(sc, j, cubic_vpeak(m, t, j) / m->vlim[j]);
    add_a(sc, j, cubic_apeak(m, t, j) / m->alim[j]);
}

static int quintic_terms(const Move *m, Times *t, int j, double c2[6], double total, double bound, Scale *sc)
{
    Quintic qn;
    quintic_coefficients(m, t, j, c2);
    quintic_prepare(c2, t, &qn);
    add_a(sc, j, qn.amax / t->T2 / m->alim[j]);
    add_v(sc, j, qn.vlow / t->t2 / m->vlim[j]);
    if (scale_of(sc) * total >= bound)
        return 1;
    add_v(sc, j, quintic_vpeak(&qn, t, sc->lv * m->vlim[j]) / m->vlim[j]);
    return scale_of(sc) * total >= bound;
}

/* Joint j to the front of the permutation `order`, the others in their order after it. */
static inline void to_front(int order[6], int j)
{
    int k = 0;
    while (k < 5 && order[k] != j)
        k++;
    memmove(order + 1, order, (size_t)k * sizeof *order);
    order[0] = j;
}

/* lam * total, or, where that is not below `bound`, a lower bound of it that is not below `bound`;
 * *tcp_needed says whether the particle needed its TCP speed (lam * total < bound, lam exact).
 *
 * The joint scale is taken term by term, stopping as soon as the scale so far (a lower bound of the
 * exact one) rules the particle out: first the whole of joint order[0], then the other joints' cubics
 * (a few divisions), then their quintics in `order`, a permutation of the joints that the caller keeps
 * from particle to particle: the joint that last ruled one out, or bound its scale, goes to the front.
 * None of this changes a value below the bound, nor which particles need the TCP speed. */
static double fitness(const Move *m, const Chain *ch, const double *x, double bound, int order[6],
                      int *tcp_needed)
{
    Times t;
    times_of(x, &t);
    double total = x[0] + x[1] + x[2], c2[6][6];
    Scale sc = {-INFINITY, -INFINITY, 0, 0};
    int first = order[0];
    *tcp_needed = 0;
    cubic_terms(m, &t, first, &sc);
    if (quintic_terms(m, &t, first, c2[first], total, bound, &sc))
        return scale_of(&sc) * total;
    for (int j = 0; j < 6; j++)
        if (j != first)
            cubic_terms(m, &t, j, &sc);
    double fit = scale_of(&sc) * total;
    if (fit >= bound)
        return fit;
    for (int k = 1; k < 6; k++) {
        int j = order[k];
        if (quintic_terms(m, &t, j, c2[j], total, bound, &sc)) {
            to_front(order, j);
            return scale_of(&sc) * total;
        }
    }
    double lam = scale_of(&sc);
    to_front(order, sc.lv >= sqrt(sc.la) ? sc.jv : sc.ja);
    fit = lam * total;
    if (!(fit < bound)) /* NaN */
        return fit;
    *tcp_needed = 1;
    double tcp = tcp_peak(m, ch, &t, c2, lam, total, bound) / m->tcp;
    return npmax(lam, tcp) * total;
}

/* ---- the Python interface ----------------------------------------------------------------------- */

/* A C-contiguous float64 buffer of `obj`, writable if asked; its length in doubles in *n. */
static int get_doubles(PyObject *obj, Py_buffer *view, int writable, const char *name, Py_ssize_t *n)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0)
        return -1;
    const char *f = view->format;
    if (view->itemsize != 8 || f == NULL || !(strcmp(f, "d") == 0 || strcmp(f, "<d") == 0 ||
                                              strcmp(f, "=d") == 0)) {
        PyBuffer_Release(view);
        PyErr_Format(PyExc_TypeError, "%s: expected a contiguous float64 array", name);
        return -1;
    }
    *n = view->len / 8;
    return 0;
}

#define MAX_ARGS 14

/* The arguments of a call, checked: buffers (held until release()), the move and chain unpacked, and
 * the scalars. */
typedef struct {
    Py_buffer view[MAX_ARGS];
    int held[MAX_ARGS];
    double *buf[MAX_ARGS];
    double d[MAX_ARGS];      /* 'd' arguments */
    Py_ssize_t idx[MAX_ARGS]; /* 'i' arguments */
    Move move;
    Chain chain;
    Py_ssize_t p; /* particles */
} Args;

static void release(Args *a)
{
    for (int i = 0; i < MAX_ARGS; i++)
        if (a->held[i]) {
            PyBuffer_Release(&a->view[i]);
            a->held[i] = 0;
        }
}

/* Reads args by `kinds`, one letter each.  Buffers: 'm' the move, 'c' the chain, 't' times (P x 3, which
 * sets P), 'T' the same written, 'w' written P x 3, 'r' read 2 x P x 3, 'b' read P, 'o' written P,
 * 'O' written P x 6.  Scalars: 'd' a float, 'i' an index in [0, P). */
static int parse(const char *fn, PyObject *const *args, Py_ssize_t nargs, const char *kinds, Args *a)
{
    Py_ssize_t want = (Py_ssize_t)strlen(kinds);
    memset(a->held, 0, sizeof a->held);
    a->p = -1;
    if (nargs != want) {
        PyErr_Format(PyExc_TypeError, "%s takes %zd arguments, got %zd", fn, want, nargs);
        return -1;
    }
    Py_ssize_t n[MAX_ARGS];
    for (Py_ssize_t i = 0; i < want; i++) {
        char k = kinds[i];
        if (k == 'd') {
            a->d[i] = PyFloat_AsDouble(args[i]);
            if (a->d[i] == -1.0 && PyErr_Occurred())
                goto fail;
            continue;
        }
        if (k == 'i') {
            a->idx[i] = PyNumber_AsSsize_t(args[i], PyExc_OverflowError);
            if (a->idx[i] == -1 && PyErr_Occurred())
                goto fail;
            continue;
        }
        if (get_doubles(args[i], &a->view[i], strchr("TwoO", k) != NULL, fn, &n[i]) < 0)
            goto fail;
        a->held[i] = 1;
        a->buf[i] = a->view[i].buf;
        if (k == 't' || k == 'T')
            a->p = n[i] / 3;
    }
    for (Py_ssize_t i = 0; i < want; i++) {
        const double *buf = a->buf[i];
        int ok = 1;
        switch (kinds[i]) {
        case 'm':
            ok = n[i] == MOVE_LEN;
            if (ok)
                move_of(buf, &a->move);
            break;
        case 'c': {
            double nsd = n[i] >= CHAIN_HEAD ? buf[CHAIN_HEAD - 1] : -1.0;
            Py_ssize_t ns = nsd >= 1.0 && nsd <= (double)n[i] ? (Py_ssize_t)nsd : -1;
            ok = ns >= 1 && (double)ns == nsd && n[i] == CHAIN_HEAD + ns;
            if (ok)
                chain_of(buf, ns, &a->chain);
            break;
        }
        case 't':
        case 'T':
        case 'w':
            ok = n[i] == 3 * a->p;
            break;
        case 'r':
            ok = n[i] == 6 * a->p;
            break;
        case 'o':
        case 'b':
            ok = n[i] == a->p;
            break;
        case 'O':
            ok = n[i] == 6 * a->p;
            break;
        case 'i':
            ok = a->idx[i] >= 0 && a->idx[i] < a->p;
            break;
        }
        if (!ok) {
            PyErr_Format(PyExc_ValueError, "%s: argument %zd has the wrong %s", fn, i + 1,
                         kinds[i] == 'i' ? "value" : "length");
            goto fail;
        }
    }
    return 0;
fail:
    release(a);
    return -1;
}

static PyObject *k_peaks(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Args a;
    if (parse("peaks(move, times, vmax, amax)", args, nargs, "mtOO", &a) < 0)
        return NULL;
    const double *x = a.buf[1];
    double *vo = a.buf[2], *ao = a.buf[3];
    for (Py_ssize_t i = 0; i < a.p; i++) {
        Times t;
        times_of(x + 3 * i, &t);
        for (int j = 0; j < 6; j++)
            joint_peak(&a.move, &t, j, 0.0, &vo[6 * i + j], &ao[6 * i + j]);
    }
    release(&a);
    Py_RETURN_NONE;
}

static PyObject *k_joint_scale(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Args a;
    if (parse("joint_scale(move, times, out)", args, nargs, "mto", &a) < 0)
        return NULL;
    const double *x = a.buf[1];
    double *out = a.buf[2];
    for (Py_ssize_t i = 0; i < a.p; i++) {
        Times t;
        times_of(x + 3 * i, &t);
        out[i] = joint_scale(&a.move, &t);
    }
    release(&a);
    Py_RETURN_NONE;
}

static PyObject *k_tcp_peak(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Args a;
    if (parse("tcp_peak(move, chain, times, out)", args, nargs, "mcto", &a) < 0)
        return NULL;
    const double *x = a.buf[2];
    double *out = a.buf[3];
    for (Py_ssize_t i = 0; i < a.p; i++) {
        Times t;
        times_of(x + 3 * i, &t);
        out[i] = tcp_peak(&a.move, &a.chain, &t, NULL, 0.0, 0.0, INFINITY);
    }
    release(&a);
    Py_RETURN_NONE;
}

static PyObject *k_fitness(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Args a;
    if (parse("fitness(move, chain, times, bound, out)", args, nargs, "mctbo", &a) < 0)
        return NULL;
    const double *x = a.buf[2], *bound = a.buf[3];
    double *out = a.buf[4];
    long evals = 0;
    int order[6] = {0, 1, 2, 3, 4, 5}; /* from particle to particle */
    for (Py_ssize_t i = 0; i < a.p; i++) {
        int needed;
        out[i] = fitness(&a.move, &a.chain, x + 3 * i, bound[i], order, &needed);
        evals += needed;
    }
    release(&a);
    return PyLong_FromLong(evals);
}

/* numpy's clip of a float: NaN stays, then max with lo, then min with hi (as _NPY_CLIP). */
static inline double np_clip(double x, double lo, double hi)
{
    double y = isnan(x) ? x : (x > lo ? x : lo);
    return isnan(y) ? y : (y < hi ? y : hi);
}

/* grid_tcp_peak(move, chain, times, rate) -> float: the max TCP speed of the 3-5-3 of one triple (1 x 3)
 * where JointTrajectory.grid(rate) samples it (poly353.stretch_for_tcp's check): the times k / rate from
 * 0, the end added where they fall short of it, each sampled as JointTrajectory.sample_many does (its
 * clips, searchsorted and Horner steps, qd zero from the end on). */
static PyObject *k_grid_tcp_peak(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Args a;
    if (parse("grid_tcp_peak(move, chain, times, rate)", args, nargs, "mctd", &a) < 0)
        return NULL;
    double rate = a.d[3];
    if (a.p != 1) {
        release(&a);
        PyErr_SetString(PyExc_ValueError, "grid_tcp_peak: one time triple");
        return NULL;
    }
    Times t;
    times_of(a.buf[2], &t);
    const double seg_t[3] = {t.t1, t.t2, t.t3};
    const double starts[4] = {0.0, t.t1, t.t1 + t.t2, t.t1 + t.t2 + t.t3}; /* np.cumsum: in turn */
    double duration = starts[3], span = floor(duration * rate + 1e-9);
    if (!(span >= 0.0 && span < 1e9)) {
        release(&a);
        PyErr_SetString(PyExc_ValueError, "grid_tcp_peak: the grid is empty or too long");
        return NULL;
    }
    double c1[4][6], c2[6][6], c3[4][6];
    for (int j = 0; j < 6; j++) {
        double a1[4], a2[6], a3[4];
        quintic_coefficients(&a.move, &t, j, a2);
        cubic_coefficients(&a.move, &t, j, a1, a3);
        for (int e = 0; e < 6; e++)
            c2[e][j] = a2[e];
        for (int e = 0; e < 4; e++) {
            c1[e][j] = a1[e];
            c3[e][j] = a3[e];
        }
    }
    const double (*seg_c[3])[6] = {c1, c2, c3};
    const int seg_deg[3] = {4, 6, 4};
    Py_ssize_t n = (Py_ssize_t)span + 1;
    double smax = -INFINITY;
    for (Py_ssize_t k = 0; k <= n; k++) {
        double tk;
        if (k < n)
            tk = (double)k / rate;
        else if ((double)(n - 1) / rate < duration)
            tk = duration;
        else
            break;
        tk = np_clip(tk, 0.0, duration);
        int s = 0; /* searchsorted(starts, tk, "right") - 1, clipped to the segments */
        while (s < 3 && starts[s + 1] <= tk)
            s++;
        s = s > 2 ? 2 : s;
        double q[6], qd[6];
        joint_states(seg_c[s], seg_deg[s], np_clip(tk - starts[s], 0.0, seg_t[s]), q, qd);
        if (tk >= duration)
            for (int j = 0; j < 6; j++)
                qd[j] = 0.0;
        smax = npmax(smax, tool_speed(&a.chain, q, qd, NULL));
    }
    release(&a);
    return PyFloat_FromDouble(smax);
}

/* step(move, chain, x, v, pbest, pfit, r, omega, c1, c2, vmax, lo, hi, g) -> (g, n): one iteration of
 * pso.swarm's loop, in place (x, v, pbest: P x 3; pfit: P; r: the iteration's rng.random((2, P, 3))),
 * expression by expression as numpy evaluates it:
 *     v = omega * v + c1 * r1 * (pbest - x) + c2 * r2 * (pbest[g] - x); clip(v, -vmax, vmax)
 *     x = clip(x + v, lo, hi); fit, n = fitness(x, pfit); better: pbest, pfit = x, fit
 *     g = argmin(pfit)  (the first minimum; the first NaN where there is one) */
static PyObject *k_step(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Args a;
    if (parse("step(move, chain, x, v, pbest, pfit, r, omega, c1, c2, vmax, lo, hi, g)", args, nargs,
              "mcTwworddddddi", &a) < 0)
        return NULL;
    double *x = a.buf[2], *v = a.buf[3], *pbest = a.buf[4], *pfit = a.buf[5];
    const double *r1 = a.buf[6], *r2 = a.buf[6] + 3 * a.p;
    double omega = a.d[7], c1 = a.d[8], c2 = a.d[9], vmax = a.d[10], lo = a.d[11], hi = a.d[12];
    Py_ssize_t p = a.p, g = a.idx[13];
    double gbest[3] = {pbest[3 * g], pbest[3 * g + 1], pbest[3 * g + 2]};
    for (Py_ssize_t k = 0; k < 3 * p; k++) {
        double vk = omega * v[k] + c1 * r1[k] * (pbest[k] - x[k]) + c2 * r2[k] * (gbest[k % 3] - x[k]);
        vk = np_clip(vk, -vmax, vmax);
        v[k] = vk;
        x[k] = np_clip(x[k] + vk, lo, hi);
    }
    long evals = 0;
    int order[6] = {0, 1, 2, 3, 4, 5};
    for (Py_ssize_t i = 0; i < p; i++) {
        int needed;
        double fit = fitness(&a.move, &a.chain, x + 3 * i, pfit[i], order, &needed);
        evals += needed;
        if (fit < pfit[i]) {
            pbest[3 * i] = x[3 * i];
            pbest[3 * i + 1] = x[3 * i + 1];
            pbest[3 * i + 2] = x[3 * i + 2];
            pfit[i] = fit;
        }
    }
    g = 0;
    for (Py_ssize_t i = 1; i < p && !isnan(pfit[g]); i++)
        if (pfit[i] < pfit[g] || isnan(pfit[i]))
            g = i;
    release(&a);
    return Py_BuildValue("(nl)", g, evals);
}

static PyMethodDef methods[] = {
    {"step", (PyCFunction)(void (*)(void))k_step, METH_FASTCALL,
     "step(move, chain, x, v, pbest, pfit, r, omega, c1, c2, vmax, lo, hi, g) -> (g, n): one swarm iteration."},
    {"peaks", (PyCFunction)(void (*)(void))k_peaks, METH_FASTCALL,
     "peaks(move, times, vmax, amax): poly353.joint_peaks into vmax and amax (P x 6)."},
    {"joint_scale", (PyCFunction)(void (*)(void))k_joint_scale, METH_FASTCALL,
     "joint_scale(move, times, out): poly353.joint_scale into out (P)."},
    {"tcp_peak", (PyCFunction)(void (*)(void))k_tcp_peak, METH_FASTCALL,
     "tcp_peak(move, chain, times, out): poly353.tcp_peak into out (P)."},
    {"grid_tcp_peak", (PyCFunction)(void (*)(void))k_grid_tcp_peak, METH_FASTCALL,
     "grid_tcp_peak(move, chain, times, rate) -> the max TCP speed on JointTrajectory.grid(rate)."},
    {"fitness", (PyCFunction)(void (*)(void))k_fitness, METH_FASTCALL,
     "fitness(move, chain, times, bound, out) -> n: pso._fitness_py into out (P); n TCP evaluations."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "_plan353c",
    .m_doc = "C kernel of the 3-5-3 joint scale, TCP peak and swarm fitness (see _plan353c.c).",
    .m_size = -1,
    .m_methods = methods,
};

PyMODINIT_FUNC PyInit__plan353c(void)
{
    PyObject *m = PyModule_Create(&module);
    if (m != NULL && PyModule_AddStringConstant(m, "SOURCE_SHA256", PLAN353C_SOURCE_SHA256) < 0)
        Py_CLEAR(m);
    return m;
}
