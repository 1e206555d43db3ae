/* Tight C loop over a recorded closed-loop trajectory (benchmarks/step_cost.py).
 * usage: bench TRAJ.bin ROWS PASSES [START] -> per pass "pass ns_per_step"; last "calls N sum".
 * Each pass restarts the controller (init) and replays the rows in order, so the Newton warm
 * starts and adaptive parameters evolve exactly as in the recorded closed loop; rows before
 * START are replayed untimed (they bring the controller to its state at START). */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "NAME.h"

#define NX NAME_UPPER_NX

int main(int argc, char **argv)
{
    FILE *f;
    long rows, passes, p, k, have, start;
    double *data, acc = 0;
    NAME_state st;
    NAME_real x[NX], u = 0;
    struct timespec a, b;
    int j;

    if (argc < 4) {
        return 2;
    }
    f = fopen(argv[1], "rb");
    if (!f) {
        return 2;
    }
    rows = atol(argv[2]);
    passes = atol(argv[3]);
    start = argc > 4 ? atol(argv[4]) : 0;
    data = malloc(sizeof(double) * (size_t)rows * (NX + 1));
    have = (long)fread(data, sizeof(double) * (NX + 1), (size_t)rows, f);
    fclose(f);
    if (have < rows) {
        rows = have;
    }
    if (start >= rows) {
        start = 0;
    }
    for (p = 0; p < passes; ++p) {
        NAME_init(&st);
        for (k = 0; k < start; ++k) {
            const double *r = data + k * (NX + 1);
            for (j = 0; j < NX; ++j) {
                x[j] = r[1 + j];
            }
            NAME_step(&st, r[0], x, &u);
        }
        clock_gettime(CLOCK_MONOTONIC, &a);
        for (k = start; k < rows; ++k) {
            const double *r = data + k * (NX + 1);
            for (j = 0; j < NX; ++j) {
                x[j] = r[1 + j];
            }
            NAME_step(&st, r[0], x, &u);
            acc += u;
        }
        clock_gettime(CLOCK_MONOTONIC, &b);
        printf("pass %.3f\n", ((b.tv_sec - a.tv_sec) * 1e9 + (b.tv_nsec - a.tv_nsec)) / (rows - start));
    }
    printf("calls %ld %.17g\n", (rows - start) * passes, acc);
    free(data);
    return 0;
}
