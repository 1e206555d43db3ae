/* Sanitizer driver (tests/test_static_dynamic.py): replays a script of samples through one
 * generated controller built with -fsanitize=address,undefined -fno-sanitize-recover=all.
 *
 * Script lines (whitespace separated, numbers as accepted by strtod, so "nan", "inf" work):
 *   S t x_1 .. x_NX [yd_0 .. yd_N]   one call of the step function; prints "status u"
 *   D t x_1 .. x_NX [yd_0 .. yd_N]   one call of the derivative; prints "status u"
 *   W v                               set every Newton warm start st.a[k] to v
 *   T v                               set every theta_i to v
 *   L v                               set last_u to v
 *   R                                 re-initialise the state
 * Exit status 0 after the whole script; 2 on a malformed script; 3 on a non-finite output
 * or a status out of range (the sanitizers abort by themselves on any report). */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "ctrl_glue.h"

static int read_reals(char **cursor, ctrl_real *dst, int count)
{
    int k;

    for (k = 0; k < count; ++k) {
        char *end;
        double v = strtod(*cursor, &end);
        if (end == *cursor) {
            return 0;
        }
        dst[k] = (ctrl_real)v;
        *cursor = end;
    }
    return 1;
}

int main(int argc, char **argv)
{
    static char line[8192];
    FILE *in;
    ctrl_state st;
    long lineno = 0;

    if (argc != 2) {
        fprintf(stderr, "usage: %s SCRIPT\n", argv[0]);
        return 2;
    }
    in = fopen(argv[1], "r");
    if (in == NULL) {
        perror(argv[1]);
        return 2;
    }
    CTRL_FN(_init)(&st);
    while (fgets(line, (int)sizeof line, in) != NULL) {
        char *cur = line + 1;
        ctrl_real tx[1 + CTRL_NX];
        ctrl_real yd[CTRL_NYD];
        ctrl_real dstate[CTRL_NI];
        ctrl_real u = (ctrl_real)0;
        ctrl_real v;
        int status;
        int k;

        ++lineno;
        memset(yd, 0, sizeof yd);
        switch (line[0]) {
        case 'S':
        case 'D':
            if (!read_reals(&cur, tx, 1 + CTRL_NX) || (CTRL_REF && !read_reals(&cur, yd, CTRL_NYD))) {
                fprintf(stderr, "line %ld: malformed sample\n", lineno);
                return 2;
            }
            if (line[0] == 'S') {
                status = CTRL_STEP(&st, tx[0], yd, tx + 1, &u);
            } else {
                status = CTRL_DERIVATIVE(&st, tx[0], yd, tx + 1, dstate, &u);
            }
            printf("%d %.17g\n", status, (double)u);
            if (!isfinite(u) || status < 0 || status > CTRL_NEWTON || status != st.status) {
                fprintf(stderr, "line %ld: status %d, u = %g\n", lineno, status, (double)u);
                return 3;
            }
            break;
        case 'W':
        case 'T':
        case 'L':
            if (!read_reals(&cur, &v, 1)) {
                fprintf(stderr, "line %ld: malformed value\n", lineno);
                return 2;
            }
            if (line[0] == 'L') {
                st.last_u = v;
            } else if (line[0] == 'T') {
                for (k = 0; k < CTRL_N; ++k) {
                    st.theta[k] = v;
                }
            } else {
#if CTRL_NA
                for (k = 0; k < CTRL_NAW; ++k) {
                    st.a[k] = v;
                }
#endif
            }
            break;
        case 'R':
            CTRL_FN(_init)(&st);
            break;
        default:
            break;
        }
    }
    fclose(in);
    return 0;
}
