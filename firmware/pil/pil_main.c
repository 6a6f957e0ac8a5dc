/* Processor-in-the-loop harness: the firmware's step on an (emulated) Cortex-M4F, fed the per-period
 * input frames of a recorded run (docs/FIRMWARE.md; tools/pil.py writes the input, compares the output).
 *
 * Runs bare metal on QEMU's mps2-an386 with semihosting: reads pil_in.bin (the configuration struct
 * as the host filled it, the reference table, then per period the frames the firmware received and,
 * during the boot-up, the boot-up master's verdict), runs fw_start_period / fw_finish_period period by
 * period, and writes pil_out.bin: per period the frames it sent and the SysTick ticks the step took
 * (under -icount a fixed number of instructions per tick). No heap, no stdio: semihosting calls only.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "fw_internal.h"
#include "fw_math.h"

#define PIL_MAGIC 0x4C495052u /* "RPIL" */
#define PIL_VERSION 1u
#define INPUT_MAX (2u << 20)
#define OUTPUT_MAX (1u << 20)
#define NO_BOOT_STEP 0xFFFFFFFFu

typedef struct {
    uint32_t magic, version, config_size, frame_size, n_ref, n_periods, reserved[2];
} pil_header_t;

static uint8_t input[INPUT_MAX] __attribute__((aligned(8)));
static uint8_t output[OUTPUT_MAX] __attribute__((aligned(8)));
static fw_config_t config;
static fw_state_t state;
static double reference[2u * 20000u];

/* ---------------------------------------------------------------- semihosting (ARM, BKPT 0xAB) */
static int32_t semihost(uint32_t op, const void *arg)
{
    register uint32_t r0 __asm__("r0") = op;
    register const void *r1 __asm__("r1") = arg;
    __asm__ volatile("bkpt 0xAB" : "+r"(r0) : "r"(r1) : "memory");
    return (int32_t)r0;
}

static int32_t sh_open(const char *name, uint32_t mode)
{
    uint32_t args[3];
    args[0] = (uint32_t)(uintptr_t)name;
    args[1] = mode; /* 1: "rb", 5: "wb" */
    args[2] = (uint32_t)strlen(name);
    return semihost(0x01, args);
}

static int32_t sh_transfer(uint32_t op, int32_t fd, void *buf, uint32_t n)
{
    uint32_t args[3];
    args[0] = (uint32_t)fd;
    args[1] = (uint32_t)(uintptr_t)buf;
    args[2] = n;
    return semihost(op, args); /* the bytes NOT transferred */
}

static void sh_close(int32_t fd)
{
    uint32_t arg = (uint32_t)fd;
    (void)semihost(0x02, &arg);
}

static void sh_print(const char *text)
{
    (void)semihost(0x04, text);
}

static void sh_exit(uint32_t code)
{
    uint32_t args[2];
    args[0] = 0x20026u; /* ADP_Stopped_ApplicationExit */
    args[1] = code;
    (void)semihost(0x20, args); /* SYS_EXIT_EXTENDED: the exit code reaches the host */
    (void)semihost(0x18, (const void *)(uintptr_t)(code ? 0x20024u : 0x20026u));
    for (;;) {
    }
}

static void fail(const char *why)
{
    sh_print("pil: ");
    sh_print(why);
    sh_print("\n");
    sh_exit(1);
}

/* ---------------------------------------------------------------- SysTick: ticks of the core clock */
#define SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define SYST_CVR (*(volatile uint32_t *)0xE000E018u)

static uint32_t ticks(void)
{
    return 0xFFFFFFu - (SYST_CVR & 0xFFFFFFu); /* counts up, modulo 2^24 */
}

/* a loop of exactly 2 * n + 2 instructions, to calibrate the ticks against instructions */
static void counted_loop(uint32_t n)
{
    register uint32_t r0 __asm__("r0") = n;
    __asm__ volatile("1:\n\tsubs %0, %0, #1\n\tbne 1b" : "+r"(r0) : : "cc");
}

/* the stack's high-water mark: painted below the current stack pointer at the start */
#define STACK_PAINT 0x5AA5F00Du
#define STACK_WINDOW (64u * 1024u)
extern uint32_t __stack_top;

static void paint_stack(void)
{
    volatile uint32_t here = 0;
    uint32_t *p = (uint32_t *)((uintptr_t)&here - 256u);
    uint32_t *low = (uint32_t *)((uintptr_t)&__stack_top - STACK_WINDOW);
    while (p > low) {
        *--p = STACK_PAINT;
    }
}

static uint32_t stack_used(void)
{
    uintptr_t top = (uintptr_t)&__stack_top;
    uint32_t *p = (uint32_t *)(top - STACK_WINDOW);
    while ((uintptr_t)p < top && *p == STACK_PAINT) {
        p++;
    }
    return (uint32_t)(top - (uintptr_t)p);
}

/* ---------------------------------------------------------------- the run */
static uint8_t *out_at;

static void put32(uint32_t v)
{
    if (out_at + 4 > output + OUTPUT_MAX) {
        fail("output buffer full");
    }
    memcpy(out_at, &v, 4);
    out_at += 4;
}

static void put_frames(const fw_can_frame_t *frames, int n)
{
    uint32_t bytes = (uint32_t)n * sizeof(fw_can_frame_t);
    put32((uint32_t)n);
    if (out_at + bytes > output + OUTPUT_MAX) {
        fail("output buffer full");
    }
    memcpy(out_at, frames, bytes);
    out_at += bytes;
}

/* instructions of single stages, on the last period's values (ticks per call over 100 calls) */
#define PROFILE_CALLS 100u

static void profile_stages(void)
{
    static fw_forward_t fwd;
    static fw_pose_t pose;
    static fw_workspace_t ws;
    static double q1[FW_DRIVES], angles[FW_DRIVES], mr[3], n[2], r1[FW_DRIVES][2];
    volatile double sink = 0.0;
    uint32_t t0, i, k;
    for (i = 0; i < FW_DRIVES; i++) {
        angles[i] = ((double)state.q_inc[i] + 0.5) * config.rad_per_increment;
    }
    put32(7u);
    for (k = 0; k < 7u; k++) {
        t0 = ticks();
        for (i = 0; i < PROFILE_CALLS; i++) {
            switch (k) {
            case 0: fw_forward(&config.mech, angles, state.x_meas[0], state.x_meas[1], &fwd); break;
            case 1: (void)fw_inverse(&config.mech, state.x_meas[0], state.x_meas[1], &pose, 0, &ws); break;
            case 2: (void)fw_inverse(&config.mech, state.x_meas[0], state.x_meas[1], &pose, q1, &ws); break;
            case 3:
                (void)fw_model_terms(&config.mech, state.x_meas[0], state.x_meas[1], 0.01, -0.02, mr, n, r1, &ws);
                break;
            case 4: {
                double s, c;
                fw_sincos(angles[i % FW_DRIVES], &s, &c);
                sink = sink + s;
            } break;
            case 5: sink = sink + sqrt(angles[i % FW_DRIVES] * angles[i % FW_DRIVES] + 1.0); break;
            default: sink = sink + angles[i % FW_DRIVES] / (angles[(i + 1) % FW_DRIVES] + 2.0); break;
            }
        }
        put32((ticks() - t0) & 0xFFFFFFu);
    }
    (void)sink;
}

int main(void)
{
    static fw_can_frame_t in[256], out_start[FW_MAX_FRAMES], out_finish[FW_MAX_FRAMES];
    fw_feedback_t fb;
    pil_header_t h;
    const uint8_t *at;
    uint32_t p, length, i;
    int32_t fd = sh_open("pil_in.bin", 1);
    if (fd < 0) {
        fail("cannot open pil_in.bin");
    }
    length = INPUT_MAX - (uint32_t)sh_transfer(0x06, fd, input, INPUT_MAX);
    sh_close(fd);
    if (length < sizeof h) {
        fail("pil_in.bin is too short");
    }
    memcpy(&h, input, sizeof h);
    if (h.magic != PIL_MAGIC || h.version != PIL_VERSION) {
        fail("pil_in.bin is not a PIL input of this version");
    }
    if (h.config_size != sizeof config || h.frame_size != sizeof(fw_can_frame_t)) {
        fail("the host's fw_config_t or fw_can_frame_t differs from the target's (layout)");
    }
    if (h.n_ref > 20000u) {
        fail("reference longer than 20000 samples");
    }
    at = input + sizeof h;
    memcpy(&config, at, sizeof config);
    at += sizeof config;
    memcpy(reference, at, h.n_ref * 2u * sizeof(double));
    at += h.n_ref * 2u * sizeof(double);
    if (config.magic != FW_CONFIG_MAGIC || config.size != sizeof config) {
        fail("the configuration struct is not this firmware's");
    }
    fw_init(&state, &config, reference);
    SYST_RVR = 0xFFFFFFu;
    SYST_CVR = 0u;
    SYST_CSR = 5u; /* enabled, the processor clock, no interrupt */
    out_at = output;
    put32(h.n_periods);
    {
        uint32_t t0 = ticks(), t1;
        counted_loop(100000u);
        t1 = ticks();
        put32(100000u);
        put32((t1 - t0) & 0xFFFFFFu);
    }
    paint_stack();
    for (p = 0; p < h.n_periods; p++) {
        uint32_t n_in, boot, t0, t1;
        int n_start, n_finish;
        if (at + 8 > input + length) {
            fail("pil_in.bin ends early");
        }
        memcpy(&n_in, at, 4);
        memcpy(&boot, at + 4, 4);
        at += 8;
        if (n_in > 256u || at + n_in * sizeof(fw_can_frame_t) > input + length) {
            fail("a period's frames are cut off");
        }
        memcpy(in, at, n_in * sizeof(fw_can_frame_t));
        at += n_in * sizeof(fw_can_frame_t);
        t0 = ticks();
        n_start = fw_start_period(&state, out_start);
        fw_decode(&state, in, (int)n_in, &fb);
        fw_react(&state, &fb);
        if (state.mode == FW_MODE_INIT && config.boot_external) {
            if (boot == NO_BOOT_STEP) {
                fail("the firmware waits for the boot-up where the recorded run did not");
            }
            state.hb_boot_lost = 0; /* the host's boot-up master words it: its verdict is recorded */
            n_finish = fw_boot_period(&state, (int)boot, out_finish);
        } else {
            n_finish = fw_control(&state, &fb, out_finish);
        }
        t1 = ticks();
        put32((t1 - t0) & 0xFFFFFFu);
        put32((uint32_t)state.mode);
        put_frames(out_start, n_start);
        put_frames(out_finish, n_finish);
    }
    put32(stack_used());
    profile_stages();
    fd = sh_open("pil_out.bin", 5);
    if (fd < 0) {
        fail("cannot open pil_out.bin");
    }
    i = (uint32_t)(out_at - output);
    if (sh_transfer(0x05, fd, output, i) != 0) {
        fail("cannot write pil_out.bin");
    }
    sh_close(fd);
    sh_exit(0);
    return 0;
}

/* ---------------------------------------------------------------- start-up */
extern uint32_t __data_load, __data_start, __data_end, __bss_start, __bss_end;
void pil_reset(void);
void pil_fault(void);

void pil_reset(void)
{
    uint32_t *src = &__data_load, *dst = &__data_start;
    while (dst < &__data_end) {
        *dst++ = *src++;
    }
    for (dst = &__bss_start; dst < &__bss_end; dst++) {
        *dst = 0;
    }
    /* the FPU (CP10, CP11): full access, before any floating-point instruction */
    *(volatile uint32_t *)0xE000ED88u |= 0xFu << 20;
    __asm__ volatile("dsb\n\tisb" ::: "memory");
    (void)main();
    sh_exit(0);
}

void pil_fault(void)
{
    fail("hard fault");
}

__attribute__((section(".vectors"), used)) static const uintptr_t vectors[16] = {
    (uintptr_t)&__stack_top, (uintptr_t)pil_reset, (uintptr_t)pil_fault, (uintptr_t)pil_fault,
    (uintptr_t)pil_fault,    (uintptr_t)pil_fault, (uintptr_t)pil_fault, 0,
    0,                       0,                    0,                    (uintptr_t)pil_fault,
    (uintptr_t)pil_fault,    0,                    (uintptr_t)pil_fault, (uintptr_t)pil_fault,
};
