/* The firmware's own elementary functions: see fw_math.h and firmware_model/elementary.py (the same
 * constants, as hexadecimal literals, and the same operations in the same order). */
#include "fw_math.h"

#include <math.h>
#include <stdint.h>

/* pi/2 in three 33-bit parts, 2/pi; pi/2 and pi as a double and its remainder */
static const double PIO2_1 = 0x1.921fb544p+0;
static const double PIO2_2 = 0x1.0b4611a6p-34;
static const double PIO2_3 = 0x1.3198a2e037073p-69;
static const double INV_PIO2 = 0x1.45f306dc9c883p-1;
static const double PIO2_HI = 0x1.921fb54442d18p+0;
static const double PIO2_LO = 0x1.1a62633145c07p-54;
static const double PI_HI = 0x1.921fb54442d18p+1;
static const double PI_LO = 0x1.1a62633145c07p-53;

/* Taylor coefficients of sin (r^3 ... r^17), cos (r^4 ... r^18), atan (u^3 ... u^17) */
static const double S1 = -0x1.5555555555555p-3, S2 = 0x1.1111111111111p-7, S3 = -0x1.a01a01a01a01ap-13,
                    S4 = 0x1.71de3a556c734p-19, S5 = -0x1.ae64567f544e4p-26, S6 = 0x1.6124613a86d09p-33,
                    S7 = -0x1.ae7f3e733b81fp-41, S8 = 0x1.952c77030ad4ap-49;
static const double C2 = 0x1.5555555555555p-5, C3 = -0x1.6c16c16c16c17p-10, C4 = 0x1.a01a01a01a01ap-16,
                    C5 = -0x1.27e4fb7789f5cp-22, C6 = 0x1.1eed8eff8d898p-29, C7 = -0x1.93974a8c07c9dp-37,
                    C8 = 0x1.ae7f3e733b81fp-45, C9 = -0x1.6827863b97d97p-53;
static const double A1 = -0x1.5555555555555p-2, A2 = 0x1.999999999999ap-3, A3 = -0x1.2492492492492p-3,
                    A4 = 0x1.c71c71c71c71cp-4, A5 = -0x1.745d1745d1746p-4, A6 = 0x1.3b13b13b13b14p-4,
                    A7 = -0x1.1111111111111p-4, A8 = 0x1.e1e1e1e1e1e1ep-5;
/* atan(j/8), j = 0 ... 8, as hi + lo */
static const double ATAN_HI[9] = {
    0x0.0p+0,
    0x1.fd5ba9aac2f6ep-4,
    0x1.f5b75f92c80ddp-3,
    0x1.6f61941e4def1p-2,
    0x1.dac670561bb4fp-2,
    0x1.1e00babdefeb4p-1,
    0x1.4978fa3269ee1p-1,
    0x1.700a7c5784634p-1,
    0x1.921fb54442d18p-1,
};
static const double ATAN_LO[9] = {
    0x0.0p+0,
    -0x1.cd37686760c17p-59,
    0x1.8ab6e3cf7afbdp-57,
    -0x1.c63aae6f6e918p-56,
    0x1.a2b7f222f65e2p-56,
    -0x1.928df287a668fp-58,
    0x1.2419a87f2a458p-56,
    -0x1.8c34d25aadef6p-56,
    0x1.1a62633145c07p-55,
};

static double sin_kernel(double r, double z)
{
    return r + r * z * (S1 + z * (S2 + z * (S3 + z * (S4 + z * (S5 + z * (S6 + z * (S7 + z * S8)))))));
}

static double cos_kernel(double z)
{
    double hz = 0.5 * z;
    double w = 1.0 - hz;
    double q = C2 + z * (C3 + z * (C4 + z * (C5 + z * (C6 + z * (C7 + z * (C8 + z * C9))))));
    return w + (((1.0 - w) - hz) + z * z * q);
}

void fw_sincos(double x, double *s, double *c)
{
    double k, r, z, sk, ck;
    uint32_t q;
    if (!(x > -HUGE_VAL && x < HUGE_VAL)) {
        *s = (double)NAN;
        *c = (double)NAN;
        return;
    }
    k = nearbyint(x * INV_PIO2);
    r = ((x - k * PIO2_1) - k * PIO2_2) - k * PIO2_3;
    q = (uint32_t)(int32_t)k & 3u;
    z = r * r;
    sk = sin_kernel(r, z);
    ck = cos_kernel(z);
    switch (q) {
    case 0u: *s = sk; *c = ck; break;
    case 1u: *s = ck; *c = -sk; break;
    case 2u: *s = -sk; *c = -ck; break;
    default: *s = -ck; *c = sk; break;
    }
}

/* atan t for 0 <= t <= 1 */
static double atan01(double t)
{
    int j = (int)nearbyint(t * 8.0);
    double c = j * 0.125;
    double u = (t - c) / (1.0 + t * c);
    double z = u * u;
    double p = u * z * (A1 + z * (A2 + z * (A3 + z * (A4 + z * (A5 + z * (A6 + z * (A7 + z * A8)))))));
    return ATAN_HI[j] + ((u + p) + ATAN_LO[j]);
}

double fw_atan2(double y, double x)
{
    double ay, ax, a;
    int neg_x;
    if (y != y || x != x) {
        return (double)NAN;
    }
    ay = fabs(y);
    ax = fabs(x);
    neg_x = x < 0.0 || (x == 0.0 && signbit(x));
    if (ay == 0.0) {
        a = neg_x ? PI_HI : 0.0;
    } else if (ax == 0.0) {
        a = PIO2_HI;
    } else if (ax == HUGE_VAL) {
        if (neg_x) {
            a = ay == HUGE_VAL ? 0.75 * PI_HI : PI_HI;
        } else {
            a = ay == HUGE_VAL ? 0.25 * PI_HI : 0.0;
        }
    } else if (ay == HUGE_VAL) {
        a = PIO2_HI;
    } else {
        a = ay <= ax ? atan01(ay / ax) : PIO2_HI - (atan01(ax / ay) - PIO2_LO);
        if (neg_x) {
            a = PI_HI - (a - PI_LO);
        }
    }
    return (y < 0.0 || (y == 0.0 && signbit(y))) ? -a : a;
}

double fw_acos(double x)
{
    if (!(x >= -1.0 && x <= 1.0)) {
        return (double)NAN;
    }
    return fw_atan2(sqrt((1.0 - x) * (1.0 + x)), x);
}

/* ---------------------------------------------------------------- single precision */
static const float LOG2E_F = 0x1.715476p+0f;
static const float LN2_HI_F = 0x1.62e4p-1f; /* 16 bits: k * LN2_HI_F is exact for |k| < 2^8 */
static const float LN2_LO_F = 0x1.7f7d1cp-20f;
static const float E2 = 0x1p-1f, E3 = 0x1.555556p-3f, E4 = 0x1.555556p-5f, E5 = 0x1.111112p-7f,
                   E6 = 0x1.6c16c2p-10f, E7 = 0x1.a01a02p-13f;
static const float T1 = 0x1.555556p-2f, T2 = 0x1.99999ap-3f, T3 = 0x1.24924ap-3f, T4 = 0x1.c71c72p-4f,
                   T5 = 0x1.745d18p-4f, T6 = 0x1.3b13b2p-4f, T7 = 0x1.111112p-4f;

float fw_expf(float x)
{
    float k, r, p;
    if (x != x) {
        return x;
    }
    if (x < -87.0f) {
        return 0.0f;
    }
    if (x > 88.0f) {
        return INFINITY;
    }
    k = nearbyintf(x * LOG2E_F);
    r = (x - k * LN2_HI_F) - k * LN2_LO_F;
    p = 1.0f + r * (1.0f + r * (E2 + r * (E3 + r * (E4 + r * (E5 + r * (E6 + r * E7))))));
    return ldexpf(p, (int)k);
}

float fw_log1pf(float u)
{
    float s = u / (2.0f + u);
    float z = s * s;
    float p = s * z * (T1 + z * (T2 + z * (T3 + z * (T4 + z * (T5 + z * (T6 + z * T7))))));
    return 2.0f * (s + p);
}

float fw_tanhf(float x)
{
    float e = fw_expf(-2.0f * fabsf(x));
    float t = (1.0f - e) / (1.0f + e);
    return x < 0.0f ? -t : t;
}

double fw_f32(double v)
{
    return (double)(float)v;
}
