/* Kinematics and the ODE (2) terms of the four-arm mechanism, in double - firmware_model/mechanism.py
 * (forward, inverse without angles, r1, _reduced_terms), operation for operation. */
#include <math.h>

#include "fw_internal.h"
#include "fw_math.h"

void fw_forward(const fw_mechanism_t *m, const double *q1, double gx, double gy, fw_forward_t *out)
{
    double ex[FW_DRIVES], ey[FW_DRIVES];
    double x = gx, y = gy;
    const double tol = 1e-13;
    int i, it = 0;
    for (i = 0; i < FW_DRIVES; i++) {
        double s, c;
        fw_sincos(q1[i], &s, &c);
        ex[i] = m->bx[i] + m->l1[i] * c;
        ey[i] = m->by[i] + m->l1[i] * s;
    }
    for (it = 1; it <= 30; it++) {
        double a11 = 0.0, a12 = 0.0, a22 = 0.0, g1 = 0.0, g2 = 0.0, det, sx, sy;
        for (i = 0; i < FW_DRIVES; i++) {
            double dx = x - ex[i], dy = y - ey[i];
            double d = sqrt(dx * dx + dy * dy);
            double ux = dx / d, uy = dy / d;
            double r = d - m->l2[i];
            a11 += ux * ux;
            a12 += ux * uy;
            a22 += uy * uy;
            g1 += ux * r;
            g2 += uy * r;
        }
        det = a11 * a22 - a12 * a12;
        sx = (a22 * g1 - a12 * g2) / det;
        sy = (a11 * g2 - a12 * g1) / det;
        x -= sx;
        y -= sy;
        if (sx * sx + sy * sy < tol * tol) {
            break;
        }
    }
    if (it > 30) {
        it = 30; /* the count of a loop that ran out, as the model reports it */
    }
    out->x = x;
    out->y = y;
    out->iterations = it;
    for (i = 0; i < FW_DRIVES; i++) {
        double dx = x - ex[i], dy = y - ey[i];
        out->residual[i] = sqrt(dx * dx + dy * dy) - m->l2[i];
    }
}

int fw_inverse(const fw_mechanism_t *m, double x, double y, fw_pose_t *pose, double *q1, fw_workspace_t *err)
{
    int i;
    pose->x = x;
    pose->y = y;
    for (i = 0; i < FW_DRIVES; i++) {
        double bx = m->bx[i], by = m->by[i], l1 = m->l1[i], l2 = m->l2[i];
        double l1sq = l1 * l1, l2sq = l2 * l2, l1x2 = 2.0 * l1;
        double dx = x - bx, dy = y - by;
        double r2 = dx * dx + dy * dy;
        double r = sqrt(r2);
        double ca = r > 0 ? (r2 + l1sq - l2sq) / (r * l1x2) : 2.0;
        double sa, ux, uy, c1, s1, ex, ey, d, c2, s2, se;
        if (!(-1.0 < ca && ca < 1.0)) {
            err->kind = FW_WS_REACH;
            err->arm = i;
            err->x = x;
            err->y = y;
            err->value = r;
            return FW_WS_REACH;
        }
        sa = (double)m->elbow * sqrt(1.0 - ca * ca);
        ux = dx / r;
        uy = dy / r;
        c1 = ux * ca - uy * sa;
        s1 = uy * ca + ux * sa;
        ex = dx - l1 * c1;
        ey = dy - l1 * s1;
        d = sqrt(ex * ex + ey * ey);
        c2 = ex / d;
        s2 = ey / d;
        se = s2 * c1 - c2 * s1;
        if (fabs(se) < m->min_sin_elbow) {
            err->kind = FW_WS_SINGULAR;
            err->arm = i;
            err->x = x;
            err->y = y;
            err->value = se;
            return FW_WS_SINGULAR;
        }
        if (q1 != 0) {
            q1[i] = fw_atan2(dy, dx) + (double)m->elbow * fw_acos(ca);
        }
        pose->c1[i] = c1;
        pose->s1[i] = s1;
        pose->c2[i] = c2;
        pose->s2[i] = s2;
        pose->sin_elbow[i] = se;
    }
    return FW_WS_OK;
}

void fw_r1(const fw_mechanism_t *m, const fw_pose_t *pose, fw_r1_t *r1)
{
    int i;
    for (i = 0; i < FW_DRIVES; i++) {
        r1->row[i][0] = pose->c2[i] / (m->l1[i] * pose->sin_elbow[i]);
        r1->row[i][1] = pose->s2[i] / (m->l1[i] * pose->sin_elbow[i]);
    }
}

int fw_model_terms(const fw_mechanism_t *m, double x, double y, double vx, double vy, double mr[3],
                   double n[2], double r1[FW_DRIVES][2], fw_workspace_t *err)
{
    fw_pose_t pose;
    double m11, m12, m22, n1 = 0.0, n2 = 0.0;
    int i, rc = fw_inverse(m, x, y, &pose, 0, err);
    if (rc != FW_WS_OK) {
        return rc;
    }
    m11 = m->end_effector_mass;
    m12 = 0.0;
    m22 = m->end_effector_mass;
    for (i = 0; i < FW_DRIVES; i++) {
        double l1 = m->l1[i], l2 = m->l2[i], a = m->a[i], b = m->b[i], c = m->c[i];
        double c1 = pose.c1[i], s1 = pose.s1[i], c2 = pose.c2[i], s2 = pose.s2[i], se = pose.sin_elbow[i];
        double k1 = l1 * se, k2 = l2 * se;
        double r11 = c2 / k1, r12 = s2 / k1;
        double r21 = -c1 / k2, r22 = -s1 / k2;
        double q1d = r11 * vx + r12 * vy;
        double q2d = r21 * vx + r22 * vy;
        double bc = b * (c1 * c2 + s1 * s2);
        double bs = b * (s1 * c2 - c1 * s2);
        double mr11 = a * r11 + bc * r21, mr12 = a * r12 + bc * r22;
        double mr21 = bc * r11 + c * r21, mr22 = bc * r12 + c * r22;
        double wx, wy, cq1, cq2, f1, f2;
        m11 += r11 * mr11 + r21 * mr21;
        m12 += r11 * mr12 + r21 * mr22;
        m22 += r12 * mr12 + r22 * mr22;
        wx = l1 * c1 * q1d * q1d + l2 * c2 * q2d * q2d;
        wy = l1 * s1 * q1d * q1d + l2 * s2 * q2d * q2d;
        cq1 = r11 * wx + r12 * wy;
        cq2 = r21 * wx + r22 * wy;
        f1 = a * cq1 + bc * cq2 + bs * q2d * q2d;
        f2 = bc * cq1 + c * cq2 - bs * q1d * q1d;
        n1 += r11 * f1 + r21 * f2;
        n2 += r12 * f1 + r22 * f2;
        r1[i][0] = r11;
        r1[i][1] = r12;
    }
    mr[0] = m11;
    mr[1] = m12;
    mr[2] = m22;
    n[0] = n1;
    n[1] = n2;
    return FW_WS_OK;
}
