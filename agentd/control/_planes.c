/* The separating-plane rows of one tick, compiled: agentd.control.mpc.AgentController's
 * _fill_plane_rows for the usual case (every neighbour's plan in force known).
 *
 * The same arithmetic as the numpy code, operation for operation and in the same order,
 * so that the rows are bitwise the same (built with -ffp-contract=off: no fused
 * multiply-add). The numpy code stays the reference and the fallback where this module
 * is not built; tests/test_planes_kernel.py checks the two against each other. What the
 * rows mean, and why they keep a pair apart, is in docs/safety.md and the docstring of
 * _fill_plane_rows.
 *
 * One function, fill(): the arrays are float64 (slot_nbr int64), C-contiguous, passed
 * through the buffer protocol. Each buffer's length is checked against the sizes given
 * (a ValueError naming it otherwise); their shapes are those documented at fill().
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

/* numpy's maximum and minimum of two non-NaN doubles: the first when not strictly beaten */
static inline double np_max(double a, double b) { return (a >= b || isnan(a)) ? a : b; }
static inline double np_min(double a, double b) { return (a <= b || isnan(a)) ? a : b; }

/* numpy's add.reduce over a contiguous row of 1 <= n <= 128 doubles (measured against
 * numpy 2: tests/test_planes_kernel.py): a plain loop from -0.0 below 8 of them, else 8
 * partial sums combined as a tree, then the rest one by one */
static double np_sum(const double *a, Py_ssize_t n)
{
    double res;
    Py_ssize_t i;
    if (n < 8) {
        res = -0.0;
        for (i = 0; i < n; i++)
            res += a[i];
        return res;
    }
    double p[8];
    for (i = 0; i < 8; i++)
        p[i] = a[i];
    for (i = 8; i < n - (n % 8); i += 8) {
        p[0] += a[i + 0]; p[1] += a[i + 1]; p[2] += a[i + 2]; p[3] += a[i + 3];
        p[4] += a[i + 4]; p[5] += a[i + 5]; p[6] += a[i + 6]; p[7] += a[i + 7];
    }
    res = ((p[0] + p[1]) + (p[2] + p[3])) + ((p[4] + p[5]) + (p[6] + p[7]));
    for (; i < n; i++)
        res += a[i];
    return res;
}

/* the normal (nx, ny) turned counter-clockwise by the right-hand angle, or by less where
 * cos(angle) dist must stay >= need (_right_hand) */
static inline void right_hand(double rh_cos, double rh_sin, double nx, double ny, double dist, double need,
                              double *ox, double *oy)
{
    if (rh_sin == 0.0) {
        *ox = nx;
        *oy = ny;
        return;
    }
    double c = np_max(rh_cos, np_min(1.0, need / np_max(dist, 1e-9)));
    double s = sqrt(np_max(0.0, 1.0 - c * c));
    *ox = c * nx - s * ny;
    *oy = s * nx + c * ny;
}

typedef struct {
    Py_buffer b;
    int held;
} Buf;

static int get(PyObject *o, Buf *buf, int writable, Py_ssize_t want_bytes, const char *name)
{
    if (PyObject_GetBuffer(o, &buf->b, (writable ? PyBUF_WRITABLE : 0) | PyBUF_C_CONTIGUOUS) < 0)
        return -1;
    buf->held = 1;
    if (buf->b.len != want_bytes) {
        PyErr_Format(PyExc_ValueError, "_planes.fill: %s has %zd bytes, %zd expected", name, buf->b.len, want_bytes);
        return -1;
    }
    return 0;
}

/* fill(J, K, P, Hp, Hu, Pi, Pj, w, tie, same, dirs, posts, post_pi, post_w, dev, own, base,
 *      m_unit, m_norm, rh_cos, rh_sin, share, two_w0, restore_m, slack_weight,
 *      vals, lo, hi, short_scaled, below, slot_nbr, u_slack, q_slack) -> dropped
 *
 * Inputs (J neighbours in reach of the avoidance, K slots, P posts, horizon Hp, Hu inputs;
 * positions and widths in m, horizontal x, y of world ENU):
 *   Pi (J, Hp, 2)  this agent's side of each pair (its plan in force, or where it is)
 *   Pj (J, Hp, 2)  the neighbours' plans
 *   w (J,)         each pair's half-width; tie (J,) the side of a coincident pair (+-1)
 *   same (J,)      1 where the pair shares a moving formation's spare room (0: the midpoint)
 *   dirs (Hp, 2)   the moving reference's direction per step (all zero: no sharing)
 *   posts (P, 2), post_pi (Hp, 2), post_w (P,): the posts, this agent's side, their widths
 *   dev (Hp,)      how far one plan can move at each step (the reach)
 *   own (Hp, 2)    the shifted plan; base (Hp, 2) the free response
 *   m_unit (Hp, Hu), m_norm (Hp,): the rows' gradients and norms
 * Outputs, written in place: vals (K + P, Hp, 2 Hu + 1) the rows' values, lo and hi (the
 * rows' bounds), short_scaled and below ((K + P) Hp), slot_nbr (K, Hp), u_slack and
 * q_slack (K + P). */
static PyObject *fill(PyObject *self, PyObject *args)
{
    Py_ssize_t J, K, P, Hp, Hu;
    PyObject *o[27];
    double rh_cos, rh_sin, share, two_w0, restore_m, slack_weight;
    if (!PyArg_ParseTuple(args, "nnnnnOOOOOOOOOOOOOOddddddOOOOOOOO", &J, &K, &P, &Hp, &Hu,
                          &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &o[6], &o[7], &o[8], &o[9], &o[10], &o[11],
                          &o[12], &o[13], &rh_cos, &rh_sin, &share, &two_w0, &restore_m, &slack_weight,
                          &o[14], &o[15], &o[16], &o[17], &o[18], &o[19], &o[20], &o[21]))
        return NULL;
    if (J < 0 || K < 0 || P < 0 || Hp < 1 || Hp > 128 || Hu < 1) {
        PyErr_SetString(PyExc_ValueError, "_planes.fill: sizes out of range");
        return NULL;
    }
    const Py_ssize_t T = K + P, D8 = (Py_ssize_t)sizeof(double), W = 2 * Hu + 1;
    const Py_ssize_t sizes[22] = {J * Hp * 2, J * Hp * 2, J, J, J, Hp * 2, P * 2, Hp * 2, P, Hp, Hp * 2, Hp * 2,
                                  Hp * Hu, Hp, T * Hp * W, T * Hp, T * Hp, T * Hp, T * Hp, K * Hp, T, T};
    static const char *names[22] = {"Pi", "Pj", "w", "tie", "same", "dirs", "posts", "post_pi", "post_w", "dev",
                                    "own", "base", "m_unit", "m_norm", "vals", "lo", "hi", "short_scaled", "below",
                                    "slot_nbr", "u_slack", "q_slack"};
    Buf buf[22];
    memset(buf, 0, sizeof(buf));
    PyObject *result = NULL;
    double *scratch = NULL;
    for (int i = 0; i < 22; i++)
        if (get(o[i], &buf[i], i >= 14, sizes[i] * (i == 19 ? (Py_ssize_t)sizeof(int64_t) : D8), names[i]) < 0)
            goto done;
    {
        const double *Pi = buf[0].b.buf, *Pj = buf[1].b.buf, *w = buf[2].b.buf, *tie = buf[3].b.buf,
                     *same = buf[4].b.buf, *dirs = buf[5].b.buf, *posts = buf[6].b.buf, *post_pi = buf[7].b.buf,
                     *post_w = buf[8].b.buf, *dev = buf[9].b.buf, *own = buf[10].b.buf, *base = buf[11].b.buf,
                     *m_unit = buf[12].b.buf, *m_norm = buf[13].b.buf;
        double *vals = buf[14].b.buf, *lo_out = buf[15].b.buf, *hi_out = buf[16].b.buf,
               *ss_out = buf[17].b.buf, *below_out = buf[18].b.buf, *u_slack = buf[20].b.buf,
               *q_slack = buf[21].b.buf;
        int64_t *slot_nbr = buf[19].b.buf;
        int share_on = 0;
        for (Py_ssize_t i = 0; i < 2 * Hp; i++)
            if (dirs[i] != 0.0)
                share_on = 1;
        /* per (target, step): the plane's normal, a point of it, its half-width, on or off */
        scratch = PyMem_Malloc(sizeof(double) * (size_t)(T * Hp * 6 + J * Hp * 5 + Hp + 1));
        if (scratch == NULL) {
            PyErr_NoMemory();
            goto done;
        }
        double *Nx = scratch, *Ny = Nx + T * Hp, *Ox = Ny + T * Hp, *Oy = Ox + T * Hp, *Wt = Oy + T * Hp,
               *on = Wt + T * Hp;
        double *key = on + T * Hp, *nNx = key + J * Hp, *nNy = nNx + J * Hp, *nOx = nNy + J * Hp,
               *nOy = nOx + J * Hp, *coef = nOy + J * Hp;
        memset(Nx, 0, sizeof(double) * (size_t)(T * Hp * 6));
        Py_ssize_t dropped = 0;
        for (Py_ssize_t i = 0; i < K * Hp; i++)
            slot_nbr[i] = -1;
        if (J && K) {
            Py_ssize_t finite = 0, taken_n = 0, k_used = K < J ? K : J;
            for (Py_ssize_t j = 0; j < J; j++) {
                for (Py_ssize_t t = 0; t < Hp; t++) {
                    Py_ssize_t a = (j * Hp + t) * 2, q = j * Hp + t;
                    double dx = Pi[a] - Pj[a], dy = Pi[a + 1] - Pj[a + 1];
                    double dist = sqrt(dx * dx + dy * dy);
                    double reach = 2.0 * w[j] + 2.0 * dev[t];
                    key[q] = dist <= reach ? dist : INFINITY;
                    if (isfinite(key[q]))
                        finite++;
                    double nx, ny;
                    if (dist > 1e-9) {
                        double m = np_max(dist, 1e-9);
                        nx = dx / m;
                        ny = dy / m;
                    } else {
                        nx = tie[j];
                        ny = 0.0;
                    }
                    double Nxq, Nyq;
                    right_hand(rh_cos, rh_sin, nx, ny, dist, 2.0 * w[j], &Nxq, &Nyq);
                    nNx[q] = Nxq;
                    nNy[q] = Nyq;
                    double mx = 0.5 * (Pi[a] + Pj[a]), my = 0.5 * (Pi[a + 1] + Pj[a + 1]);
                    if (share_on) { /* _plane_origins: the agent behind takes a share of the spare room */
                        double room = np_max(0.0, (Nxq * (Pi[a] - Pj[a]) + Nyq * (Pi[a + 1] - Pj[a + 1])) - two_w0);
                        double sh = -share * (Nxq * dirs[2 * t] + Nyq * dirs[2 * t + 1]) * room * same[j];
                        mx = mx - sh * Nxq;
                        my = my - sh * Nyq;
                    }
                    nOx[q] = mx;
                    nOy[q] = my;
                }
            }
            /* per step, the k_used nearest in reach (a stable sort: ties keep the neighbours' order) */
            Py_ssize_t *ord = PyMem_Malloc(sizeof(Py_ssize_t) * (size_t)J);
            if (ord == NULL) {
                PyErr_NoMemory();
                goto done;
            }
            for (Py_ssize_t t = 0; t < Hp; t++) {
                for (Py_ssize_t j = 0; j < J; j++) {
                    Py_ssize_t i = j;
                    double kj = key[j * Hp + t];
                    while (i > 0 && key[ord[i - 1] * Hp + t] > kj) {
                        ord[i] = ord[i - 1];
                        i--;
                    }
                    ord[i] = j;
                }
                for (Py_ssize_t s = 0; s < k_used; s++) {
                    Py_ssize_t j = ord[s], q = j * Hp + t, r = s * Hp + t;
                    int taken = isfinite(key[q]) != 0;
                    taken_n += taken;
                    Nx[r] = nNx[q];
                    Ny[r] = nNy[q];
                    Ox[r] = nOx[q];
                    Oy[r] = nOy[q];
                    Wt[r] = w[j];
                    on[r] = taken ? 1.0 : 0.0;
                    slot_nbr[r] = taken ? (int64_t)j : -1;
                }
            }
            PyMem_Free(ord);
            dropped = k_used == J ? 0 : finite - taken_n;
        }
        for (Py_ssize_t p = 0; p < P; p++) { /* the posts: the plane tangent to the kept circle */
            for (Py_ssize_t t = 0; t < Hp; t++) {
                Py_ssize_t r = (K + p) * Hp + t;
                double dx = post_pi[2 * t] - posts[2 * p], dy = post_pi[2 * t + 1] - posts[2 * p + 1];
                double dist = sqrt(dx * dx + dy * dy), nx, ny;
                if (dist > 1e-9) {
                    double m = np_max(dist, 1e-9);
                    nx = dx / m;
                    ny = dy / m;
                } else {
                    nx = 1.0;
                    ny = 0.0;
                }
                right_hand(rh_cos, rh_sin, nx, ny, dist, post_w[p], &Nx[r], &Ny[r]);
                Ox[r] = posts[2 * p];
                Oy[r] = posts[2 * p + 1];
                Wt[r] = post_w[p];
                on[r] = dist <= post_w[p] + dev[t] ? 1.0 : 0.0;
            }
        }
        /* the rows: what the shifted plan keeps, the width asked, the bounds, one slack per target */
        for (Py_ssize_t s = 0; s < T; s++) {
            double S = 0.0;
            for (Py_ssize_t t = 0; t < Hp; t++) {
                Py_ssize_t r = s * Hp + t;
                double nx = Nx[r] * on[r], ny = Ny[r] * on[r];
                double kept = nx * (own[2 * t] - Ox[r]) + ny * (own[2 * t + 1] - Oy[r]);
                double ask = np_min(Wt[r], np_max(kept, 0.0) + restore_m);
                double inv = 1.0 / m_norm[t];
                double ss = np_max(0.0, ask - kept) * on[r] * inv;
                double lo = (nx * (Ox[r] - base[2 * t]) + ny * (Oy[r] - base[2 * t + 1])) + ask;
                double *v = vals + r * W;
                for (Py_ssize_t h = 0; h < Hu; h++) {
                    v[2 * h] = m_unit[t * Hu + h] * nx;
                    v[2 * h + 1] = m_unit[t * Hu + h] * ny;
                }
                lo_out[r] = on[r] != 0.0 ? lo * inv : -INFINITY;
                hi_out[r] = INFINITY;
                ss_out[r] = ss;
                below_out[r] = (Wt[r] - ask) * on[r];
                S = (t == 0 || ss > S) ? ss : S; /* the row's largest (every value >= 0) */
            }
            int has = S > 0.0;
            for (Py_ssize_t t = 0; t < Hp; t++) {
                Py_ssize_t r = s * Hp + t;
                coef[t] = has ? ss_out[r] / S : 0.0;
                vals[r * W + 2 * Hu] = coef[t];
            }
            u_slack[s] = S;
            q_slack[s] = slack_weight * np_sum(coef, Hp);
        }
        result = PyLong_FromSsize_t(dropped);
    }
done:
    PyMem_Free(scratch);
    for (int i = 0; i < 22; i++)
        if (buf[i].held)
            PyBuffer_Release(&buf[i].b);
    return result;
}

static PyMethodDef methods[] = {
    {"fill", fill, METH_VARARGS, "The separating-plane rows of one tick (see agentd/control/mpc.py, _fill_plane_rows)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_planes", "The plane rows of a tick, compiled.", -1, methods};

PyMODINIT_FUNC PyInit__planes(void) { return PyModule_Create(&module); }
