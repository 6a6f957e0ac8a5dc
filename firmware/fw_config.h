/* The configuration of the controller firmware: one plain struct, filled once from the run
 * configuration (on the host: firmware_model/native.py from the same objects the model is built
 * with; for a board: the same bytes, e.g. a const initializer or a file). No pointers: the bytes are
 * the same on the host (x86-64) and on the Cortex-M4 (every member naturally aligned, explicit
 * padding), so the PIL harness loads the host's struct as it is.
 *
 * Units: SI at the arm side unless named (increments, per-mille of rated motor torque, periods).
 * Q formats are named where an integer holds a fraction (Qm.n: m integer bits without the sign, n
 * fraction bits).
 */
#ifndef FW_CONFIG_H
#define FW_CONFIG_H

#include <stdint.h>

#define FW_DRIVES 4
#define FW_GPC_MAX_HORIZON 40 /* N <= 40: the GPC's constant factors are N x N floats here */
#define FW_CONFIG_MAGIC 0x52504657u /* "RPFW" */
#define FW_CONFIG_VERSION 1u

/* one signal of a frame: its raw bits (little-endian, DBC start bit and length) */
typedef struct {
    uint8_t start;
    uint8_t length;
    uint8_t is_signed;
    uint8_t reserved;
} fw_field_t;

/* a telemetry signal: raw bits plus its DBC scaling and raw range (codec.Saturator) */
typedef struct {
    double scale;
    double offset;
    int32_t lo;
    int32_t hi;
    fw_field_t field;
    uint32_t reserved;
} fw_scaled_t;

/* one frame of the DBC: COB-ID and DLC */
typedef struct {
    uint32_t id;
    uint8_t dlc;
    uint8_t reserved[3];
} fw_frame_t;

/* the message set, from the DBC (ids, layouts and scalings by signal name, resolved on the host) */
typedef struct {
    fw_frame_t tpdo1[FW_DRIVES], tpdo2[FW_DRIVES], emcy[FW_DRIVES], heartbeat[FW_DRIVES];
    fw_frame_t rpdo1[FW_DRIVES];
    fw_frame_t nmt, sync, heartbeat_ctrl, schannel, tracking, status;
    fw_field_t statusword[FW_DRIVES], position[FW_DRIVES], emcy_code[FW_DRIVES], hb_state[FW_DRIVES];
    fw_field_t controlword[FW_DRIVES], target_torque[FW_DRIVES];
    fw_field_t nmt_command, nmt_node, sync_counter, hb_ctrl_state;
    fw_scaled_t s_channel[FW_DRIVES];
    fw_scaled_t x_des, y_des, err_x, err_y;
    fw_scaled_t st_state, st_law, st_overruns, st_unproductive, st_cycle;
    uint8_t mode_raw[8]; /* CTRL_STATUS.state of each fw_mode_t (the DBC's value table) */
    uint8_t law_raw;     /* CTRL_STATUS.law of the configured law */
    uint8_t reserved[7];
} fw_wire_t;

/* the mechanism as the controller knows it (nominal or calibrated geometry, nominal masses) */
typedef struct {
    double bx[FW_DRIVES], by[FW_DRIVES], l1[FW_DRIVES], l2[FW_DRIVES]; /* m */
    double a[FW_DRIVES], b[FW_DRIVES], c[FW_DRIVES]; /* each arm's mass matrix [[a, b cos], [b cos, c]] */
    double end_effector_mass;                        /* kg */
    double min_sin_elbow;                            /* |sin(q2 - q1)| below this: too near a singularity */
    int32_t elbow;                                   /* +1 / -1: the elbow branch */
    uint32_t reserved;
} fw_mechanism_t;

/* one PSD channel's integer coefficients (psd.PSDCoefficients): kp Q7.24 per-mille per increment
 * (or fewer fraction bits, shift sh_p), ki_ts Q0.31 (sh_i), kd_a Q0.31 (the D filter pole), kd_b
 * Q7.24 (sh_b); limit in per-mille and limit_raw in Q15.16; h_*: the rounding offsets 2^(sh-1) */
typedef struct {
    int32_t kp, ki_ts, kd_a, kd_b;
    int32_t limit, limit_raw;
    int32_t sh_p, sh_i, sh_b;
    int32_t h_p, h_i, h_b;
    double nm_per_unit; /* N.m (decentralized) or N (centralized) per per-mille of the output */
} fw_psd_coef_t;

/* the drives' nominal friction in single precision (friction.FrictionModel, the float32 evaluator) */
typedef struct {
    float coulomb, inv_band, half_viscous, narrow;
    float sat_rate; /* 20 * band: rates beyond it are saturated (compared in single precision) */
    uint32_t reserved;
} fw_friction_t;

/* the model-based estimator (estimator.ToolStateEstimator, float32) */
typedef struct {
    float kx, kv, kb; /* the steady-state Kalman gains (kb = 0: no bias state) */
    float ts, half_ts2;
    uint32_t friction; /* 1: the prediction subtracts the modelled friction */
} fw_estimator_t;

/* the unconstrained GPC (laws/gpc.py): its constant factors, computed on the host in double once and
 * rounded to single (the SVD of the horizon's Toeplitz matrix) */
typedef struct {
    uint32_t horizon;            /* N */
    uint32_t soft_start_periods; /* the start offset is blended out over these */
    uint32_t friction;           /* 1: friction feedforward */
    uint32_t reserved;
    float p[FW_GPC_MAX_HORIZON * FW_GPC_MAX_HORIZON]; /* P (N x N, row-major): T = P diag(s) Q^T */
    float q0s[FW_GPC_MAX_HORIZON];                    /* first row of Q times s */
    float sv2[FW_GPC_MAX_HORIZON];                    /* s^2 */
    float free_basis[FW_GPC_MAX_HORIZON * 2];         /* rows ((r+1) Ts, (r+1)^2 Ts^2 / 2) */
    float lam;                                        /* the penalization lambda */
    float ts, half_ts2;
    uint32_t reserved2;
    double period_inverse; /* 1 / Ts (the reference's velocities, in double) */
} fw_gpc_t;

enum { FW_LAW_DECENTRALIZED = 0, FW_LAW_CENTRALIZED = 1, FW_LAW_GPC = 2 };

typedef struct {
    uint32_t magic;   /* FW_CONFIG_MAGIC */
    uint32_t version; /* FW_CONFIG_VERSION */
    uint32_t size;    /* sizeof(fw_config_t) */
    uint32_t law;     /* FW_LAW_* */
    /* cycle */
    double ts;                   /* s, the control period */
    uint32_t telemetry_divider;  /* telemetry frames every n-th period */
    uint32_t heartbeat_periods;  /* controller heartbeat every n periods */
    uint32_t enable_timeout;     /* periods to reach "operation enabled" */
    uint32_t max_missing;        /* periods a TPDO1 may be missing (command held) */
    uint32_t heartbeat_timeout;  /* periods of a drive's silence before a stop (0: off) */
    uint32_t following_periods;  /* the following-error time out, periods */
    uint32_t boot_external;      /* 1: a boot-up master outside this step configures the drives first */
    uint32_t uses_estimate;      /* 1: the model-based estimator runs (GPC) */
    double max_jump;             /* increments per period an encoder may move */
    double workspace_limit;      /* m: |x|, |y| of the measured tool point beyond this stops */
    double max_forward_residual; /* m (0: off) */
    double following_window;     /* m (0: off) */
    /* drives */
    double rad_per_increment; /* arm side */
    double nm_per_permille;   /* arm side */
    int32_t limit_permille;
    uint32_t projection; /* decentralized: 1 = eq. (11) on the S-channels */
    /* reference: positions (x, y) per period, and its end (see fw_reference_index) */
    uint32_t ref_samples;
    uint32_t ref_end; /* 0: lapped forever */
    fw_wire_t wire;
    fw_mechanism_t mech;
    fw_psd_coef_t psd[2];     /* decentralized: psd[0] for all four drives; centralized: x, y */
    double position_lsb;      /* centralized: m per count of the Cartesian error */
    double force_lsb;         /* centralized: N per per-mille-like count of the force */
    fw_estimator_t estimator;
    fw_friction_t friction;
    fw_gpc_t gpc;
} fw_config_t;

#endif
