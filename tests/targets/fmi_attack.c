/* Hostile FMI master for the FMUs of fxtgen (tests/targets/test_fmu_hostile.py): loads the
 * controller and the plant FMU (built with AddressSanitizer) and calls them the way a careless or
 * hostile master would; under FMI 2.0 with calloc/free as the allocator (so that ASan sees every
 * block; FMI 3.0 FMUs allocate with calloc themselves). Prints one "what status" line per call;
 * the test compares them with OK / Error. Compiled with -DFMI_VERSION=2 or 3: the calls below
 * are written once, through the small wrappers of each version.
 * Usage: fmi_attack CONTROLLER.so GUID PLANT.so GUID SAMPLE_TIME VR_U */
#include <dlfcn.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#if FMI_VERSION == 3
#include "fmi3Functions.h"
#define PREFIX "fmi3"
typedef fmi3Instance component;
typedef fmi3FMUState fmu_state;
typedef fmi3ValueReference vref;
typedef fmi3Int32 integer;
typedef fmi3Byte byte;
#define FMI_OK fmi3OK
typedef fmi3FreeInstanceTYPE free_instance_t;
typedef fmi3ExitInitializationModeTYPE exit_t;
typedef fmi3TerminateTYPE terminate_t;
typedef fmi3ResetTYPE reset_t;
typedef fmi3GetFMUStateTYPE get_state_t;
typedef fmi3SetFMUStateTYPE set_state_t;
typedef fmi3FreeFMUStateTYPE free_state_t;
typedef fmi3SerializedFMUStateSizeTYPE size_t_;
typedef fmi3SerializeFMUStateTYPE serialize_t;
typedef fmi3DeserializeFMUStateTYPE deserialize_t;
typedef fmi3SetDebugLoggingTYPE debug_t;
#else
#include "fmi2Functions.h"
#define PREFIX "fmi2"
typedef fmi2Component component;
typedef fmi2FMUstate fmu_state;
typedef fmi2ValueReference vref;
typedef fmi2Integer integer;
typedef fmi2Byte byte;
#define FMI_OK fmi2OK
typedef fmi2FreeInstanceTYPE free_instance_t;
typedef fmi2ExitInitializationModeTYPE exit_t;
typedef fmi2TerminateTYPE terminate_t;
typedef fmi2ResetTYPE reset_t;
typedef fmi2GetFMUstateTYPE get_state_t;
typedef fmi2SetFMUstateTYPE set_state_t;
typedef fmi2FreeFMUstateTYPE free_state_t;
typedef fmi2SerializedFMUstateSizeTYPE size_t_;
typedef fmi2SerializeFMUstateTYPE serialize_t;
typedef fmi2DeSerializeFMUstateTYPE deserialize_t;
typedef fmi2SetDebugLoggingTYPE debug_t;
#endif

typedef struct {
    void *so;
    const char *guid;
    free_instance_t *free_instance;
    exit_t *exit_init;
    terminate_t *terminate;
    reset_t *reset;
    get_state_t *get_state;
    set_state_t *set_state;
    free_state_t *free_state;
    size_t_ *ser_size;
    serialize_t *serialize;
    deserialize_t *deserialize;
    debug_t *debug;
#if FMI_VERSION == 3
    fmi3InstantiateCoSimulationTYPE *instantiate;
    fmi3InstantiateModelExchangeTYPE *instantiate_me;
    fmi3EnterInitializationModeTYPE *enter;
    fmi3GetFloat64TYPE *get_real;
    fmi3SetFloat64TYPE *set_real;
    fmi3GetInt32TYPE *get_integer;
    fmi3DoStepTYPE *do_step;
    fmi3GetNumberOfContinuousStatesTYPE *n_states;
    fmi3EnterEventModeTYPE *event_mode;
#else
    fmi2InstantiateTYPE *instantiate;
    fmi2SetupExperimentTYPE *setup;
    fmi2EnterInitializationModeTYPE *enter;
    fmi2GetRealTYPE *get_real;
    fmi2SetRealTYPE *set_real;
    fmi2GetIntegerTYPE *get_integer;
    fmi2DoStepTYPE *do_step;
    fmi2GetRealStatusTYPE *real_status;
    fmi2CancelStepTYPE *cancel;
#endif
} fmu;

static void *sym(void *so, const char *name)
{
    void *p = dlsym(so, name);
    if (p == NULL) {
        fprintf(stderr, "missing %s\n", name);
        exit(2);
    }
    return p;
}

/* ---- the calls of each version, under one name ---- */
#if FMI_VERSION == 3
static void logger(fmi3InstanceEnvironment env, fmi3Status status, fmi3String category,
                   fmi3String message)
{
    (void)env; (void)status; (void)category; (void)message;
}

static component instantiate(const fmu *f, const char *name, const char *guid)
{
    return f->instantiate(name, guid, "", fmi3False, fmi3False, fmi3False, fmi3False, NULL, 0,
                          NULL, logger, NULL);
}

static int setup(const fmu *f, component c, double t0)
{
    return f->enter(c, fmi3False, 0.0, t0, fmi3False, 0.0);
}

static int enter(const fmu *f, component c)
{
    return f->enter(c, fmi3False, 0.0, 0.0, fmi3False, 0.0);
}

static int start(const fmu *f, component c)
{
    return setup(f, c, 0.0) == FMI_OK && f->exit_init(c) == FMI_OK;
}

static int get_real(const fmu *f, component c, const vref *vr, size_t n, double *v)
{
    return f->get_real(c, vr, n, v, n);
}

static int set_real(const fmu *f, component c, const vref *vr, size_t n, const double *v)
{
    return f->set_real(c, vr, n, v, n);
}

static int get_integer(const fmu *f, component c, const vref *vr, size_t n, integer *v)
{
    return f->get_integer(c, vr, n, v, n);
}

static int do_step(const fmu *f, component c, double t, double h)
{
    fmi3Boolean event, stop, early;
    fmi3Float64 last;

    return f->do_step(c, t, h, fmi3True, &event, &stop, &early, &last);
}

/* FMI 3 has no status queries: a function the FMU does not provide instead. */
static int real_status(const fmu *f, component c, double *v)
{
    size_t n;

    (void)v;
    return f->n_states(c, &n);
}

static int cancel(const fmu *f, component c)
{
    return f->event_mode(c);
}
#else
static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status,
                   fmi2String category, fmi2String message, ...)
{
    (void)env; (void)name; (void)status; (void)category; (void)message;
}

static const fmi2CallbackFunctions CB = {logger, calloc, free, NULL, NULL};

static component instantiate(const fmu *f, const char *name, const char *guid)
{
    return f->instantiate(name, fmi2CoSimulation, guid, "", &CB, fmi2False, fmi2False);
}

static int setup(const fmu *f, component c, double t0)
{
    return f->setup(c, fmi2False, 0.0, t0, fmi2False, 0.0);
}

static int enter(const fmu *f, component c)
{
    return f->enter(c);
}

static int start(const fmu *f, component c)
{
    return setup(f, c, 0.0) == FMI_OK && f->enter(c) == FMI_OK && f->exit_init(c) == FMI_OK;
}

static int get_real(const fmu *f, component c, const vref *vr, size_t n, double *v)
{
    return f->get_real(c, vr, n, v);
}

static int set_real(const fmu *f, component c, const vref *vr, size_t n, const double *v)
{
    return f->set_real(c, vr, n, v);
}

static int get_integer(const fmu *f, component c, const vref *vr, size_t n, integer *v)
{
    return f->get_integer(c, vr, n, v);
}

static int do_step(const fmu *f, component c, double t, double h)
{
    return f->do_step(c, t, h, fmi2True);
}

static int real_status(const fmu *f, component c, double *v)
{
    return f->real_status(c, fmi2LastSuccessfulTime, v);
}

static int cancel(const fmu *f, component c)
{
    return f->cancel(c);
}
#endif

static fmu load(const char *path, const char *guid)
{
    fmu f;
    f.so = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (f.so == NULL) {
        fprintf(stderr, "%s\n", dlerror());
        exit(2);
    }
    f.guid = guid;
    *(void **)&f.free_instance = sym(f.so, PREFIX "FreeInstance");
    *(void **)&f.exit_init = sym(f.so, PREFIX "ExitInitializationMode");
    *(void **)&f.terminate = sym(f.so, PREFIX "Terminate");
    *(void **)&f.reset = sym(f.so, PREFIX "Reset");
    *(void **)&f.debug = sym(f.so, PREFIX "SetDebugLogging");
    *(void **)&f.enter = sym(f.so, PREFIX "EnterInitializationMode");
    *(void **)&f.get_real = sym(f.so, FMI_VERSION == 3 ? "fmi3GetFloat64" : "fmi2GetReal");
    *(void **)&f.set_real = sym(f.so, FMI_VERSION == 3 ? "fmi3SetFloat64" : "fmi2SetReal");
    *(void **)&f.get_integer = sym(f.so, FMI_VERSION == 3 ? "fmi3GetInt32" : "fmi2GetInteger");
    *(void **)&f.do_step = sym(f.so, PREFIX "DoStep");
#if FMI_VERSION == 3
    *(void **)&f.instantiate = sym(f.so, "fmi3InstantiateCoSimulation");
    *(void **)&f.instantiate_me = sym(f.so, "fmi3InstantiateModelExchange");
    *(void **)&f.get_state = sym(f.so, "fmi3GetFMUState");
    *(void **)&f.set_state = sym(f.so, "fmi3SetFMUState");
    *(void **)&f.free_state = sym(f.so, "fmi3FreeFMUState");
    *(void **)&f.ser_size = sym(f.so, "fmi3SerializedFMUStateSize");
    *(void **)&f.serialize = sym(f.so, "fmi3SerializeFMUState");
    *(void **)&f.deserialize = sym(f.so, "fmi3DeserializeFMUState");
    *(void **)&f.n_states = sym(f.so, "fmi3GetNumberOfContinuousStates");
    *(void **)&f.event_mode = sym(f.so, "fmi3EnterEventMode");
#else
    *(void **)&f.instantiate = sym(f.so, "fmi2Instantiate");
    *(void **)&f.setup = sym(f.so, "fmi2SetupExperiment");
    *(void **)&f.get_state = sym(f.so, "fmi2GetFMUstate");
    *(void **)&f.set_state = sym(f.so, "fmi2SetFMUstate");
    *(void **)&f.free_state = sym(f.so, "fmi2FreeFMUstate");
    *(void **)&f.ser_size = sym(f.so, "fmi2SerializedFMUstateSize");
    *(void **)&f.serialize = sym(f.so, "fmi2SerializeFMUstate");
    *(void **)&f.deserialize = sym(f.so, "fmi2DeSerializeFMUstate");
    *(void **)&f.real_status = sym(f.so, "fmi2GetRealStatus");
    *(void **)&f.cancel = sym(f.so, "fmi2CancelStep");
#endif
    return f;
}

static component running(const fmu *f)
{
    component c = instantiate(f, "attack", f->guid);
    if (c == NULL || !start(f, c)) {
        fprintf(stderr, "cannot start %s\n", f->guid);
        exit(2);
    }
    return c;
}

static void report(const char *what, int status)
{
    printf("%s %d\n", what, status);
}

int main(int argc, char **argv)
{
    fmu ctrl, plant;
    component c, p, fresh;
    fmu_state cs = NULL, ps = NULL, s2 = NULL;
    double h, v[4], nan_v = NAN;
    unsigned int u_vr;
    vref vr0 = 0, vru;
    integer iv;
    size_t size = 0, k;
    byte *blob, *bad;
    int st;

    if (argc != 7) {
        return 2;
    }
    ctrl = load(argv[1], argv[2]);
    plant = load(argv[3], argv[4]);
    h = atof(argv[5]);
    u_vr = (unsigned int)atoi(argv[6]);
    vru = u_vr;

    /* the NULL component, in every function that takes one */
    report("null_setup", setup(&ctrl, NULL, 0.0));
    report("null_enter", enter(&ctrl, NULL));
    report("null_exit", ctrl.exit_init(NULL));
    report("null_terminate", ctrl.terminate(NULL));
    report("null_reset", ctrl.reset(NULL));
    report("null_get_real", get_real(&ctrl, NULL, &vru, 1, v));
    report("null_set_real", set_real(&ctrl, NULL, &vr0, 1, v));
    report("null_get_integer", get_integer(&ctrl, NULL, &vr0, 1, &iv));
    report("null_do_step", do_step(&ctrl, NULL, 0.0, h));
    report("null_get_state", ctrl.get_state(NULL, &cs));
    report("null_set_state", ctrl.set_state(NULL, cs));
    report("null_free_state", ctrl.free_state(NULL, &cs));
    report("null_debug", ctrl.debug(NULL, 1, 0, NULL));
    report("null_real_status", real_status(&ctrl, NULL, v));
    report("null_cancel", cancel(&ctrl, NULL));
    report("null_plant_do_step", do_step(&plant, NULL, 0.0, h));
    ctrl.free_instance(NULL);
    /* instantiation with another FMU's GUID */
    report("wrong_guid_refused", instantiate(&ctrl, "wrong", plant.guid) == NULL);

    c = running(&ctrl);
    p = running(&plant);
    /* NULL pointer arguments */
    report("null_values", get_real(&ctrl, c, &vru, 1, NULL));
    report("null_state_pointer", ctrl.get_state(c, NULL));
    report("null_size_pointer", ctrl.ser_size(c, NULL, NULL));
    /* a component of the other FMU */
    report("plant_component_to_ctrl_get_real", get_real(&ctrl, p, &vru, 1, v));
    report("plant_component_to_ctrl_do_step", do_step(&ctrl, p, 0.0, h));
    /* the plant's state given to the controller */
    report("plant_get_state", plant.get_state(p, &ps));
    report("ctrl_set_plant_state", ctrl.set_state(c, ps));
    report("ctrl_get_into_plant_state", ctrl.get_state(c, &ps));
    report("ctrl_size_of_plant_state", ctrl.ser_size(c, ps, &size));
    report("ctrl_free_plant_state", ctrl.free_state(c, &ps));
    report("plant_free_state", plant.free_state(p, &ps));

    /* serialized states: good, flipped bit, garbage with the right GUID and size */
    report("ctrl_get_state", ctrl.get_state(c, &cs));
    report("ctrl_size", ctrl.ser_size(c, cs, &size));
    blob = calloc(size, 1);
    bad = calloc(size, 1);
    report("ctrl_serialize", ctrl.serialize(c, cs, blob, size));
    report("ctrl_deserialize_good", ctrl.deserialize(c, blob, size, &s2));
    report("ctrl_set_deserialized", ctrl.set_state(c, s2));
    report("ctrl_get_real_after_restore", get_real(&ctrl, c, &vru, 1, v));
    printf("u_after_restore_finite %d\n", isfinite(v[0]) ? 1 : 0);
    for (k = 0; k < size * 8; k += 7) {
        memcpy(bad, blob, size);
        bad[k / 8] = (byte)(bad[k / 8] ^ (1 << (k % 8)));
        st = ctrl.deserialize(c, bad, size, &s2);
        if (st == FMI_OK) {
            printf("flip_accepted %zu\n", k);
            break;
        }
    }
    report("ctrl_flip_checked", (int)(k >= size * 8));
    memcpy(bad, blob, size);
    for (k = 38; k < size; ++k) {
        bad[k] = (byte)(0xA5 ^ (k * 31));
    }
    report("ctrl_deserialize_garbage", ctrl.deserialize(c, bad, size, &s2));
    report("ctrl_get_real_after_garbage", get_real(&ctrl, c, &vru, 1, v));
    printf("u_after_garbage_finite %d\n", isfinite(v[0]) ? 1 : 0);
    /* a state of the plant deserialized by the controller */
    report("plant_get_state2", plant.get_state(p, &ps));
    report("plant_size", plant.ser_size(p, ps, &size));
    free(blob);
    blob = calloc(size, 1);
    report("plant_serialize", plant.serialize(p, ps, blob, size));
    report("ctrl_deserialize_plant_blob", ctrl.deserialize(c, blob, size, &s2));
    report("ctrl_deserialize_into_plant_state", ctrl.deserialize(c, blob, size, &ps));
    report("plant_free_state2", plant.free_state(p, &ps));
    report("ctrl_free_state", ctrl.free_state(c, &cs));
    report("ctrl_free_state2", ctrl.free_state(c, &s2));
    free(blob);
    free(bad);

#if FMI_VERSION == 3
    /* FMI 3 only: value counts, result pointers, the other interface types, event mode */
    report("values_count_mismatch", ctrl.get_real(c, &vru, 1, v, 2));
    report("set_values_count_mismatch", ctrl.set_real(c, &vr0, 1, v, 0));
    report("do_step_null_results", ctrl.do_step(c, 0.0, h, fmi3True, NULL, NULL, NULL, NULL));
    report("model_exchange_refused",
           ctrl.instantiate_me("me", ctrl.guid, "", fmi3False, fmi3False, NULL, logger) == NULL);
    report("event_mode_refused",
           ctrl.instantiate("ev", ctrl.guid, "", fmi3False, fmi3False, fmi3True, fmi3False,
                            NULL, 0, NULL, logger, NULL) == NULL);
#endif

    /* the state machine */
    report("setup_mid_run", setup(&ctrl, c, 5.0));
    report("enter_mid_run", enter(&ctrl, c));
    report("ctrl_step", do_step(&ctrl, c, 0.0, h));
    report("plant_step", do_step(&plant, p, 0.0, h));
    report("plant_step_backwards", do_step(&plant, p, 0.0, h));
    report("plant_step_nan_point", do_step(&plant, p, nan_v, h));
    report("plant_step_1e9h", do_step(&plant, p, h, 1e9 * h));
    report("plant_step_nan_size", do_step(&plant, p, h, nan_v));
    report("plant_step_on", do_step(&plant, p, h, 2.5 * h));
    report("ctrl_terminate", ctrl.terminate(c));
    report("set_real_after_terminate", set_real(&ctrl, c, &vr0, 1, v));
    report("do_step_after_terminate", do_step(&ctrl, c, h, h));
    report("terminate_twice", ctrl.terminate(c));
    report("ctrl_reset", ctrl.reset(c));
    report("exit_without_enter", ctrl.exit_init(c));
    report("terminate_before_init", ctrl.terminate(c));
    fresh = instantiate(&ctrl, "fresh", ctrl.guid);
    report("fresh_exit_without_enter", ctrl.exit_init(fresh));
    report("fresh_setup_nan", setup(&ctrl, fresh, nan_v));
    ctrl.free_instance(fresh);
    /* states left allocated are the instance's: freed with it */
    report("ctrl_get_state_left", ctrl.get_state(c, &cs));
    ctrl.free_instance(c);
    plant.free_instance(p);
    printf("done\n");
    return 0;
}
