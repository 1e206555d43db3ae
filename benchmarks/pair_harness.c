/* Two controllers of one spec in one executable (benchmarks/step_cost.py): fxtgen's C (NAME)
 * and the same template with CasADi's C of the kernels (NAME_cg), stepped over the same recorded
 * closed loop in alternating passes.
 * usage: pair TRAJ.bin ROWS PASSES START WHICH (WHICH: both, fx, cg)
 * -> "pass fx|cg ns_per_step" per pass; "calls N" and "maxdu D" (largest |u_fx - u_cg|). */
#define _POSIX_C_SOURCE 199309L
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include "NAME.h"
#include "NAME_cg.h"

#define NX NAME_UPPER_NX

static double run_fx(const double *data, long rows, long start, double *u_out)
{
    NAME_state st;
    NAME_real x[NX], u = 0;
    struct timespec a, b;
    long k;
    int j;

    NAME_init(&st);
    for (k = 0; k < rows; ++k) {
        const double *r = data + k * (NX + 1);
        if (k == start) {
            clock_gettime(CLOCK_MONOTONIC, &a);
        }
        for (j = 0; j < NX; ++j) {
            x[j] = (NAME_real)r[1 + j];
        }
        NAME_step(&st, (NAME_real)r[0], x, &u);
        u_out[k] = (double)u;
    }
    clock_gettime(CLOCK_MONOTONIC, &b);
    return ((b.tv_sec - a.tv_sec) * 1e9 + (b.tv_nsec - a.tv_nsec)) / (double)(rows - start);
}

static double run_cg(const double *data, long rows, long start, double *u_out)
{
    NAME_cg_state st;
    NAME_cg_real x[NX], u = 0;
    struct timespec a, b;
    long k;
    int j;

    NAME_cg_init(&st);
    for (k = 0; k < rows; ++k) {
        const double *r = data + k * (NX + 1);
        if (k == start) {
            clock_gettime(CLOCK_MONOTONIC, &a);
        }
        for (j = 0; j < NX; ++j) {
            x[j] = (NAME_cg_real)r[1 + j];
        }
        NAME_cg_step(&st, (NAME_cg_real)r[0], x, &u);
        u_out[k] = (double)u;
    }
    clock_gettime(CLOCK_MONOTONIC, &b);
    return ((b.tv_sec - a.tv_sec) * 1e9 + (b.tv_nsec - a.tv_nsec)) / (double)(rows - start);
}

int main(int argc, char **argv)
{
    FILE *f;
    long rows, passes, p, k, have, start;
    double *data, *u1, *u2, maxdu = 0;
    const char *which;

    if (argc < 6) {
        return 2;
    }
    f = fopen(argv[1], "rb");
    if (!f) {
        return 2;
    }
    rows = atol(argv[2]);
    passes = atol(argv[3]);
    start = atol(argv[4]);
    which = argv[5];
    data = malloc(sizeof(double) * (size_t)rows * (NX + 1));
    u1 = calloc((size_t)rows, sizeof(double));
    u2 = calloc((size_t)rows, sizeof(double));
    have = (long)fread(data, sizeof(double) * (NX + 1), (size_t)rows, f);
    fclose(f);
    if (have < rows) {
        rows = have;
    }
    if (start >= rows) {
        start = 0;
    }
    for (p = 0; p < passes; ++p) {
        if (strcmp(which, "cg") != 0) {
            printf("pass fx %.3f\n", run_fx(data, rows, start, u1));
        }
        if (strcmp(which, "fx") != 0) {
            printf("pass cg %.3f\n", run_cg(data, rows, start, u2));
        }
    }
    if (strcmp(which, "both") == 0) {
        for (k = 0; k < rows; ++k) {
            double d = fabs(u1[k] - u2[k]);
            if (!(d <= maxdu)) {
                maxdu = d;
            }
        }
    }
    printf("calls %ld\nmaxdu %.17g\n", (rows - start) * passes, maxdu);
    free(data);
    free(u1);
    free(u2);
    return 0;
}
