/* libFuzzer target for the step function of one generated controller
 * (tests/test_static_dynamic.py builds and runs it for a bounded time).
 *
 * Input bytes = t | x[NX] | (yd[N+1] for `reference: input`) | raw bytes of the whole state
 * struct (theta, warm starts, filter, last_u, primed, ... anything, including NaN, inf and
 * denormals), zero padded when short. Two consecutive steps and one derivative call are made
 * (the second step sees the state the first one left). Asserted, with abort() otherwise:
 * every returned u is finite, every status is in OK..NEWTON and equals st.status; the
 * sanitizers (-fsanitize=fuzzer,address,undefined) catch crashes and UB.
 *
 * Build and run longer by hand (from a build directory DIR of controller NAME):
 *   clang -std=c99 -g -O1 -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all \
 *       -I DIR -I tests/fuzz -DCTRL=NAME -DCTRL_UP=UPPERNAME -DCTRL_HEADER='"NAME.h"' \
 *       [-DCTRL_NA=1] tests/fuzz/fuzz_step.c DIR/NAME.c -lm -o fuzz_NAME
 *   mkdir -p corpus && ./fuzz_NAME -max_total_time=3600 corpus
 *
 * Without libFuzzer, -DFXT_RANDOM_DRIVER adds a main() feeding FXT_RUNS pseudo-random
 * inputs (a fixed-seed xorshift; mix of raw bytes and plausible values). */
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "ctrl_glue.h"

#define IN_REALS (1 + CTRL_NX + (CTRL_REF ? CTRL_NYD : 0))
#define IN_SIZE (IN_REALS * sizeof(ctrl_real) + sizeof(ctrl_state))

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

static void check(int status, const ctrl_state *st, ctrl_real u)
{
    if (!isfinite(u) || status < CTRL_OK || status > CTRL_NEWTON || status != st->status) {
        abort();
    }
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    unsigned char buf[IN_SIZE];
    ctrl_real in[IN_REALS];
    ctrl_real yd[CTRL_NYD];
    ctrl_real dstate[CTRL_NI];
    ctrl_state st;
    ctrl_real u = (ctrl_real)0;
    ctrl_real t;
    int status;

    memset(buf, 0, sizeof buf);
    memcpy(buf, data, size < sizeof buf ? size : sizeof buf);
    memcpy(in, buf, sizeof in);
    memcpy(&st, buf + sizeof in, sizeof st);
    memset(yd, 0, sizeof yd);
#if CTRL_REF
    memcpy(yd, in + 1 + CTRL_NX, sizeof yd);
#endif
    t = in[0];
    status = CTRL_STEP(&st, t, yd, in + 1, &u);
    check(status, &st, u);
    status = CTRL_STEP(&st, t + CTRL_SAMPLE_TIME, yd, in + 1, &u);
    check(status, &st, u);
    status = CTRL_DERIVATIVE(&st, t, yd, in + 1, dstate, &u);
    check(status, &st, u);
    return 0;
}

#ifdef FXT_RANDOM_DRIVER
#ifndef FXT_RUNS
#define FXT_RUNS 200000
#endif
static uint64_t rng_state = 0x9E3779B97F4A7C15u;

static uint64_t next_random(void)
{
    rng_state ^= rng_state << 13;
    rng_state ^= rng_state >> 7;
    rng_state ^= rng_state << 17;
    return rng_state;
}

int main(void)
{
    static unsigned char data[IN_SIZE];
    long run;
    size_t k;

    for (run = 0; run < FXT_RUNS; ++run) {
        for (k = 0; k < sizeof data; ++k) {
            data[k] = (unsigned char)(next_random() & 0xFFu);
        }
        if (run % 2 == 0) { /* plausible reals instead of raw bytes in the leading values */
            ctrl_real v[IN_REALS];
            for (k = 0; k < IN_REALS; ++k) {
                v[k] = (ctrl_real)((double)(int64_t)(next_random() % 2001u) / 500.0 - 2.0);
            }
            memcpy(data, v, sizeof v);
        }
        (void)LLVMFuzzerTestOneInput(data, sizeof data);
    }
    return 0;
}
#endif
