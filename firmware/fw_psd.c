/* One PSD channel in integers (firmware_model/psd.py, psd_step_fixed) and the projection /
 * redistribution of projection.py, operation for operation.
 *
 * Scaling and overflow (psd.py's table): e, e - e_prev Q31.0 (saturated on entry); products 64 bit
 * (Q7.24 x Q31.0 -> Q39.24, Q0.31 x Q31.0 -> Q31.31, Q0.31 x Q15.16 -> Q15.47) brought to Q15.16 by a
 * right shift that rounds half away from zero; P, S, D states Q15.16 (saturated to int32, counted);
 * the Sum kept within +-U (conditional integration); u per-mille, +-U or the Q15.16 sum rounded once.
 */
#include <math.h>

#include "fw_internal.h"
#include "fw_math.h"

#define I32_MIN (-2147483647LL - 1)
#define I32_MAX 2147483647LL
#define SH_A 31
#define SH_U 16

static int64_t sat32(int64_t v, uint32_t *saturations)
{
    if (v > I32_MAX) {
        ++*saturations;
        return I32_MAX;
    }
    if (v < I32_MIN) {
        ++*saturations;
        return I32_MIN;
    }
    return v;
}

/* value / 2^sh rounded to nearest, ties away from zero (fixed_point.shift_right_round) */
static int64_t shift_round(int64_t x, int32_t sh, int64_t h)
{
    return x >= 0 ? (x + h) >> sh : -((h - x) >> sh);
}

int32_t fw_psd_step(const fw_psd_coef_t *c, fw_psd_state_t *s, int64_t error, uint32_t *saturations)
{
    const int64_t h_a = (int64_t)1 << (SH_A - 1), h_u = (int64_t)1 << (SH_U - 1);
    int64_t e = error, de, p, d, db, inc, lim, sc, s_cand, v, acc;
    int32_t u;
    if (e > I32_MAX || e < I32_MIN) {
        e = sat32(e, saturations);
    }
    de = e - s->prev_error;
    if (de > I32_MAX || de < I32_MIN) {
        de = sat32(de, saturations);
    }
    /* P: Q7.24 x Q31.0 -> Q15.16 */
    p = shift_round((int64_t)c->kp * e, c->sh_p, c->h_p);
    if (p > I32_MAX || p < I32_MIN) {
        p = sat32(p, saturations);
    }
    /* D: a d (Q0.31 x Q15.16 -> Q15.16) + b de (Q7.24 x Q31.0 -> Q15.16) */
    d = shift_round((int64_t)c->kd_a * s->d_state, SH_A, h_a);
    db = shift_round((int64_t)c->kd_b * de, c->sh_b, c->h_b);
    if (db > I32_MAX || db < I32_MIN) {
        db = sat32(db, saturations);
    }
    d += db;
    if (d > I32_MAX || d < I32_MIN) {
        d = sat32(d, saturations);
    }
    /* S: Q0.31 x Q31.0 -> Q15.16, conditional integration, clamped to +-U */
    inc = shift_round((int64_t)c->ki_ts * e, c->sh_i, c->h_i);
    if (inc > I32_MAX || inc < I32_MIN) {
        inc = sat32(inc, saturations);
    }
    lim = c->limit_raw;
    sc = s->s_channel;
    s_cand = sc + inc;
    v = p + s_cand + d;
    if (!((v > lim && e > 0) || (v < -lim && e < 0))) {
        sc = s_cand;
    }
    if (sc > lim) {
        sc = lim;
        ++*saturations;
    } else if (sc < -lim) {
        sc = -lim;
        ++*saturations;
    }
    /* u: the Q15.16 sum, +-U or rounded to integer per-mille */
    acc = p + sc + d;
    if (acc > lim) {
        u = c->limit;
        ++*saturations;
    } else if (acc < -lim) {
        u = -c->limit;
        ++*saturations;
    } else {
        u = (int32_t)shift_round(acc, SH_U, h_u);
    }
    s->s_channel = sc;
    s->d_state = d;
    s->prev_error = e;
    return u;
}

double fw_psd_s_to_nm(const fw_psd_coef_t *c, int64_t s_raw)
{
    return ldexp((double)s_raw, -16) * c->nm_per_unit;
}

/* N.m -> Q15.16: round half away from zero, saturated to int32 (fixed_point.QFormat.from_float) */
int64_t fw_psd_s_from_nm(const fw_psd_coef_t *c, double nm, uint32_t *saturations)
{
    double x = nm / c->nm_per_unit, y, whole;
    int64_t raw;
    if (x != x) {
        return 0; /* no fixed-point value (the model refuses it) */
    }
    y = ldexp(fabs(x), 16);
    if (!(y < 4294967296.0)) { /* far beyond the word, +inf included: saturates (and counts) */
        raw = (int64_t)1 << 33;
    } else {
        whole = floor(y);
        raw = (int64_t)whole + (y - whole >= 0.5 ? 1 : 0);
    }
    if (x < 0) {
        raw = -raw;
    }
    return sat32(raw, saturations);
}

/* ---------------------------------------------------------------- projection.py */

/* (R1^T R1)^-1 (b1, b2) by Cramer's rule, every intermediate rounded to float32 */
static void normal_solve_f32(const fw_r1_t *r1, double b1, double b2, double *f1, double *f2)
{
    double a11 = 0.0, a12 = 0.0, a22 = 0.0, d1, d2, det, w, x, y, z, e1, e2;
    int i;
    for (i = 0; i < FW_DRIVES; i++) {
        double p11 = fw_f32(r1->row[i][0] * r1->row[i][0]);
        double p12 = fw_f32(r1->row[i][0] * r1->row[i][1]);
        double p22 = fw_f32(r1->row[i][1] * r1->row[i][1]);
        a11 = fw_f32(a11 + p11);
        a12 = fw_f32(a12 + p12);
        a22 = fw_f32(a22 + p22);
    }
    d1 = fw_f32(a11 * a22);
    d2 = fw_f32(a12 * a12);
    det = fw_f32(d1 - d2);
    w = fw_f32(a22 * b1);
    x = fw_f32(a12 * b2);
    y = fw_f32(a11 * b2);
    z = fw_f32(a12 * b1);
    e1 = fw_f32(w - x);
    e2 = fw_f32(y - z);
    *f1 = fw_f32(e1 / det);
    *f2 = fw_f32(e2 / det);
}

static void combine_f32(const fw_r1_t *r1, double f1, double f2, double *out)
{
    int i;
    for (i = 0; i < FW_DRIVES; i++) {
        double p0 = fw_f32(r1->row[i][0] * f1), p1 = fw_f32(r1->row[i][1] * f2);
        out[i] = fw_f32(p0 + p1);
    }
}

void fw_project_f32(const fw_r1_t *r1, const double *u, double *out)
{
    double b1 = 0.0, b2 = 0.0, f1, f2;
    int i;
    for (i = 0; i < FW_DRIVES; i++) {
        double p1 = fw_f32(r1->row[i][0] * u[i]), p2 = fw_f32(r1->row[i][1] * u[i]);
        b1 = fw_f32(b1 + p1);
        b2 = fw_f32(b2 + p2);
    }
    normal_solve_f32(r1, b1, b2, &f1, &f2);
    combine_f32(r1, f1, f2, out);
}

void fw_redistribute_f32(const fw_r1_t *r1, const double *force, double *out)
{
    double f1, f2;
    normal_solve_f32(r1, force[0], force[1], &f1, &f2);
    combine_f32(r1, f1, f2, out);
}

void fw_unproductive_f64(const fw_r1_t *r1, const double *u, double *out)
{
    double b1 = 0.0, b2 = 0.0, a11 = 0.0, a12 = 0.0, a22 = 0.0, det, f1, f2;
    int i;
    for (i = 0; i < FW_DRIVES; i++) {
        b1 = b1 + r1->row[i][0] * u[i];
        b2 = b2 + r1->row[i][1] * u[i];
    }
    for (i = 0; i < FW_DRIVES; i++) {
        a11 = a11 + r1->row[i][0] * r1->row[i][0];
        a12 = a12 + r1->row[i][0] * r1->row[i][1];
        a22 = a22 + r1->row[i][1] * r1->row[i][1];
    }
    det = a11 * a22 - a12 * a12;
    f1 = (a22 * b1 - a12 * b2) / det;
    f2 = (a11 * b2 - a12 * b1) / det;
    for (i = 0; i < FW_DRIVES; i++) {
        out[i] = u[i] - (r1->row[i][0] * f1 + r1->row[i][1] * f2);
    }
}
