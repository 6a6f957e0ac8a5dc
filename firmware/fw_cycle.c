/* The firmware cycle - firmware_model/cycle.py, stage for stage: decode, react, the start-up (enable
 * sequence), the checks, measure, estimate, control (fw_laws.c), encode, the fault reactions. */
#include <math.h>
#include <string.h>

#include "fw_internal.h"
#include "fw_math.h"

/* ---------------------------------------------------------------- frames and signals */

static uint64_t load_le(const uint8_t *data, uint8_t dlc)
{
    uint64_t word = 0;
    int i;
    for (i = 0; i < dlc && i < 8; i++) {
        word |= (uint64_t)data[i] << (8 * i);
    }
    return word;
}

static uint64_t field_mask(uint8_t length)
{
    return length >= 64 ? ~(uint64_t)0 : (((uint64_t)1 << length) - 1);
}

static int64_t get_field(uint64_t word, fw_field_t f)
{
    uint64_t v = (word >> f.start) & field_mask(f.length);
    if (f.is_signed && f.length < 64 && ((v >> (f.length - 1)) & 1u)) {
        return (int64_t)v - ((int64_t)1 << f.length);
    }
    return (int64_t)v;
}

static void put_field(uint64_t *word, fw_field_t f, int64_t raw)
{
    *word |= ((uint64_t)raw & field_mask(f.length)) << f.start;
}

static fw_can_frame_t *begin_frame(fw_can_frame_t *out, fw_frame_t def, uint64_t *word)
{
    memset(out, 0, sizeof *out);
    out->id = def.id;
    out->dlc = def.dlc;
    *word = 0;
    return out;
}

static void end_frame(fw_can_frame_t *f, uint64_t word)
{
    int i;
    for (i = 0; i < f->dlc && i < 8; i++) {
        f->data[i] = (uint8_t)(word >> (8 * i));
    }
}

/* phys -> raw saturated to the signal's raw range (codec.Saturator): NaN as 0, +-inf the range end */
static int64_t saturated_raw(const fw_scaled_t *s, double phys)
{
    double q;
    if (phys != phys) {
        phys = 0.0;
    }
    q = (phys - s->offset) / s->scale;
    if (q <= s->lo) {
        return s->lo;
    }
    if (q >= s->hi) {
        return s->hi;
    }
    return (int64_t)nearbyint(q);
}

static void put_scaled(uint64_t *word, const fw_scaled_t *s, double phys)
{
    put_field(word, s->field, saturated_raw(s, phys));
}

/* ---------------------------------------------------------------- CiA 402 */

int32_t fw_power_state(uint32_t sw)
{
    static const uint32_t mask[8] = {0x4F, 0x4F, 0x6F, 0x6F, 0x6F, 0x6F, 0x4F, 0x4F};
    static const uint32_t value[8] = {0x00, 0x40, 0x21, 0x23, 0x27, 0x07, 0x0F, 0x08};
    int32_t i;
    for (i = 0; i < 8; i++) {
        if ((sw & mask[i]) == value[i]) {
            return i;
        }
    }
    return -1;
}

/* ---------------------------------------------------------------- stops */

void fw_quick_stop(fw_state_t *st, const fw_stop_t *stop)
{
    if (st->mode != FW_MODE_QUICK_STOP && st->mode != FW_MODE_FAULT) {
        st->mode = stop->code <= FW_STOP_BOOT ? FW_MODE_FAULT : FW_MODE_QUICK_STOP;
        st->stop = *stop;
    }
}

static void stop_init(fw_stop_t *s, int32_t code, int32_t drive)
{
    memset(s, 0, sizeof *s);
    s->code = code;
    s->drive = drive;
}

void fw_stop_workspace(fw_stop_t *stop, int32_t code, const fw_workspace_t *ws)
{
    stop_init(stop, code, ws->arm + 1);
    stop->workspace = *ws;
}

/* ---------------------------------------------------------------- encode */

static int rpdo_frames(const fw_state_t *st, uint32_t controlword, const int32_t *command, fw_can_frame_t *out)
{
    const fw_wire_t *w = &st->cfg->wire;
    int i;
    for (i = 0; i < FW_DRIVES; i++) {
        uint64_t word;
        fw_can_frame_t *f = begin_frame(&out[i], w->rpdo1[i], &word);
        put_field(&word, w->controlword[i], controlword);
        put_field(&word, w->target_torque[i], command[i]);
        end_frame(f, word);
    }
    return FW_DRIVES;
}

static int status_frame(const fw_state_t *st, fw_can_frame_t *out)
{
    const fw_wire_t *w = &st->cfg->wire;
    uint64_t word;
    fw_can_frame_t *f = begin_frame(out, w->status, &word);
    put_scaled(&word, &w->st_state, (double)w->mode_raw[st->mode]);
    put_scaled(&word, &w->st_law, (double)w->law_raw);
    put_scaled(&word, &w->st_overruns, (double)st->overruns);
    put_scaled(&word, &w->st_unproductive, st->has_output ? st->output.s_unproductive : 0.0);
    put_scaled(&word, &w->st_cycle, (double)(st->periods % 65536u));
    end_frame(f, word);
    return 1;
}

static int telemetry_frames(const fw_state_t *st, fw_can_frame_t *out)
{
    const fw_wire_t *w = &st->cfg->wire;
    const fw_output_t *o = &st->output;
    uint64_t word;
    int i;
    fw_can_frame_t *f = begin_frame(&out[0], w->schannel, &word);
    for (i = 0; i < FW_DRIVES; i++) {
        put_scaled(&word, &w->s_channel[i], o->s_channel[i]);
    }
    end_frame(f, word);
    f = begin_frame(&out[1], w->tracking, &word);
    put_scaled(&word, &w->x_des, o->x_des[0]);
    put_scaled(&word, &w->y_des, o->x_des[1]);
    put_scaled(&word, &w->err_x, o->x_des[0] - st->x_meas[0]);
    put_scaled(&word, &w->err_y, o->x_des[1] - st->x_meas[1]);
    end_frame(f, word);
    return 2 + status_frame(st, &out[2]);
}

static int stopped_frames(fw_state_t *st, fw_can_frame_t *out)
{
    int i, n;
    for (i = 0; i < FW_DRIVES; i++) {
        st->command[i] = 0;
        st->u_acted[i] = 0.0;
    }
    n = rpdo_frames(st, FW_CW_QUICK_STOP, st->command, out);
    if (st->periods % st->cfg->telemetry_divider == 0) {
        n += status_frame(st, &out[n]);
    }
    return n;
}

static int stop_with(fw_state_t *st, const fw_stop_t *stop, fw_can_frame_t *out)
{
    fw_quick_stop(st, stop);
    return stopped_frames(st, out);
}

/* ---------------------------------------------------------------- init, operator actions */

void fw_init(fw_state_t *st, const fw_config_t *cfg, const double *ref_xy)
{
    int i;
    memset(st, 0, sizeof *st);
    st->cfg = cfg;
    st->ref_xy = ref_xy;
    st->mode = FW_MODE_INIT;
    st->q_age = 1;
    for (i = 0; i < FW_DRIVES; i++) {
        st->hb_last[i] = -1;
        st->drive_states[i] = -1;
        st->enable_word[i] = FW_CW_SHUTDOWN;
    }
    fw_law_reset(st);
    fw_estimator_reset(&st->est, 0.0, 0.0);
}

void fw_stop_external(fw_state_t *st)
{
    fw_stop_t stop;
    stop_init(&stop, FW_STOP_EXTERNAL, 0);
    fw_quick_stop(st, &stop);
}

void fw_note_overrun(fw_state_t *st)
{
    st->overruns++;
}

void fw_fault_reset(fw_state_t *st, int reboot)
{
    int i;
    if (st->mode != FW_MODE_QUICK_STOP && st->mode != FW_MODE_FAULT) {
        return;
    }
    st->fault_reset_pending = 1;
    for (i = 0; i < FW_DRIVES; i++) {
        st->hb_last[i] = -1;
        st->enable_word[i] = FW_CW_SHUTDOWN;
    }
    stop_init(&st->stop, FW_STOP_NONE, 0);
    if (reboot) {
        st->mode = FW_MODE_INIT;
        return;
    }
    st->mode = FW_MODE_ENABLING;
    st->enable_periods = 0;
    for (i = 0; i < FW_DRIVES; i++) {
        st->missing[i] = 0;
    }
    fw_law_reset(st);
}

/* ---------------------------------------------------------------- the period boundary */

int fw_start_period(fw_state_t *st, fw_can_frame_t *out)
{
    const fw_config_t *cfg = st->cfg;
    const fw_wire_t *w = &cfg->wire;
    uint64_t word;
    int n = 0;
    fw_can_frame_t *f;
    if (st->mode == FW_MODE_INIT && !cfg->boot_external) {
        f = begin_frame(&out[n++], w->nmt, &word);
        put_field(&word, w->nmt_command, FW_NMT_START);
        put_field(&word, w->nmt_node, 0);
        end_frame(f, word);
        st->mode = FW_MODE_ENABLING;
    }
    if (st->periods % cfg->heartbeat_periods == 0) {
        f = begin_frame(&out[n++], w->heartbeat_ctrl, &word);
        put_field(&word, w->hb_ctrl_state, FW_NMT_OPERATIONAL);
        end_frame(f, word);
    }
    st->sync_counter = st->sync_counter % 240u + 1u;
    f = begin_frame(&out[n++], w->sync, &word);
    put_field(&word, w->sync_counter, st->sync_counter);
    end_frame(f, word);
    return n;
}

/* ---------------------------------------------------------------- decode, react */

enum { KIND_NONE, KIND_TPDO1, KIND_TPDO2, KIND_EMCY, KIND_HB };
#define EVENT_EMCY 1
#define EVENT_HEARTBEAT 2

static void react_events(fw_state_t *st, fw_feedback_t *fb)
{
    int e;
    for (e = 0; e < fb->n_events; e++) {
        int32_t i = fb->event_drive[e], value = fb->event_value[e];
        fw_stop_t stop;
        if (fb->event_kind[e] == EVENT_EMCY) {
            if (value != 0) {
                stop_init(&stop, FW_STOP_EMCY, i + 1);
                stop.ints[0] = value;
                fw_quick_stop(st, &stop);
            }
        } else {
            st->hb_last[i] = st->periods;
            if (st->mode == FW_MODE_RUNNING && value != FW_NMT_OPERATIONAL) {
                stop_init(&stop, FW_STOP_LEFT_NMT, i + 1);
                stop.ints[0] = value;
                fw_quick_stop(st, &stop);
            }
        }
    }
    fb->n_events = 0;
}

void fw_decode(fw_state_t *st, const fw_can_frame_t *in, int n_in, fw_feedback_t *fb)
{
    const fw_wire_t *w = &st->cfg->wire;
    int k, i;
    memset(fb, 0, sizeof *fb);
    for (i = 0; i < FW_DRIVES; i++) {
        fb->statusword[i] = -1;
    }
    for (k = 0; k < n_in; k++) {
        const fw_can_frame_t *f = &in[k];
        int kind = KIND_NONE, drive = 0;
        fw_frame_t def = {0, 0, {0, 0, 0}};
        uint64_t word;
        for (i = 0; i < FW_DRIVES && kind == KIND_NONE; i++) {
            if (f->id == w->tpdo1[i].id) {
                kind = KIND_TPDO1;
                def = w->tpdo1[i];
            } else if (f->id == w->tpdo2[i].id) {
                kind = KIND_TPDO2;
                def = w->tpdo2[i];
            } else if (f->id == w->emcy[i].id) {
                kind = KIND_EMCY;
                def = w->emcy[i];
            } else if (f->id == w->heartbeat[i].id) {
                kind = KIND_HB;
                def = w->heartbeat[i];
            }
            drive = i;
        }
        if (kind == KIND_NONE) { /* unknown, or one of our own IDs sent by someone else */
            st->foreign_frames++;
            continue;
        }
        if (f->dlc != def.dlc) {
            st->rejected_frames++;
            continue;
        }
        word = load_le(f->data, f->dlc);
        if (kind == KIND_TPDO1) {
            fb->statusword[drive] = (int32_t)get_field(word, w->statusword[drive]);
            fb->position[drive] = get_field(word, w->position[drive]);
            fb->present |= 1u << drive;
        } else if (kind == KIND_EMCY || kind == KIND_HB) {
            if (fb->n_events == 16) { /* the reactions of a full batch now: the same, in frame order */
                react_events(st, fb);
            }
            fb->event_kind[fb->n_events] = kind == KIND_EMCY ? EVENT_EMCY : EVENT_HEARTBEAT;
            fb->event_drive[fb->n_events] = drive;
            fb->event_value[fb->n_events] =
                (int32_t)get_field(word, kind == KIND_EMCY ? w->emcy_code[drive] : w->hb_state[drive]);
            fb->n_events++;
        }
    }
}

static void check_heartbeats(fw_state_t *st)
{
    const fw_config_t *cfg = st->cfg;
    int i;
    for (i = 0; i < FW_DRIVES; i++) {
        int64_t last = st->hb_last[i];
        if (last >= 0 && (int64_t)st->periods - last > (int64_t)cfg->heartbeat_timeout) {
            int32_t since = (int32_t)((int64_t)st->periods - last);
            st->hb_last[i] = -1; /* re-armed by the next heartbeat */
            if (st->mode == FW_MODE_INIT && cfg->boot_external) {
                if (!st->hb_boot_lost) { /* the boot-up master words it (its first error stays) */
                    st->hb_boot_lost = i + 1;
                    st->hb_boot_since = since;
                }
            } else {
                fw_stop_t stop;
                stop_init(&stop, FW_STOP_HEARTBEAT_LOST, i + 1);
                stop.ints[0] = since;
                stop.ints[1] = (int32_t)cfg->heartbeat_timeout;
                fw_quick_stop(st, &stop);
            }
        }
    }
}

void fw_react(fw_state_t *st, const fw_feedback_t *fb)
{
    fw_feedback_t events = *fb;
    int i;
    react_events(st, &events);
    if (st->cfg->heartbeat_timeout) {
        check_heartbeats(st);
    }
    for (i = 0; i < FW_DRIVES; i++) {
        if (fb->statusword[i] >= 0) {
            st->drive_states[i] = (int8_t)fw_power_state((uint32_t)fb->statusword[i]);
            if ((uint32_t)fb->statusword[i] & FW_SW_INTERNAL_LIMIT) {
                st->torque_limited[i]++;
            }
        }
    }
}

/* ---------------------------------------------------------------- the checks */

int fw_check_drive_states(const int8_t *states, fw_stop_t *stop)
{
    int i;
    for (i = 0; i < FW_DRIVES; i++) {
        if (states[i] != FW_PS_OPERATION_ENABLED) {
            stop_init(stop, FW_STOP_LEFT_ENABLED, i + 1);
            stop->ints[0] = states[i];
            return 1;
        }
    }
    return 0;
}

int fw_check_encoder_jump(const int32_t *q_inc, const int32_t *q_last, uint32_t age, double max_jump,
                          fw_stop_t *stop)
{
    double limit = max_jump * age;
    int i;
    for (i = 0; i < FW_DRIVES; i++) {
        int64_t delta = (int64_t)q_inc[i] - (int64_t)q_last[i];
        if (fabs((double)delta) > limit) {
            stop_init(stop, FW_STOP_ENCODER_JUMP, i + 1);
            stop->ints[0] = delta;
            stop->ints[1] = age;
            stop->reals[0] = limit;
            return 1;
        }
    }
    return 0;
}

static double residual_norm(const fw_forward_t *fwd)
{
    double acc = 0.0;
    int i;
    for (i = 0; i < FW_DRIVES; i++) {
        acc += fwd->residual[i] * fwd->residual[i];
    }
    return sqrt(acc);
}

int fw_check_forward_residual(const fw_forward_t *fwd, double limit, fw_stop_t *stop)
{
    double residual = residual_norm(fwd);
    if (limit != 0.0 && !(residual <= limit)) {
        int i, worst = 0;
        for (i = 1; i < FW_DRIVES; i++) {
            if (fabs(fwd->residual[i]) > fabs(fwd->residual[worst])) {
                worst = i;
            }
        }
        stop_init(stop, FW_STOP_FORWARD_RESIDUAL, worst + 1);
        stop->reals[0] = residual;
        stop->reals[1] = limit;
        return 1;
    }
    return 0;
}

int fw_check_workspace(const fw_forward_t *fwd, double limit, fw_stop_t *stop)
{
    double x = fwd->x, y = fwd->y;
    int finite = x > -HUGE_VAL && x < HUGE_VAL && y > -HUGE_VAL && y < HUGE_VAL;
    if (!finite || fabs(x) > limit || fabs(y) > limit) {
        stop_init(stop, FW_STOP_WORKSPACE, 0);
        stop->reals[0] = x;
        stop->reals[1] = y;
        return 1;
    }
    return 0;
}

/* ---------------------------------------------------------------- the start-up */

static void begin_cyclic(fw_state_t *st)
{
    int i;
    st->mode = FW_MODE_RUNNING;
    st->k = 0;
    st->q_valid = 0;
    st->q_age = 1;
    for (i = 0; i < FW_DRIVES; i++) {
        st->missing[i] = 0;
        st->command[i] = 0;
        st->u_acted[i] = 0.0;
    }
    fw_law_reset(st);
    st->following_over = 0;
    st->following_error = 0.0;
    st->following_peak = 0.0;
}

static int enable(fw_state_t *st, const fw_feedback_t *fb, fw_can_frame_t *out)
{
    int32_t words[FW_DRIVES];
    int i, all = 1;
    st->enable_periods++;
    for (i = 0; i < FW_DRIVES; i++) {
        int32_t state = (fb->present >> i) & 1u ? st->drive_states[i] : -1;
        if (state == FW_PS_FAULT && st->fault_reset_pending) {
            /* bit 7 acts on its rising edge: pulse it every other period until the drive leaves fault */
            words[i] = st->enable_periods % 2 ? FW_CW_FAULT_RESET : FW_CW_DISABLE_VOLTAGE;
        } else if (!((fb->present >> i) & 1u)) { /* no TPDO1: hold the drive's last step */
            words[i] = st->enable_word[i];
        } else if (state == FW_PS_SWITCH_ON_DISABLED) {
            words[i] = FW_CW_SHUTDOWN;
        } else if (state == FW_PS_READY_TO_SWITCH_ON) {
            words[i] = FW_CW_SWITCH_ON;
        } else if (state == FW_PS_SWITCHED_ON || state == FW_PS_OPERATION_ENABLED) {
            words[i] = FW_CW_ENABLE_OPERATION;
        } else {
            words[i] = FW_CW_SHUTDOWN;
        }
        all = all && state == FW_PS_OPERATION_ENABLED;
    }
    for (i = 0; i < FW_DRIVES; i++) {
        st->enable_word[i] = words[i];
    }
    if (all) {
        st->fault_reset_pending = 0;
        begin_cyclic(st);
    } else if (st->enable_periods >= st->cfg->enable_timeout) {
        fw_stop_t stop;
        stop_init(&stop, FW_STOP_ENABLE_TIMEOUT, 0);
        stop.ints[0] = (int32_t)st->enable_periods;
        for (i = 0; i < FW_DRIVES; i++) {
            stop.states[i] = st->drive_states[i];
        }
        return stop_with(st, &stop, out);
    }
    {
        const fw_wire_t *w = &st->cfg->wire;
        for (i = 0; i < FW_DRIVES; i++) {
            uint64_t word;
            fw_can_frame_t *f = begin_frame(&out[i], w->rpdo1[i], &word);
            put_field(&word, w->controlword[i], words[i]);
            put_field(&word, w->target_torque[i], 0);
            end_frame(f, word);
        }
    }
    return FW_DRIVES;
}

int fw_boot_period(fw_state_t *st, int result, fw_can_frame_t *out)
{
    int n = 0;
    st->boot_periods++;
    if (result == FW_BOOT_FAILED) {
        fw_stop_t stop;
        stop_init(&stop, FW_STOP_BOOT, 0);
        fw_quick_stop(st, &stop);
        n = stopped_frames(st, out);
    } else {
        if (result == FW_BOOT_DONE) {
            st->mode = FW_MODE_ENABLING;
            st->enable_periods = 0;
        }
        if (st->periods % st->cfg->telemetry_divider == 0) {
            n += status_frame(st, out);
        }
    }
    st->periods++;
    return n;
}

/* ---------------------------------------------------------------- the cyclic phase */

static int hold(fw_state_t *st, const fw_feedback_t *fb, fw_can_frame_t *out)
{
    const fw_config_t *cfg = st->cfg;
    int i, worst = 0;
    st->missing_total++;
    for (i = 0; i < FW_DRIVES; i++) {
        st->missing[i] = (fb->present >> i) & 1u ? 0 : st->missing[i] + 1;
    }
    for (i = 1; i < FW_DRIVES; i++) {
        if (st->missing[i] > st->missing[worst]) {
            worst = i;
        }
    }
    if (st->missing[worst] > cfg->max_missing) {
        fw_stop_t stop;
        stop_init(&stop, FW_STOP_TPDO1_MISSING, worst + 1);
        stop.ints[0] = (int32_t)st->missing[worst];
        return stop_with(st, &stop, out);
    }
    if (st->q_valid) {
        st->q_age++;
    }
    if (st->q_valid && cfg->uses_estimate) {
        fw_workspace_t ws;
        if (fw_estimator_propagate(cfg, &st->est, st->u_acted, st->x_est, &ws) != FW_WS_OK) {
            fw_stop_t stop;
            fw_stop_workspace(&stop, FW_STOP_PREDICTION, &ws);
            return stop_with(st, &stop, out);
        }
    }
    for (i = 0; i < FW_DRIVES; i++) {
        st->u_acted[i] = st->command[i] * cfg->nm_per_permille;
    }
    st->k++;
    return rpdo_frames(st, FW_CW_ENABLE_OPERATION, st->command, out);
}

/* the estimate stage: the model-based estimate for a law that uses one, else the measurement and its
 * backward difference; at the first measurement the tool at rest there */
static int state_estimate(fw_state_t *st, const double *x_meas, double x_est[4], fw_workspace_t *ws)
{
    const fw_config_t *cfg = st->cfg;
    double dt;
    if (!st->q_valid) {
        fw_estimator_reset(&st->est, x_meas[0], x_meas[1]);
        x_est[0] = x_meas[0];
        x_est[1] = x_meas[1];
        x_est[2] = 0.0;
        x_est[3] = 0.0;
        return FW_WS_OK;
    }
    if (cfg->uses_estimate) {
        return fw_estimator_update(cfg, &st->est, x_meas, st->u_acted, x_est, ws);
    }
    dt = st->q_age * cfg->ts;
    x_est[0] = x_meas[0];
    x_est[1] = x_meas[1];
    x_est[2] = (x_meas[0] - st->x_meas[0]) / dt;
    x_est[3] = (x_meas[1] - st->x_meas[1]) / dt;
    return FW_WS_OK;
}

/* the following-error supervision (supervision.FollowingErrorMonitor.check) */
static int check_following(fw_state_t *st, const double *desired, const double *measured, fw_stop_t *stop)
{
    const fw_config_t *cfg = st->cfg;
    double dx = desired[0] - measured[0], dy = desired[1] - measured[1];
    double e = sqrt(dx * dx + dy * dy);
    st->following_error = e;
    if (e > st->following_peak) {
        st->following_peak = e;
    }
    if (cfg->following_window == 0.0 || e <= cfg->following_window) {
        st->following_over = 0;
        return 0;
    }
    st->following_over++;
    if (st->following_over <= cfg->following_periods) {
        return 0;
    }
    stop_init(stop, FW_STOP_FOLLOWING_ERROR, 0);
    stop->ints[0] = (int32_t)st->following_over;
    stop->ints[1] = (int32_t)cfg->following_periods;
    stop->reals[0] = e;
    stop->reals[1] = cfg->following_window;
    stop->reals[2] = cfg->ts;
    return 1;
}

static int run(fw_state_t *st, const fw_feedback_t *fb, fw_can_frame_t *out)
{
    const fw_config_t *cfg = st->cfg;
    int32_t q_inc[FW_DRIVES], command[FW_DRIVES];
    double angles[FW_DRIVES], x_meas[2], x_est[4], u_prev[FW_DRIVES];
    fw_forward_t fwd;
    fw_pose_t pose;
    fw_workspace_t ws;
    fw_stop_t stop;
    fw_law_input_t in;
    fw_output_t output;
    int i, n;
    if (fb->present != 0xFu) {
        return hold(st, fb, out);
    }
    for (i = 0; i < FW_DRIVES; i++) {
        st->missing[i] = 0;
        q_inc[i] = (int32_t)fb->position[i];
    }
    if (fw_check_drive_states(st->drive_states, &stop) ||
        (st->q_valid && fw_check_encoder_jump(q_inc, st->q_inc, st->q_age, cfg->max_jump, &stop))) {
        return stop_with(st, &stop, out);
    }
    /* measure: the nominal forward kinematics, each count read at the middle of its increment */
    for (i = 0; i < FW_DRIVES; i++) {
        angles[i] = ((double)q_inc[i] + 0.5) * cfg->rad_per_increment;
    }
    if (st->q_valid) {
        fw_forward(&cfg->mech, angles, st->x_meas[0], st->x_meas[1], &fwd);
    } else {
        fw_forward(&cfg->mech, angles, 0.0, 0.0, &fwd);
    }
    x_meas[0] = fwd.x;
    x_meas[1] = fwd.y;
    if (fw_check_forward_residual(&fwd, cfg->max_forward_residual, &stop) ||
        fw_check_workspace(&fwd, cfg->workspace_limit, &stop)) {
        return stop_with(st, &stop, out);
    }
    if (fw_inverse(&cfg->mech, x_meas[0], x_meas[1], &pose, 0, &ws) != FW_WS_OK) {
        fw_stop_workspace(&stop, FW_STOP_SINGULAR, &ws);
        return stop_with(st, &stop, out);
    }
    if (state_estimate(st, x_meas, x_est, &ws) != FW_WS_OK) {
        fw_stop_workspace(&stop, FW_STOP_PREDICTION, &ws);
        return stop_with(st, &stop, out);
    }
    /* control */
    for (i = 0; i < FW_DRIVES; i++) {
        u_prev[i] = st->command[i] * cfg->nm_per_permille; /* u_{k-1}: acting during this period */
    }
    in.k = st->k;
    in.q_inc = q_inc;
    in.x_meas = x_meas;
    in.pose = &pose;
    in.x_est = x_est;
    in.u_prev = u_prev;
    in.accel_bias[0] = (double)st->est.bias[0];
    in.accel_bias[1] = (double)st->est.bias[1];
    if (fw_law_step(st, &in, &output, &ws) != FW_WS_OK) {
        fw_stop_workspace(&stop, FW_STOP_REFERENCE, &ws);
        return stop_with(st, &stop, out);
    }
    if (check_following(st, output.x_des, x_meas, &stop)) {
        return stop_with(st, &stop, out);
    }
    /* encode: the law's N.m to the wire's per-mille, nearest (ties to even), within the limit */
    for (i = 0; i < FW_DRIVES; i++) {
        double q = nearbyint(output.torque[i] / cfg->nm_per_permille);
        double lim = (double)cfg->limit_permille;
        command[i] = (int32_t)(q > lim ? lim : q < -lim ? -lim : q);
    }
    for (i = 0; i < FW_DRIVES; i++) {
        st->q_inc[i] = q_inc[i];
        st->command[i] = command[i];
        st->u_acted[i] = u_prev[i];
    }
    st->q_valid = 1;
    st->q_age = 1;
    st->x_meas[0] = x_meas[0];
    st->x_meas[1] = x_meas[1];
    for (i = 0; i < 4; i++) {
        st->x_est[i] = x_est[i];
    }
    st->forward_residual = residual_norm(&fwd);
    st->output = output;
    st->has_output = 1;
    st->outputs++;
    n = rpdo_frames(st, FW_CW_ENABLE_OPERATION, command, out);
    if (st->periods % cfg->telemetry_divider == 0) {
        n += telemetry_frames(st, &out[n]);
    }
    st->k++;
    return n;
}

int fw_control(fw_state_t *st, const fw_feedback_t *fb, fw_can_frame_t *out)
{
    int n;
    if (st->mode == FW_MODE_ENABLING) {
        n = enable(st, fb, out);
        if (st->mode == FW_MODE_RUNNING) { /* enabled this period: the first command goes out now */
            n = run(st, fb, out);
        }
    } else if (st->mode == FW_MODE_RUNNING) {
        n = run(st, fb, out);
    } else {
        n = stopped_frames(st, out);
    }
    st->periods++;
    return n;
}

int fw_finish_period(fw_state_t *st, const fw_can_frame_t *in, int n_in, fw_can_frame_t *out)
{
    fw_feedback_t fb;
    fw_decode(st, in, n_in, &fb);
    fw_react(st, &fb);
    return fw_control(st, &fb, out);
}
