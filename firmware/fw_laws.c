/* The three control laws - firmware_model/laws/decentralized.py (PSD per drive + eq. 11),
 * centralized.py (Cartesian PSD + eq. 18) and gpc.py (unconstrained GPC with the friction
 * feedforward, GPCLaw's soft start), operation for operation. */
#include <math.h>

#include "fw_internal.h"
#include "fw_math.h"

/* ---------------------------------------------------------------- reference */

/* The reference tool position of period k: what the laws track (as Reference.sample / preview) */
void fw_reference(const fw_state_t *st, uint32_t k, double *x, double *y)
{
    const fw_config_t *cfg = st->cfg;
    uint32_t j = k;
    if (cfg->ref_end != 0 && j > cfg->ref_end - 1) {
        j = cfg->ref_end - 1; /* past the end: the last sample held */
    }
    j %= cfg->ref_samples; /* laps */
    *x = st->ref_xy[2 * j];
    *y = st->ref_xy[2 * j + 1];
}

void fw_law_reset(fw_state_t *st)
{
    int i;
    for (i = 0; i < FW_DRIVES; i++) {
        st->psd[i].s_channel = 0;
        st->psd[i].prev_error = 0;
        st->psd[i].d_state = 0;
        st->gpc_ff_prev[i] = 0.0f;
    }
    st->law_first = 1;
    st->gpc_has_offset = 0;
    st->gpc_offset[0] = st->gpc_offset[1] = 0.0;
}

static int decentralized(fw_state_t *st, const fw_law_input_t *in, fw_output_t *out, fw_workspace_t *err)
{
    const fw_config_t *cfg = st->cfg;
    const fw_psd_coef_t *coef = &cfg->psd[0];
    fw_pose_t desired;
    double q_des[FW_DRIVES], s[FW_DRIVES], productive[FW_DRIVES], removed_sq = 0.0;
    fw_r1_t r1;
    int i, first = (int)st->law_first;
    int rc = fw_inverse(&cfg->mech, out->x_des[0], out->x_des[1], &desired, q_des, err);
    if (rc != FW_WS_OK) {
        return rc;
    }
    st->law_first = 0;
    for (i = 0; i < FW_DRIVES; i++) {
        /* count against count, as the encoder: floor(q / increment) */
        int64_t error = (int64_t)floor(q_des[i] / cfg->rad_per_increment) - (int64_t)in->q_inc[i];
        int32_t u;
        if (first) { /* bumpless start: no derivative kick from a zero previous error */
            st->psd[i].prev_error = error;
        }
        u = fw_psd_step(coef, &st->psd[i], error, &st->saturations);
        out->torque[i] = u * cfg->nm_per_permille;
    }
    /* eq. (11) on the S-channels, A = R1^T of the nominal model at the measured configuration */
    for (i = 0; i < FW_DRIVES; i++) {
        s[i] = fw_psd_s_to_nm(coef, st->psd[i].s_channel);
    }
    fw_r1(&cfg->mech, in->pose, &r1);
    fw_project_f32(&r1, s, productive);
    for (i = 0; i < FW_DRIVES; i++) {
        removed_sq += (s[i] - productive[i]) * (s[i] - productive[i]);
    }
    if (cfg->projection) {
        for (i = 0; i < FW_DRIVES; i++) {
            st->psd[i].s_channel = fw_psd_s_from_nm(coef, productive[i], &st->saturations);
        }
    }
    for (i = 0; i < FW_DRIVES; i++) {
        out->s_channel[i] = s[i];
    }
    out->s_unproductive = sqrt(removed_sq);
    return FW_WS_OK;
}

static void centralized(fw_state_t *st, const fw_law_input_t *in, fw_output_t *out)
{
    const fw_config_t *cfg = st->cfg;
    double errors[2], force[2], force_s[2], removed[FW_DRIVES], removed_sq = 0.0;
    fw_r1_t r1;
    int j, first = (int)st->law_first;
    errors[0] = out->x_des[0] - in->x_meas[0];
    errors[1] = out->x_des[1] - in->x_meas[1];
    st->law_first = 0;
    for (j = 0; j < 2; j++) {
        int64_t counts = (int64_t)nearbyint(errors[j] / cfg->position_lsb);
        int32_t u;
        if (first) {
            st->psd[j].prev_error = counts;
        }
        u = fw_psd_step(&cfg->psd[j], &st->psd[j], counts, &st->saturations);
        force[j] = u * cfg->force_lsb;
        force_s[j] = fw_psd_s_to_nm(&cfg->psd[j], st->psd[j].s_channel);
    }
    fw_r1(&cfg->mech, in->pose, &r1);
    fw_redistribute_f32(&r1, force, out->torque);
    fw_redistribute_f32(&r1, force_s, out->s_channel);
    fw_unproductive_f64(&r1, out->s_channel, removed);
    for (j = 0; j < FW_DRIVES; j++) {
        removed_sq += removed[j] * removed[j];
    }
    out->s_unproductive = sqrt(removed_sq);
}

/* share of the start offset still in the reference at period k (1 -> 0, smoothstep) */
static double blend(uint32_t k, uint32_t m)
{
    double u;
    if (m == 0 || k >= m) {
        return 0.0;
    }
    u = (double)k / (double)m;
    return 1.0 - u * u * (3.0 - 2.0 * u);
}

static int gpc(fw_state_t *st, const fw_law_input_t *in, fw_output_t *out, fw_workspace_t *err)
{
    const fw_config_t *cfg = st->cfg;
    uint32_t n = cfg->gpc.horizon, j;
    double w[FW_GPC_MAX_HORIZON + 1][2];
    for (j = 0; j <= n; j++) {
        fw_reference(st, in->k + 1 + j, &w[j][0], &w[j][1]);
    }
    if (!st->gpc_has_offset) {
        st->gpc_offset[0] = in->x_est[0] - out->x_des[0];
        st->gpc_offset[1] = in->x_est[1] - out->x_des[1];
        st->gpc_has_offset = 1;
    }
    if (in->k < cfg->gpc.soft_start_periods) {
        for (j = 0; j <= n; j++) {
            double share = blend(in->k + 1 + j, cfg->gpc.soft_start_periods);
            w[j][0] = w[j][0] + share * st->gpc_offset[0];
            w[j][1] = w[j][1] + share * st->gpc_offset[1];
        }
    }
    return fw_gpc_step(st, in->x_est, in->u_prev, (const double(*)[2])w, in->accel_bias, out->torque, err);
}

int fw_law_step(fw_state_t *st, const fw_law_input_t *in, fw_output_t *out, fw_workspace_t *err)
{
    int i;
    fw_reference(st, in->k, &out->x_des[0], &out->x_des[1]);
    for (i = 0; i < FW_DRIVES; i++) {
        out->s_channel[i] = 0.0;
    }
    out->s_unproductive = 0.0;
    switch (st->cfg->law) {
    case FW_LAW_DECENTRALIZED:
        return decentralized(st, in, out, err);
    case FW_LAW_CENTRALIZED:
        centralized(st, in, out);
        return FW_WS_OK;
    default:
        return gpc(st, in, out, err);
    }
}

/* ---------------------------------------------------------------- the GPC (laws/gpc.py, float32) */

/* (cos, sin) of the rotation that diagonalises [[g00, g01], [g01, g11]] (GPC._eigenvector) */
static void eigenvector(float half_diff, float g01, float rad, float *cs, float *sn)
{
    const float half = 0.5f;
    if (rad == 0.0f) {
        *cs = 1.0f;
        *sn = 0.0f;
    } else if (half_diff >= 0.0f) {
        *cs = sqrtf((1.0f + half_diff / rad) * half);
        *sn = g01 / rad * half / *cs;
    } else {
        float s = sqrtf((1.0f - half_diff / rad) * half);
        if (g01 < 0.0f) {
            s = -s;
        }
        *sn = s;
        *cs = g01 / rad * half / s;
    }
}

int fw_gpc_step(fw_state_t *st, const double *x_est, const double *u_prev, const double (*w)[2],
                const double *accel_bias, double *torque, fw_workspace_t *err)
{
    const fw_config_t *cfg = st->cfg;
    const fw_gpc_t *g = &cfg->gpc;
    const uint32_t n = g->horizon;
    double mr[3], nn[2], r1d[FW_DRIVES][2];
    float a, b, c, det, ia, ib, ic, bc0[FW_DRIVES], bc1[FW_DRIVES], r1[FW_DRIVES][2], d0, d1;
    float ff[FW_DRIVES], a0, a1, x0, y0, vx, vy, x1[2], v1[2];
    float g00, g01, g11, half_sum, half_diff, rad, sig2[2], cs, sn, yt0[FW_DRIVES], yt1[FW_DRIVES];
    float gg[FW_GPC_MAX_HORIZON][2], h[FW_GPC_MAX_HORIZON][2], buf[FW_GPC_MAX_HORIZON][4], hb[2][4];
    float e00, e01, e10, e11, c0, c1, v;
    uint32_t i, l, r, jj;
    int rc;
    /* linearise at the estimate: B_c = Mr^-1 R1^T, d = -Mr^-1 n (+ the acceleration bias) */
    rc = fw_model_terms(&cfg->mech, x_est[0], x_est[1], x_est[2], x_est[3], mr, nn, r1d, err);
    if (rc != FW_WS_OK) {
        return rc;
    }
    a = (float)mr[0];
    b = (float)mr[1];
    c = (float)mr[2];
    det = a * c - b * b;
    ia = c / det;
    ib = -b / det;
    ic = a / det;
    for (i = 0; i < FW_DRIVES; i++) {
        float ra = (float)r1d[i][0], rb = (float)r1d[i][1];
        r1[i][0] = ra;
        r1[i][1] = rb;
        bc0[i] = ia * ra + ib * rb;
        bc1[i] = ib * ra + ic * rb;
    }
    {
        float sn1 = (float)nn[0], sn2 = (float)nn[1];
        d0 = -(ia * sn1 + ib * sn2);
        d1 = -(ib * sn1 + ic * sn2);
    }
    d0 += (float)accel_bias[0];
    d1 += (float)accel_bias[1];
    /* the friction feedforward along the reference: the desired mean tool velocities over the period
     * u_k acts in and the next, in double as the trajectory is stored, rounded where they meet R1 */
    if (g->friction) {
        double inv_ts = g->period_inverse;
        double vax = (w[1][0] - w[0][0]) * inv_ts, vay = (w[1][1] - w[0][1]) * inv_ts, vbx, vby;
        double v0x, v0y, v1x, v1y;
        if (n >= 2) {
            vbx = (w[2][0] - w[1][0]) * inv_ts;
            vby = (w[2][1] - w[1][1]) * inv_ts;
        } else {
            vbx = vax;
            vby = vay;
        }
        v0x = 1.5 * vax - 0.5 * vbx;
        v0y = 1.5 * vay - 0.5 * vby;
        v1x = 0.5 * (vax + vbx);
        v1y = 0.5 * (vay + vby);
        for (i = 0; i < FW_DRIVES; i++) {
            float ra = r1[i][0], rb = r1[i][1];
            ff[i] = fw_friction_mean(&cfg->friction, ra * (float)v0x + rb * (float)v0y,
                                     ra * (float)v1x + rb * (float)v1y);
        }
    }
    /* X(k+1) = A X(k) + B u_{k-1} + e: the period the command in flight decides */
    a0 = d0;
    a1 = d1;
    for (i = 0; i < FW_DRIVES; i++) {
        float su = g->friction ? (float)u_prev[i] - st->gpc_ff_prev[i] : (float)u_prev[i];
        a0 += bc0[i] * su;
        a1 += bc1[i] * su;
    }
    if (g->friction) {
        for (i = 0; i < FW_DRIVES; i++) {
            st->gpc_ff_prev[i] = ff[i];
        }
    }
    x0 = (float)x_est[0];
    y0 = (float)x_est[1];
    vx = (float)x_est[2];
    vy = (float)x_est[3];
    x1[0] = x0 + g->ts * vx + g->half_ts2 * a0;
    x1[1] = y0 + g->ts * vy + g->half_ts2 * a1;
    v1[0] = vx + g->ts * a0;
    v1[1] = vy + g->ts * a1;
    /* B_c = Y diag(sigma) Z^T from the 2 x 2 B_c B_c^T */
    g00 = bc0[0] * bc0[0] + bc0[1] * bc0[1] + bc0[2] * bc0[2] + bc0[3] * bc0[3];
    g01 = bc0[0] * bc1[0] + bc0[1] * bc1[1] + bc0[2] * bc1[2] + bc0[3] * bc1[3];
    g11 = bc1[0] * bc1[0] + bc1[1] * bc1[1] + bc1[2] * bc1[2] + bc1[3] * bc1[3];
    half_sum = (g00 + g11) * 0.5f;
    half_diff = (g00 - g11) * 0.5f;
    rad = sqrtf(half_diff * half_diff + g01 * g01);
    sig2[0] = half_sum + rad;
    v = half_sum - rad;
    sig2[1] = 0.0f > v ? 0.0f : v;
    eigenvector(half_diff, g01, rad, &cs, &sn);
    for (i = 0; i < FW_DRIVES; i++) {
        yt0[i] = cs * bc0[i] + sn * bc1[i];
        yt1[i] = cs * bc1[i] - sn * bc0[i];
    }
    /* first row only: u_k = c0 (Y^T B_c)_0 + c1 (Y^T B_c)_1; the products summed over their inner
     * index in order (the model's np.add.accumulate) */
    for (r = 0; r < n; r++) {
        buf[r][0] = (float)w[r + 1][0] - x1[0];
        buf[r][1] = (float)w[r + 1][1] - x1[1];
        buf[r][2] = g->free_basis[2 * r];
        buf[r][3] = g->free_basis[2 * r + 1];
        for (jj = 0; jj < 2; jj++) {
            gg[r][jj] = g->q0s[r] / (g->sv2[r] * sig2[jj] + g->lam);
        }
    }
    for (r = 0; r < n; r++) {
        for (jj = 0; jj < 2; jj++) {
            float acc = g->p[r * n] * gg[0][jj];
            for (l = 1; l < n; l++) {
                acc = acc + g->p[r * n + l] * gg[l][jj];
            }
            h[r][jj] = acc;
        }
    }
    for (jj = 0; jj < 2; jj++) {
        for (i = 0; i < 4; i++) {
            float acc = h[0][jj] * buf[0][i];
            for (r = 1; r < n; r++) {
                acc = acc + h[r][jj] * buf[r][i];
            }
            hb[jj][i] = acc;
        }
    }
    e00 = hb[0][0] - hb[0][2] * v1[0] - hb[0][3] * d0;
    e01 = hb[0][1] - hb[0][2] * v1[1] - hb[0][3] * d1;
    e10 = hb[1][0] - hb[1][2] * v1[0] - hb[1][3] * d0;
    e11 = hb[1][1] - hb[1][2] * v1[1] - hb[1][3] * d1;
    c0 = e00 * cs + e01 * sn;
    c1 = e11 * cs - e10 * sn;
    for (i = 0; i < FW_DRIVES; i++) {
        float u = g->friction ? c0 * yt0[i] + c1 * yt1[i] + ff[i] : c0 * yt0[i] + c1 * yt1[i];
        torque[i] = (double)u;
    }
    return FW_WS_OK;
}
