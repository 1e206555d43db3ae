/* Glue between the fuzz/sanitizer drivers and one generated controller.
 *
 * Compile with  -I<build dir> -DCTRL=<name> -DCTRL_UP=<NAME> -DCTRL_HEADER='"<name>.h"'
 * and -DCTRL_REF=1 when the controller takes y_d at run time (`reference: input`), -DCTRL_NA=1
 * when it has Newton warm starts (st.a[]). */
#ifndef CTRL_GLUE_H
#define CTRL_GLUE_H

#include CTRL_HEADER

#define GLUE_(a, b) a##b
#define GLUE(a, b) GLUE_(a, b)
#define CTRL_FN(suffix) GLUE(CTRL, suffix)
#define CTRL_MACRO(suffix) GLUE(CTRL_UP, suffix)

typedef GLUE(CTRL, _real) ctrl_real;
typedef GLUE(CTRL, _state) ctrl_state;

#define CTRL_NX CTRL_MACRO(_NX)
#define CTRL_NI CTRL_MACRO(_NI)
#define CTRL_N CTRL_MACRO(_N)
#define CTRL_NAW CTRL_MACRO(_NA)
#define CTRL_SAMPLE_TIME CTRL_MACRO(_SAMPLE_TIME)
#define CTRL_OK CTRL_MACRO(_OK)
#define CTRL_NEWTON 3 /* highest return code; <NAME>_NEWTON exists only with implicit steps */

#ifndef CTRL_REF
#define CTRL_REF 0
#endif
#ifndef CTRL_NA
#define CTRL_NA 0
#endif

#if CTRL_REF
#define CTRL_NYD CTRL_MACRO(_NYD)
#define CTRL_STEP(st, t, yd, x, u) CTRL_FN(_step_ref)((st), (t), (yd), (x), (u))
#define CTRL_DERIVATIVE(st, t, yd, x, d, u) CTRL_FN(_derivative)((st), (t), (yd), (x), (d), (u))
#else
#define CTRL_NYD 1
#define CTRL_STEP(st, t, yd, x, u) ((void)(yd), CTRL_FN(_step)((st), (t), (x), (u)))
#define CTRL_DERIVATIVE(st, t, yd, x, d, u) ((void)(yd), CTRL_FN(_derivative)((st), (t), (x), (d), (u)))
#endif

#endif /* CTRL_GLUE_H */
