/* The model-based tool-state estimator and the friction's mean over a period, in single precision -
 * firmware_model/estimator.py and friction.py (the float32 paths), operation for operation. The model
 * quantities (Mr, n, R1) come from the shared kinematics in double and are rounded on entry. */
#include <math.h>

#include "fw_internal.h"
#include "fw_math.h"

float fw_friction_mean(const fw_friction_t *f, float w0, float w1)
{
    float viscous = f->half_viscous * (w0 + w1);
    float z0, z1, dz, a0, a1, l0, l1;
    if (w0 >= f->sat_rate && w1 >= f->sat_rate) {
        return viscous + f->coulomb;
    }
    if (w0 <= -f->sat_rate && w1 <= -f->sat_rate) {
        return viscous - f->coulomb;
    }
    z0 = w0 * f->inv_band;
    z1 = w1 * f->inv_band;
    dz = z1 - z0;
    if (fabsf(dz) < f->narrow) {
        return viscous + f->coulomb * fw_tanhf(0.5f * (z0 + z1));
    }
    a0 = fabsf(z0);
    a1 = fabsf(z1);
    l0 = a0 + fw_log1pf(fw_expf(-2.0f * a0));
    l1 = a1 + fw_log1pf(fw_expf(-2.0f * a1));
    return viscous + f->coulomb * (l1 - l0) / dz;
}

void fw_estimator_reset(fw_estimator_state_t *e, double x0, double y0)
{
    int i;
    e->x = (float)x0;
    e->y = (float)y0;
    e->vx = 0.0f;
    e->vy = 0.0f;
    e->bias[0] = e->bias[1] = 0.0f;
    e->residual[0] = e->residual[1] = 0.0f;
    for (i = 0; i < FW_DRIVES; i++) {
        e->last_friction[i] = 0.0f;
    }
    e->friction_force[0] = e->friction_force[1] = 0.0f;
    e->k = 0;
}

/* (R1^T tau - n) as (f1, f2), Mr as (a, b, c), det = ac - b^2, the rows of R1, at the estimate */
typedef struct {
    float f1, f2, a, b, c, det;
    float r1[FW_DRIVES][2];
} model_forces_t;

static int model_forces(const fw_config_t *cfg, const fw_estimator_state_t *e, const double *tau,
                        model_forces_t *mf, fw_workspace_t *err)
{
    double mr[3], n[2], r1[FW_DRIVES][2];
    int i, rc = fw_model_terms(&cfg->mech, (double)e->x, (double)e->y, (double)e->vx, (double)e->vy, mr, n,
                               r1, err);
    if (rc != FW_WS_OK) {
        return rc;
    }
    mf->f1 = -(float)n[0];
    mf->f2 = -(float)n[1];
    for (i = 0; i < FW_DRIVES; i++) {
        float ra = (float)r1[i][0], rb = (float)r1[i][1], st = (float)tau[i];
        mf->f1 += ra * st;
        mf->f2 += rb * st;
        mf->r1[i][0] = ra;
        mf->r1[i][1] = rb;
    }
    mf->a = (float)mr[0];
    mf->b = (float)mr[1];
    mf->c = (float)mr[2];
    mf->det = mf->a * mf->c - mf->b * mf->b;
    return FW_WS_OK;
}

/* the a-priori state one period on under tau held (less the modelled friction when configured) */
static int predict(const fw_config_t *cfg, fw_estimator_state_t *e, const double *tau, float out[4],
                   fw_workspace_t *err)
{
    const fw_estimator_t *p = &cfg->estimator;
    model_forces_t mf;
    float ts = p->ts, h2 = p->half_ts2, ax, ay;
    int rc = model_forces(cfg, e, tau, &mf, err);
    if (rc != FW_WS_OK) {
        return rc;
    }
    if (!p->friction) {
        ax = (mf.c * mf.f1 - mf.b * mf.f2) / mf.det;
        ay = (mf.a * mf.f2 - mf.b * mf.f1) / mf.det;
        ax += e->bias[0];
        ay += e->bias[1];
    } else {
        float ia = mf.c / mf.det, ib = -mf.b / mf.det, ic = mf.a / mf.det;
        float bx = e->bias[0], by = e->bias[1];
        float g1 = e->friction_force[0], g2 = e->friction_force[1];
        float h1 = mf.f1 - g1, hh2 = mf.f2 - g2;
        float v1x = e->vx + ts * (ia * h1 + ib * hh2 + bx); /* predictor with last period's friction */
        float v1y = e->vy + ts * (ib * h1 + ic * hh2 + by);
        int i;
        g1 = 0.0f;
        g2 = 0.0f;
        for (i = 0; i < FW_DRIVES; i++) {
            float ra = mf.r1[i][0], rb = mf.r1[i][1];
            float tf = fw_friction_mean(&cfg->friction, ra * e->vx + rb * e->vy, ra * v1x + rb * v1y);
            g1 += ra * tf;
            g2 += rb * tf;
            e->last_friction[i] = tf;
        }
        e->friction_force[0] = g1;
        e->friction_force[1] = g2;
        h1 = mf.f1 - g1;
        hh2 = mf.f2 - g2;
        ax = ia * h1 + ib * hh2 + bx;
        ay = ib * h1 + ic * hh2 + by;
    }
    out[0] = e->x + ts * e->vx + h2 * ax;
    out[1] = e->y + ts * e->vy + h2 * ay;
    out[2] = e->vx + ts * ax;
    out[3] = e->vy + ts * ay;
    return FW_WS_OK;
}

static void state_of(const fw_estimator_state_t *e, double x_est[4])
{
    x_est[0] = (double)e->x;
    x_est[1] = (double)e->y;
    x_est[2] = (double)e->vx;
    x_est[3] = (double)e->vy;
}

int fw_estimator_update(const fw_config_t *cfg, fw_estimator_state_t *e, const double *x_meas,
                        const double *tau, double x_est[4], fw_workspace_t *err)
{
    const fw_estimator_t *p = &cfg->estimator;
    float pr[4], rx, ry;
    int rc = predict(cfg, e, tau, pr, err);
    if (rc != FW_WS_OK) {
        return rc;
    }
    rx = (float)x_meas[0] - pr[0];
    ry = (float)x_meas[1] - pr[1];
    e->x = pr[0] + p->kx * rx;
    e->y = pr[1] + p->kx * ry;
    e->vx = pr[2] + p->kv * rx;
    e->vy = pr[3] + p->kv * ry;
    if (p->kb != 0.0f) {
        e->bias[0] = e->bias[0] + p->kb * rx;
        e->bias[1] = e->bias[1] + p->kb * ry;
    }
    e->residual[0] = rx;
    e->residual[1] = ry;
    e->k++;
    state_of(e, x_est);
    return FW_WS_OK;
}

int fw_estimator_propagate(const fw_config_t *cfg, fw_estimator_state_t *e, const double *tau,
                           double x_est[4], fw_workspace_t *err)
{
    float pr[4];
    int rc = predict(cfg, e, tau, pr, err);
    if (rc != FW_WS_OK) {
        return rc;
    }
    e->x = pr[0];
    e->y = pr[1];
    e->vx = pr[2];
    e->vy = pr[3];
    state_of(e, x_est);
    return FW_WS_OK;
}
