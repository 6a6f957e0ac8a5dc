/* The firmware's own elementary functions (firmware_model/elementary.py, operation for operation).
 *
 * The last bits of a C library's sin or atan2 differ between libraries (glibc on the host, newlib on
 * the Cortex-M4); these are built from +, -, *, / and sqrt alone, which are exactly rounded IEEE
 * operations everywhere once fused multiply-add is off (-ffp-contract=off), so model, host build and
 * target build compute the same bits. Double: sin, cos, atan2, acos; single: exp, log1p, tanh.
 */
#ifndef FW_MATH_H
#define FW_MATH_H

/* sin x and cos x (rad) at once; NaN for a non-finite x */
void fw_sincos(double x, double *s, double *c);
/* the angle of (x, y) in (-pi, pi], C99 atan2 semantics for signed zeros and infinities */
double fw_atan2(double y, double x);
/* acos x in [0, pi] for -1 <= x <= 1, NaN outside */
double fw_acos(double x);
/* exp x in single precision: 0 below -87, +inf above 88 */
float fw_expf(float x);
/* log(1 + u) in single precision for 0 <= u <= 1 */
float fw_log1pf(float u);
/* tanh x in single precision */
float fw_tanhf(float x);
/* the nearest float of a double (round to nearest even), held in a double: the model's
 * projection.to_float32 */
double fw_f32(double v);

#endif
