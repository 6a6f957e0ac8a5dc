/* Functions the firmware's source files share (not its interface: fw_firmware.h is). */
#ifndef FW_INTERNAL_H
#define FW_INTERNAL_H

#include <stdint.h>

#include "fw_firmware.h"

/* CiA 402 / CiA 301 constants (firmware_model/cia402.py; the binding's tests compare them) */
#define FW_CW_DISABLE_VOLTAGE 0x0000
#define FW_CW_QUICK_STOP 0x0002
#define FW_CW_SHUTDOWN 0x0006
#define FW_CW_SWITCH_ON 0x0007
#define FW_CW_ENABLE_OPERATION 0x000F
#define FW_CW_FAULT_RESET 0x0080
#define FW_SW_INTERNAL_LIMIT 0x0800u
#define FW_NMT_START 0x01
#define FW_NMT_OPERATIONAL 0x05
enum {
    FW_PS_NOT_READY_TO_SWITCH_ON = 0,
    FW_PS_SWITCH_ON_DISABLED = 1,
    FW_PS_READY_TO_SWITCH_ON = 2,
    FW_PS_SWITCHED_ON = 3,
    FW_PS_OPERATION_ENABLED = 4,
    FW_PS_QUICK_STOP_ACTIVE = 5,
    FW_PS_FAULT_REACTION_ACTIVE = 6,
    FW_PS_FAULT = 7
};

/* the cycle */
void fw_quick_stop(fw_state_t *st, const fw_stop_t *stop);
void fw_stop_workspace(fw_stop_t *stop, int32_t code, const fw_workspace_t *ws);
/* the reference: position (x, y) of period k (held at the end, or lapped) */
void fw_reference(const fw_state_t *st, uint32_t k, double *x, double *y);

/* R1 = dq1/dx (4 x 2, rad/m): the Jacobian the projection and the redistribution work with */
typedef struct {
    double row[FW_DRIVES][2];
} fw_r1_t;

/* mechanism: R1 rows of a pose; ODE (2)'s terms (Mr, n, R1) at a state (mechanism.model_terms) */
void fw_r1(const fw_mechanism_t *m, const fw_pose_t *pose, fw_r1_t *r1);
int fw_model_terms(const fw_mechanism_t *m, double x, double y, double vx, double vy, double mr[3],
                   double n[2], double r1[FW_DRIVES][2], fw_workspace_t *err);

/* PSD channel (psd.psd_step_fixed); Q15.16 Sum state <-> N.m */
int32_t fw_psd_step(const fw_psd_coef_t *c, fw_psd_state_t *s, int64_t error, uint32_t *saturations);
double fw_psd_s_to_nm(const fw_psd_coef_t *c, int64_t s_raw);
int64_t fw_psd_s_from_nm(const fw_psd_coef_t *c, double nm, uint32_t *saturations);

/* projection.py: eq. (11) and (18), float32 (rounding every intermediate) and float64 */
void fw_project_f32(const fw_r1_t *r1, const double *u, double *out);
void fw_redistribute_f32(const fw_r1_t *r1, const double *force, double *out);
void fw_unproductive_f64(const fw_r1_t *r1, const double *u, double *out);

/* the friction's mean over a period (friction._Evaluator.mean, float32) */
float fw_friction_mean(const fw_friction_t *f, float w0, float w1);

/* the estimator (estimator.ToolStateEstimator, float32) */
void fw_estimator_reset(fw_estimator_state_t *e, double x0, double y0);
int fw_estimator_update(const fw_config_t *cfg, fw_estimator_state_t *e, const double *x_meas,
                        const double *tau, double x_est[4], fw_workspace_t *err);
int fw_estimator_propagate(const fw_config_t *cfg, fw_estimator_state_t *e, const double *tau,
                           double x_est[4], fw_workspace_t *err);

/* the laws: reset, and one step; the step returns FW_WS_OK or a workspace error (REFERENCE) */
typedef struct {
    uint32_t k;
    const int32_t *q_inc;
    const double *x_meas;
    const fw_pose_t *pose;
    const double *x_est;
    const double *u_prev;
    double accel_bias[2];
} fw_law_input_t;

void fw_law_reset(fw_state_t *st);
int fw_law_step(fw_state_t *st, const fw_law_input_t *in, fw_output_t *out, fw_workspace_t *err);
int fw_gpc_step(fw_state_t *st, const double *x_est, const double *u_prev, const double (*w)[2],
                const double *accel_bias, double *torque, fw_workspace_t *err);

#endif
