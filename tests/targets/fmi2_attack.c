/* Hostile FMI 2.0 master for the FMUs of fxtgen (tests/targets/test_fmu_hostile.py): loads the
 * controller and the plant FMU (built with AddressSanitizer) and calls them the way a careless or
 * hostile master would, with calloc/free as the allocator (so that ASan sees every block).
 * Prints one "what status" line per call; the test compares them with fmi2OK / fmi2Error.
 * Usage: fmi2_attack CONTROLLER.so GUID PLANT.so GUID SAMPLE_TIME VR_U */
#include <dlfcn.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

typedef struct {
    void *so;
    const char *guid;
    fmi2InstantiateTYPE *instantiate;
    fmi2FreeInstanceTYPE *free_instance;
    fmi2SetupExperimentTYPE *setup;
    fmi2EnterInitializationModeTYPE *enter;
    fmi2ExitInitializationModeTYPE *exit_init;
    fmi2TerminateTYPE *terminate;
    fmi2ResetTYPE *reset;
    fmi2GetRealTYPE *get_real;
    fmi2SetRealTYPE *set_real;
    fmi2GetIntegerTYPE *get_integer;
    fmi2DoStepTYPE *do_step;
    fmi2GetFMUstateTYPE *get_state;
    fmi2SetFMUstateTYPE *set_state;
    fmi2FreeFMUstateTYPE *free_state;
    fmi2SerializedFMUstateSizeTYPE *ser_size;
    fmi2SerializeFMUstateTYPE *serialize;
    fmi2DeSerializeFMUstateTYPE *deserialize;
    fmi2SetDebugLoggingTYPE *debug;
    fmi2GetRealStatusTYPE *real_status;
    fmi2GetStatusTYPE *status;
    fmi2CancelStepTYPE *cancel;
} fmu;

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status,
                   fmi2String category, fmi2String message, ...)
{
    (void)env; (void)name; (void)status; (void)category; (void)message;
}

static const fmi2CallbackFunctions CB = {logger, calloc, free, NULL, NULL};

static void *sym(void *so, const char *name)
{
    void *p = dlsym(so, name);
    if (p == NULL) {
        fprintf(stderr, "missing %s\n", name);
        exit(2);
    }
    return p;
}

static fmu load(const char *path, const char *guid)
{
    fmu f;
    f.so = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (f.so == NULL) {
        fprintf(stderr, "%s\n", dlerror());
        exit(2);
    }
    f.guid = guid;
    f.instantiate = sym(f.so, "fmi2Instantiate");
    f.free_instance = sym(f.so, "fmi2FreeInstance");
    f.setup = sym(f.so, "fmi2SetupExperiment");
    f.enter = sym(f.so, "fmi2EnterInitializationMode");
    f.exit_init = sym(f.so, "fmi2ExitInitializationMode");
    f.terminate = sym(f.so, "fmi2Terminate");
    f.reset = sym(f.so, "fmi2Reset");
    f.get_real = sym(f.so, "fmi2GetReal");
    f.set_real = sym(f.so, "fmi2SetReal");
    f.get_integer = sym(f.so, "fmi2GetInteger");
    f.do_step = sym(f.so, "fmi2DoStep");
    f.get_state = sym(f.so, "fmi2GetFMUstate");
    f.set_state = sym(f.so, "fmi2SetFMUstate");
    f.free_state = sym(f.so, "fmi2FreeFMUstate");
    f.ser_size = sym(f.so, "fmi2SerializedFMUstateSize");
    f.serialize = sym(f.so, "fmi2SerializeFMUstate");
    f.deserialize = sym(f.so, "fmi2DeSerializeFMUstate");
    f.debug = sym(f.so, "fmi2SetDebugLogging");
    f.real_status = sym(f.so, "fmi2GetRealStatus");
    f.status = sym(f.so, "fmi2GetStatus");
    f.cancel = sym(f.so, "fmi2CancelStep");
    return f;
}

static fmi2Component running(const fmu *f)
{
    fmi2Component c = f->instantiate("attack", fmi2CoSimulation, f->guid, "", &CB, fmi2False,
                                     fmi2False);
    if (c == NULL || f->setup(c, fmi2False, 0.0, 0.0, fmi2False, 0.0) != fmi2OK ||
        f->enter(c) != fmi2OK || f->exit_init(c) != fmi2OK) {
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
    fmi2Component c, p, fresh;
    fmi2FMUstate cs = NULL, ps = NULL, s2 = NULL;
    double h, v[4], nan_v = NAN;
    unsigned int u_vr;
    fmi2ValueReference vr0 = 0, vru;
    fmi2Integer iv;
    size_t size = 0, k;
    fmi2Byte *blob, *bad;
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
    report("null_setup", ctrl.setup(NULL, fmi2False, 0.0, 0.0, fmi2False, 0.0));
    report("null_enter", ctrl.enter(NULL));
    report("null_exit", ctrl.exit_init(NULL));
    report("null_terminate", ctrl.terminate(NULL));
    report("null_reset", ctrl.reset(NULL));
    report("null_get_real", ctrl.get_real(NULL, &vru, 1, v));
    report("null_set_real", ctrl.set_real(NULL, &vr0, 1, v));
    report("null_get_integer", ctrl.get_integer(NULL, &vr0, 1, &iv));
    report("null_do_step", ctrl.do_step(NULL, 0.0, h, fmi2True));
    report("null_get_state", ctrl.get_state(NULL, &cs));
    report("null_set_state", ctrl.set_state(NULL, cs));
    report("null_free_state", ctrl.free_state(NULL, &cs));
    report("null_debug", ctrl.debug(NULL, fmi2True, 0, NULL));
    report("null_real_status", ctrl.real_status(NULL, fmi2LastSuccessfulTime, v));
    report("null_cancel", ctrl.cancel(NULL));
    report("null_plant_do_step", plant.do_step(NULL, 0.0, h, fmi2True));
    ctrl.free_instance(NULL);

    c = running(&ctrl);
    p = running(&plant);
    /* NULL pointer arguments */
    report("null_values", ctrl.get_real(c, &vru, 1, NULL));
    report("null_state_pointer", ctrl.get_state(c, NULL));
    report("null_size_pointer", ctrl.ser_size(c, NULL, NULL));
    /* a component of the other FMU */
    report("plant_component_to_ctrl_get_real", ctrl.get_real(p, &vru, 1, v));
    report("plant_component_to_ctrl_do_step", ctrl.do_step(p, 0.0, h, fmi2True));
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
    report("ctrl_get_real_after_restore", ctrl.get_real(c, &vru, 1, v));
    printf("u_after_restore_finite %d\n", isfinite(v[0]) ? 1 : 0);
    for (k = 0; k < size * 8; k += 7) {
        memcpy(bad, blob, size);
        bad[k / 8] = (fmi2Byte)(bad[k / 8] ^ (1 << (k % 8)));
        st = ctrl.deserialize(c, bad, size, &s2);
        if (st == fmi2OK) {
            printf("flip_accepted %zu\n", k);
            break;
        }
    }
    report("ctrl_flip_checked", (int)(k >= size * 8));
    memcpy(bad, blob, size);
    for (k = 38; k < size; ++k) {
        bad[k] = (fmi2Byte)(0xA5 ^ (k * 31));
    }
    report("ctrl_deserialize_garbage", ctrl.deserialize(c, bad, size, &s2));
    report("ctrl_get_real_after_garbage", ctrl.get_real(c, &vru, 1, v));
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

    /* the state machine */
    report("setup_mid_run", ctrl.setup(c, fmi2False, 0.0, 5.0, fmi2False, 0.0));
    report("enter_mid_run", ctrl.enter(c));
    report("ctrl_step", ctrl.do_step(c, 0.0, h, fmi2True));
    report("plant_step", plant.do_step(p, 0.0, h, fmi2True));
    report("plant_step_backwards", plant.do_step(p, 0.0, h, fmi2True));
    report("plant_step_nan_point", plant.do_step(p, nan_v, h, fmi2True));
    report("plant_step_1e9h", plant.do_step(p, h, 1e9 * h, fmi2True));
    report("plant_step_nan_size", plant.do_step(p, h, nan_v, fmi2True));
    report("plant_step_on", plant.do_step(p, h, 2.5 * h, fmi2True));
    report("ctrl_terminate", ctrl.terminate(c));
    report("set_real_after_terminate", ctrl.set_real(c, &vr0, 1, v));
    report("do_step_after_terminate", ctrl.do_step(c, h, h, fmi2True));
    report("terminate_twice", ctrl.terminate(c));
    report("ctrl_reset", ctrl.reset(c));
    report("exit_without_enter", ctrl.exit_init(c));
    report("terminate_before_init", ctrl.terminate(c));
    fresh = ctrl.instantiate("fresh", fmi2CoSimulation, ctrl.guid, "", &CB, fmi2False, fmi2False);
    report("fresh_exit_without_enter", ctrl.exit_init(fresh));
    report("fresh_setup_nan", ctrl.setup(fresh, fmi2False, 0.0, nan_v, fmi2False, 0.0));
    ctrl.free_instance(fresh);
    /* states left allocated are the instance's: freed with it */
    report("ctrl_get_state_left", ctrl.get_state(c, &cs));
    ctrl.free_instance(c);
    plant.free_instance(p);
    printf("done\n");
    return 0;
}
