/* The controller firmware's cyclic step: received frames in, frames to send out, once per control
 * period - the C of firmware_model/cycle.py, stage for stage and bit for bit (docs/FIRMWARE.md).
 *
 * Two entry points, as the target's two interrupts: fw_start_period() at the period boundary (SYNC,
 * the controller heartbeat, NMT start) and fw_finish_period() once the drives have answered
 * (decode -> react -> checks -> measure -> estimate -> control -> encode). Everything the firmware
 * keeps between periods is in one fw_state_t; its configuration is one fw_config_t (fw_config.h).
 * No heap, no globals, no OS, no library beyond <math.h>'s exact functions (sqrt, floor, nearbyint,
 * ldexp, fabs); C99.
 */
#ifndef FW_FIRMWARE_H
#define FW_FIRMWARE_H

#include <stdint.h>

#include "fw_config.h"

#define FW_MAX_FRAMES 16 /* frames fw_start_period / fw_finish_period write at most */

/* one classic CAN frame */
typedef struct {
    uint32_t id;
    uint8_t dlc;
    uint8_t data[8];
    uint8_t reserved[3];
} fw_can_frame_t;

/* the controller's state (CTRL_STATUS.state carries cfg->wire.mode_raw[mode]) */
enum { FW_MODE_INIT = 0, FW_MODE_ENABLING = 1, FW_MODE_RUNNING = 2, FW_MODE_QUICK_STOP = 3, FW_MODE_FAULT = 4 };

/* why the drives were stopped (stops.StopCode: the same numbers); codes up to FW_STOP_BOOT are drive
 * faults (mode FAULT), the others the controller's own stops (mode QUICK_STOP) */
enum {
    FW_STOP_NONE = 0,
    FW_STOP_EMCY = 1,
    FW_STOP_LEFT_ENABLED = 2,
    FW_STOP_LEFT_NMT = 3,
    FW_STOP_ENABLE_TIMEOUT = 4,
    FW_STOP_BOOT = 5,
    FW_STOP_HEARTBEAT_LOST = 6,
    FW_STOP_TPDO1_MISSING = 7,
    FW_STOP_ENCODER_JUMP = 8,
    FW_STOP_FORWARD_RESIDUAL = 9,
    FW_STOP_WORKSPACE = 10,
    FW_STOP_SINGULAR = 11,
    FW_STOP_PREDICTION = 12,
    FW_STOP_REFERENCE = 13,
    FW_STOP_FOLLOWING_ERROR = 14,
    FW_STOP_EXTERNAL = 15 /* asked for from outside the step (fw_stop_external) */
};

/* a tool point out of reach or too near a singularity (mechanism.WorkspaceError) */
enum { FW_WS_OK = 0, FW_WS_REACH = 1, FW_WS_SINGULAR = 2 };

typedef struct {
    int32_t kind; /* FW_WS_* */
    int32_t arm;  /* 0-based */
    double x, y;  /* the tool point, m */
    double value; /* REACH: distance to the arm's base (m); SINGULAR: sin(q2 - q1) */
} fw_workspace_t;

/* a stop as data (stops.Stop): the values its reason names */
typedef struct {
    int32_t code;  /* FW_STOP_* */
    int32_t drive; /* 1-based, 0: none */
    int64_t ints[2];
    double reals[3];
    int8_t states[FW_DRIVES]; /* ENABLE_TIMEOUT: the drives' power states (-1: unknown) */
    uint32_t reserved;
    fw_workspace_t workspace; /* SINGULAR / PREDICTION / REFERENCE */
} fw_stop_t;

/* the tool point by least squares over the four arms (mechanism.ForwardResult) */
typedef struct {
    double x, y;
    double residual[FW_DRIVES]; /* m, how far each arm's distal link misses */
    int32_t iterations;
    uint32_t reserved;
} fw_forward_t;

/* the configuration at a tool point, without angles (mechanism.Pose): sines and cosines */
typedef struct {
    double x, y;
    double c1[FW_DRIVES], s1[FW_DRIVES], c2[FW_DRIVES], s2[FW_DRIVES], sin_elbow[FW_DRIVES];
} fw_pose_t;

/* one PSD channel (psd.PSDState): Sum Q15.16 per-mille, previous error (increments or counts),
 * filtered D Q15.16 */
typedef struct {
    int64_t s_channel, prev_error, d_state;
} fw_psd_state_t;

/* the estimator's state (float32) */
typedef struct {
    float x, y, vx, vy;
    float bias[2], residual[2];
    float last_friction[FW_DRIVES];
    float friction_force[2];
    uint32_t k;
    uint32_t reserved;
} fw_estimator_state_t;

/* what the law returned last (laws/base.LawOutput) */
typedef struct {
    double torque[FW_DRIVES]; /* N.m arm side, before quantisation */
    double x_des[2];
    double s_channel[FW_DRIVES];
    double s_unproductive;
} fw_output_t;

typedef struct {
    const fw_config_t *cfg;
    const double *ref_xy; /* cfg->ref_samples rows of (x, y), m */
    int32_t mode;         /* FW_MODE_* */
    uint32_t periods;     /* periods since boot */
    uint32_t k;           /* reference index (periods in the cyclic phase) */
    uint32_t enable_periods;
    uint32_t sync_counter;
    uint32_t fault_reset_pending;
    uint32_t missing[FW_DRIVES];
    uint32_t missing_total, rejected_frames, foreign_frames, overruns;
    uint32_t torque_limited[FW_DRIVES];
    uint32_t boot_periods;
    uint32_t q_valid; /* q_inc holds the last valid encoder counts */
    uint32_t q_age;   /* periods between the last valid positions and the next ones */
    uint32_t saturations; /* fixed-point saturation events (fixed_point.OverflowCounter.total) */
    int64_t hb_last[FW_DRIVES];  /* period of each drive's last heartbeat, -1: none */
    int32_t hb_boot_lost;        /* external boot: a drive (1-based) whose heartbeat was lost, 0: none */
    int32_t hb_boot_since;       /* ... for so many periods */
    int8_t drive_states[FW_DRIVES]; /* CiA 402 power state of each drive (-1: unknown) */
    int32_t q_inc[FW_DRIVES];
    int32_t command[FW_DRIVES]; /* the last target torques sent (per-mille) */
    int32_t enable_word[FW_DRIVES]; /* the enable sequence's last controlword, held without a TPDO1 */
    double u_acted[FW_DRIVES];  /* N.m: the command that acted during the period that just ended */
    double x_meas[2];
    double x_est[4];
    double forward_residual;
    uint32_t has_output;
    uint32_t outputs;   /* periods the law ran (output changed) */
    uint32_t law_first; /* the next law step starts the law (bumpless) */
    uint32_t reserved3;
    fw_output_t output;
    fw_stop_t stop;
    /* the following-error supervision */
    uint32_t following_over;
    uint32_t reserved;
    double following_error, following_peak;
    fw_estimator_state_t est;
    /* the law's own state */
    fw_psd_state_t psd[FW_DRIVES];
    float gpc_ff_prev[FW_DRIVES]; /* the friction feedforward inside the command in flight */
    uint32_t gpc_has_offset;
    uint32_t reserved2;
    double gpc_offset[2]; /* the start offset blended out along the horizon */
} fw_state_t;

/* the entry points */
void fw_init(fw_state_t *st, const fw_config_t *cfg, const double *ref_xy);
int fw_start_period(fw_state_t *st, fw_can_frame_t *out);
int fw_finish_period(fw_state_t *st, const fw_can_frame_t *in, int n_in, fw_can_frame_t *out);

/* operator actions */
void fw_fault_reset(fw_state_t *st, int reboot);
void fw_stop_external(fw_state_t *st); /* quick stop from outside the step: the next period stops */
void fw_note_overrun(fw_state_t *st);

/* with an external boot-up master (cfg->boot_external): fw_finish_period = fw_decode + fw_react,
 * then fw_boot_period while the boot-up runs (result: 0 busy, 1 done, 2 failed), fw_control after */
enum { FW_BOOT_BUSY = 0, FW_BOOT_DONE = 1, FW_BOOT_FAILED = 2 };
int fw_boot_period(fw_state_t *st, int result, fw_can_frame_t *out);

/* the stages, for the tests that hold them to the model's one by one */
typedef struct {
    int32_t statusword[FW_DRIVES]; /* -1: no TPDO1 */
    int64_t position[FW_DRIVES];
    uint32_t present; /* bit i: drive i's TPDO1 arrived */
    int32_t n_events;
    int32_t event_kind[16]; /* 1 EMCY, 2 heartbeat */
    int32_t event_drive[16];
    int32_t event_value[16];
} fw_feedback_t;

void fw_decode(fw_state_t *st, const fw_can_frame_t *in, int n_in, fw_feedback_t *fb);
void fw_react(fw_state_t *st, const fw_feedback_t *fb);
int fw_control(fw_state_t *st, const fw_feedback_t *fb, fw_can_frame_t *out);

int fw_check_drive_states(const int8_t *states, fw_stop_t *stop);
int fw_check_encoder_jump(const int32_t *q_inc, const int32_t *q_last, uint32_t age, double max_jump,
                          fw_stop_t *stop);
int fw_check_forward_residual(const fw_forward_t *fwd, double limit, fw_stop_t *stop);
int fw_check_workspace(const fw_forward_t *fwd, double limit, fw_stop_t *stop);

void fw_forward(const fw_mechanism_t *m, const double *q1, double gx, double gy, fw_forward_t *out);
int fw_inverse(const fw_mechanism_t *m, double x, double y, fw_pose_t *pose, double *q1, fw_workspace_t *err);
int32_t fw_power_state(uint32_t statusword);

#endif
