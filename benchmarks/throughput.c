/* Machine throughput for the arithmetic limit (benchmarks/step_cost.py): ns per floating-point
 * add/mul in dependent and independent chains, per division, and per libm call (independent
 * arguments: throughput; chained: latency). Prints "name ns_per_op" lines; median of 5 runs. */
#define _POSIX_C_SOURCE 199309L
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

static double now(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec * 1e9 + ts.tv_nsec;
}

static volatile double sink;
static volatile double va = 0.999999, vb = 1e-7;
#define NARR 1024
static double arr[NARR];

static int cmp(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static double med5(double *v)
{
    qsort(v, 5, sizeof *v, cmp);
    return v[2];
}

static double dep_muladd(long n)
{
    double a = va, b = vb, x = 0.5, t0 = now();
    long i;
    for (i = 0; i < n; ++i) {
        x = x * a + b;
    }
    sink = x;
    return (now() - t0) / (2.0 * n);
}

static double ind_muladd(long n)
{
    double a = va, b = vb, x0 = 0.1, x1 = 0.2, x2 = 0.3, x3 = 0.4, x4 = 0.5, x5 = 0.6, x6 = 0.7,
           x7 = 0.8, t0 = now();
    long i;
    for (i = 0; i < n; ++i) {
        x0 = x0 * a + b; x1 = x1 * a + b; x2 = x2 * a + b; x3 = x3 * a + b;
        x4 = x4 * a + b; x5 = x5 * a + b; x6 = x6 * a + b; x7 = x7 * a + b;
    }
    sink = x0 + x1 + x2 + x3 + x4 + x5 + x6 + x7;
    return (now() - t0) / (16.0 * n);
}

static double dep_div(long n)
{
    double a = va, x = 0.5, t0 = now();
    long i;
    for (i = 0; i < n; ++i) {
        x = a / x;
    }
    sink = x;
    return (now() - t0) / n;
}

static double ind_div(long n)
{
    double a = va, t0 = now(), s = 0;
    long i;
    for (i = 0; i < n; ++i) {
        s += a / arr[i & (NARR - 1)];
    }
    sink = s;
    return (now() - t0) / n;
}

#define CALL_BENCH(NAME, EXPR_IND, EXPR_DEP, X0)                                   \
    static double ind_##NAME(long n)                                               \
    {                                                                              \
        double s = 0, t0 = now(), v;                                               \
        long i;                                                                    \
        for (i = 0; i < n; ++i) {                                                  \
            v = arr[i & (NARR - 1)];                                               \
            s += EXPR_IND;                                                         \
        }                                                                          \
        sink = s;                                                                  \
        return (now() - t0) / n;                                                   \
    }                                                                              \
    static double dep_##NAME(long n)                                               \
    {                                                                              \
        double v = X0, t0 = now();                                                 \
        long i;                                                                    \
        for (i = 0; i < n; ++i) {                                                  \
            v = EXPR_DEP;                                                          \
        }                                                                          \
        sink = v;                                                                  \
        return (now() - t0) / n;                                                   \
    }

CALL_BENCH(exp, exp(v), exp(v) * 0.3, 0.5)
CALL_BENCH(sin, sin(v), sin(v) + 0.4, 0.5)
CALL_BENCH(cos, cos(v), cos(v) * 0.9, 0.5)
CALL_BENCH(tanh, tanh(v), tanh(v) + 0.3, 0.5)
CALL_BENCH(atanh, atanh(v), atanh(v) * 0.5, 0.5)
CALL_BENCH(pow, pow(v + 1.0, 0.6), pow(v, 0.6) * 0.99, 0.5)
CALL_BENCH(sqrt, sqrt(v + 1.0), sqrt(v) * 0.99 + 0.01, 0.5)
CALL_BENCH(log, log(v + 1.0), log(v + 1.0) + 0.5, 0.5)

typedef double (*bench)(long);

int main(int argc, char **argv)
{
    long n = argc > 1 ? atol(argv[1]) : 20000000L;
    const char *names[] = {"dep_muladd", "ind_muladd", "dep_div", "ind_div", "ind_exp",
                           "dep_exp", "ind_sin", "dep_sin", "ind_cos", "dep_cos", "ind_tanh",
                           "dep_tanh", "ind_atanh", "dep_atanh", "ind_pow", "dep_pow",
                           "ind_sqrt", "dep_sqrt", "ind_log", "dep_log"};
    bench fns[] = {dep_muladd, ind_muladd, dep_div, ind_div, ind_exp, dep_exp, ind_sin, dep_sin,
                   ind_cos, dep_cos, ind_tanh, dep_tanh, ind_atanh, dep_atanh, ind_pow, dep_pow,
                   ind_sqrt, dep_sqrt, ind_log, dep_log};
    int k, r;
    for (k = 0; k < NARR; ++k) {
        arr[k] = -0.9 + 1.8 * (k * 0.6180339887 - (long)(k * 0.6180339887));
        if (arr[k] == 0.0) {
            arr[k] = 0.25;
        }
    }
    for (k = 0; k < (int)(sizeof fns / sizeof fns[0]); ++k) {
        double v[5];
        long m = (k < 2) ? n : n / 10;
        for (r = 0; r < 5; ++r) {
            v[r] = fns[k](m);
        }
        printf("%s %.4f\n", names[k], med5(v));
    }
    return 0;
}
