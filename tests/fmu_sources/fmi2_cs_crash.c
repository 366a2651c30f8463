/* A tiny FMI 2.0 Co-Simulation FMU that dies of a real segmentation fault, for the IsolatedPlant tests, and
 * has the importer faults of real FMUs on request, for the importer tests (fmu_factory.faults_cs_fmu).
 *   x' = u (explicit Euler inside doStep, exact for constant u), output x;
 *   doStep from a time t >= crash_time (fixed parameter, default 5) first logs "crashing at t = ..." and then
 *   writes through a NULL pointer the compiler cannot see (so it is a SIGSEGV, not a compile-time trap);
 *   doStep from a time t >= stop_time (fixed parameter, default 1e300) asks to terminate: fmi2Discard, with
 *   fmi2Terminated true and fmi2LastSuccessfulTime t.
 *   y = 1 / (time - pole) (output; pole a fixed parameter, default 1e300): infinite at t = pole;
 *   fixed_step > 0 (fixed parameter, default 0): doStep refuses (fmi2Error) any h other than fixed_step exactly;
 *   reset_fault (fixed parameter): 1: fmi2Reset corrupts x (leaves it at 42), 2: fmi2Reset fails (fmi2Error);
 *   a file resources/needs_module: fmi2Instantiate fails (NULL), saying why only when loggingOn (as a PythonFMU
 *   whose Python lacks a module it imports does).
 * Value references: 0 x (output), 1 u (input), 2 crash_time, 3 stop_time (parameters), 4 y (output),
 * 5 fixed_step, 6 reset_fault, 7 pole (parameters).
 * canGetAndSetFMUstate="false".
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

typedef struct {
    double time, x, u, crash_time, stop_time, fixed_step, reset_fault, pole;
    int terminated;
    volatile int *nowhere;   /* NULL, set at run time */
    fmi2CallbackFunctions cb;
    char name[64];
} Model;

#define M ((Model *)c)
enum { VR_X = 0, VR_U, VR_CRASH_TIME, VR_STOP_TIME, VR_Y, VR_FIXED_STEP, VR_RESET_FAULT, VR_POLE, NR };

static void start(Model *m) { m->time = 0; m->x = 0; m->u = 1; m->crash_time = 5; m->stop_time = 1e300; m->terminated = 0;
                              m->nowhere = NULL; m->fixed_step = 0; m->reset_fault = 0; m->pole = 1e300; }

static fmi2Status bad_vr(fmi2Component c, fmi2ValueReference vr) {
    M->cb.logger(M->cb.componentEnvironment, M->name, fmi2Error, "logStatusError",
                 "unknown value reference %u", (unsigned)vr);
    return fmi2Error;
}

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }
fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cat[]) {
    (void)c; (void)on; (void)n; (void)cat; return fmi2OK;
}

static int has_resource(fmi2String res, const char *file) {
    if (!res) return 0;
    const char *path = strncmp(res, "file://", 7) == 0 ? res + 7 : strncmp(res, "file:", 5) == 0 ? res + 5 : res;
    char full[4096];
    snprintf(full, sizeof full, "%s/%s", path, file);
    FILE *f = fopen(full, "r");
    if (f) fclose(f);
    return f != NULL;
}

fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String res,
                              const fmi2CallbackFunctions *cb, fmi2Boolean visible, fmi2Boolean logging) {
    (void)guid; (void)visible;
    if (type != fmi2CoSimulation || !cb || !cb->logger) return NULL;
    if (has_resource(res, "needs_module")) {
        if (logging) cb->logger(cb->componentEnvironment, name, fmi2Fatal, "logStatusFatal",
                                "ModuleNotFoundError: No module named 'pint'");
        return NULL;
    }
    Model *m = calloc(1, sizeof(Model));
    if (!m) return NULL;
    m->cb = *cb;
    strncpy(m->name, name, sizeof m->name - 1);
    start(m);
    return m;
}
void fmi2FreeInstance(fmi2Component c) { free(c); }
fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tolDef, fmi2Real tol, fmi2Real t0,
                               fmi2Boolean stopDef, fmi2Real stop) {
    (void)tolDef; (void)tol; (void)stopDef; (void)stop; M->time = t0; return fmi2OK;
}
fmi2Status fmi2EnterInitializationMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2ExitInitializationMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2Terminate(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2Reset(fmi2Component c) {
    if (M->reset_fault == 2) {
        M->cb.logger(M->cb.componentEnvironment, M->name, fmi2Error, "logStatusError", "fmi2Reset is not supported");
        return fmi2Error;
    }
    int corrupt = M->reset_fault == 1;
    start(M);
    if (corrupt) M->x = 42;
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]) {
    for (size_t k = 0; k < n; k++) {
        switch (vr[k]) {
            case VR_X: v[k] = M->x; break;
            case VR_U: v[k] = M->u; break;
            case VR_CRASH_TIME: v[k] = M->crash_time; break;
            case VR_STOP_TIME: v[k] = M->stop_time; break;
            case VR_Y: v[k] = 1.0 / (M->time - M->pole); break;
            case VR_FIXED_STEP: v[k] = M->fixed_step; break;
            case VR_RESET_FAULT: v[k] = M->reset_fault; break;
            case VR_POLE: v[k] = M->pole; break;
            default: return bad_vr(c, vr[k]);
        }
    }
    return fmi2OK;
}
fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]) {
    for (size_t k = 0; k < n; k++) {
        switch (vr[k]) {
            case VR_X: M->x = v[k]; break;
            case VR_U: M->u = v[k]; break;
            case VR_CRASH_TIME: M->crash_time = v[k]; break;
            case VR_STOP_TIME: M->stop_time = v[k]; break;
            case VR_FIXED_STEP: M->fixed_step = v[k]; break;
            case VR_RESET_FAULT: M->reset_fault = v[k]; break;
            case VR_POLE: M->pole = v[k]; break;
            default: return bad_vr(c, vr[k]);
        }
    }
    return fmi2OK;
}
fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]) {
    (void)v; return n ? bad_vr(c, vr[0]) : fmi2OK;
}
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]) {
    (void)v; return n ? bad_vr(c, vr[0]) : fmi2OK;
}
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]) {
    (void)v; return n ? bad_vr(c, vr[0]) : fmi2OK;
}
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[]) {
    (void)v; return n ? bad_vr(c, vr[0]) : fmi2OK;
}
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]) {
    (void)v; return n ? bad_vr(c, vr[0]) : fmi2OK;
}
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[]) {
    (void)v; return n ? bad_vr(c, vr[0]) : fmi2OK;
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s) { (void)c; (void)s; return fmi2Error; }
fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s) { (void)c; (void)s; return fmi2Error; }
fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s) { (void)c; (void)s; return fmi2Error; }
fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *n) {
    (void)c; (void)s; (void)n; return fmi2Error;
}
fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n) {
    (void)c; (void)s; (void)b; (void)n; return fmi2Error;
}
fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate *s) {
    (void)c; (void)b; (void)n; (void)s; return fmi2Error;
}
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[], size_t nu,
                                        const fmi2ValueReference z[], size_t nz, const fmi2Real dv[],
                                        fmi2Real dz[]) {
    (void)c; (void)u; (void)nu; (void)z; (void)nz; (void)dv; (void)dz; return fmi2Error;
}

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                                       const fmi2Integer order[], const fmi2Real v[]) {
    (void)c; (void)vr; (void)n; (void)order; (void)v; return fmi2Error;
}
fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                                        const fmi2Integer order[], fmi2Real v[]) {
    (void)c; (void)vr; (void)n; (void)order; (void)v; return fmi2Error;
}
fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean noSetPrior) {
    (void)noSetPrior;
    if (t >= M->crash_time) {
        M->cb.logger(M->cb.componentEnvironment, M->name, fmi2Warning, "logAll", "crashing at t = %g", t);
        *M->nowhere = 1;   /* SIGSEGV */
    }
    if (M->fixed_step > 0 && h != M->fixed_step) {
        M->cb.logger(M->cb.componentEnvironment, M->name, fmi2Error, "logStatusError",
                     "communication step h = %.17g, but this FMU runs only at its fixed step %.17g", h, M->fixed_step);
        return fmi2Error;
    }
    if (t >= M->stop_time) {
        M->terminated = 1;
        return fmi2Discard;
    }
    M->x += h * M->u;
    M->time = t + h;
    return fmi2OK;
}
fmi2Status fmi2CancelStep(fmi2Component c) { (void)c; return fmi2Error; }
fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *v) {
    (void)c; (void)s; (void)v; return fmi2Discard;
}
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *v) {
    if (s == fmi2LastSuccessfulTime) { *v = M->time; return fmi2OK; }
    return fmi2Discard;
}
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *v) {
    (void)c; (void)s; (void)v; return fmi2Discard;
}
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *v) {
    if (s == fmi2Terminated) { *v = M->terminated ? fmi2True : fmi2False; return fmi2OK; }
    return fmi2Discard;
}
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *v) {
    (void)c; (void)s; (void)v; return fmi2Discard;
}
