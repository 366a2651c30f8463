/* Small FMI 2.0 Co-Simulation FMUs for the tests and the benchmark of systems (cosim.plants.system), one model
 * per build (-DMODEL_VDP or -DMODEL_GAIN):
 *   vdp:  Van der Pol oscillator x' = v, v' = mu (1 - x^2) v - x + u, one classical RK4 step per doStep (inputs
 *         held), outputs x, v (no direct feedthrough). Value references: Real 0 x, 1 v, 2 u (input),
 *         3 mu (tunable), 4 x0, 5 v0 (fixed parameters, the state at initialization).
 *         Built with -DSUBSTEPS=n, each doStep makes n RK4 steps of h/n (a slow doStep, for parallel stepping).
 *   gain: y = k u + b, or y = b while the Boolean input `hold` is true: direct feedthrough from u and hold.
 *         Value references: Real 0 y, 1 u (input), 2 k, 3 b (tunable); Boolean 0 hold (input).
 * canGetAndSetFMUstate="false"; every function an FMI 2.0 CS FMU must export is here.
 */
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

#define NR 6
#define NB 1

typedef struct {
    double time, r[NR];
    int b[NB];
    fmi2CallbackFunctions cb;
    char name[64];
} Model;

#define M ((Model *)c)

#if defined(MODEL_VDP)
enum { X = 0, V, U, MU, X0, V0 };
static const int nr = 6, nb = 0;
static void start(Model *m) { m->r[X] = 0; m->r[V] = 2; m->r[U] = 0; m->r[MU] = 1; m->r[X0] = 0; m->r[V0] = 2; }
static void initialize(Model *m) { m->r[X] = m->r[X0]; m->r[V] = m->r[V0]; }
static void outputs(Model *m) { (void)m; }
static void rhs(const Model *m, double x, double v, double *dx, double *dv) {
    *dx = v;
    *dv = m->r[MU] * (1 - x * x) * v - x + m->r[U];
}
#ifndef SUBSTEPS
#define SUBSTEPS 1
#endif
static void rk4(Model *m, double h) {
    double x = m->r[X], v = m->r[V], k1x, k1v, k2x, k2v, k3x, k3v, k4x, k4v;
    rhs(m, x, v, &k1x, &k1v);
    rhs(m, x + h / 2 * k1x, v + h / 2 * k1v, &k2x, &k2v);
    rhs(m, x + h / 2 * k2x, v + h / 2 * k2v, &k3x, &k3v);
    rhs(m, x + h * k3x, v + h * k3v, &k4x, &k4v);
    m->r[X] = x + h / 6 * (k1x + 2 * k2x + 2 * k3x + k4x);
    m->r[V] = v + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v);
}
static void step(Model *m, double h) {
    if (SUBSTEPS == 1) { rk4(m, h); return; }
    for (int i = 0; i < SUBSTEPS; i++) rk4(m, h / SUBSTEPS);
}
#elif defined(MODEL_GAIN)
enum { Y = 0, U, K, B };
enum { HOLD = 0 };
static const int nr = 4, nb = 1;
static void start(Model *m) { m->r[Y] = 0; m->r[U] = 0; m->r[K] = 1; m->r[B] = 0; m->b[HOLD] = 0; }
static void initialize(Model *m) { (void)m; }
static void outputs(Model *m) { m->r[Y] = m->b[HOLD] ? m->r[B] : m->r[K] * m->r[U] + m->r[B]; }
static void step(Model *m, double h) { (void)m; (void)h; }
#else
#error "define MODEL_VDP or MODEL_GAIN"
#endif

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

fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String res,
                              const fmi2CallbackFunctions *cb, fmi2Boolean visible, fmi2Boolean logging) {
    (void)guid; (void)res; (void)visible; (void)logging;
    if (type != fmi2CoSimulation || !cb || !cb->logger) return NULL;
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
fmi2Status fmi2ExitInitializationMode(fmi2Component c) { initialize(M); outputs(M); return fmi2OK; }
fmi2Status fmi2Terminate(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2Reset(fmi2Component c) { start(M); return fmi2OK; }

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]) {
    outputs(M);
    for (size_t k = 0; k < n; k++) {
        if (vr[k] >= (fmi2ValueReference)nr) return bad_vr(c, vr[k]);
        v[k] = M->r[vr[k]];
    }
    return fmi2OK;
}
fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]) {
    for (size_t k = 0; k < n; k++) {
        if (vr[k] >= (fmi2ValueReference)nr) return bad_vr(c, vr[k]);
        M->r[vr[k]] = v[k];
    }
    return fmi2OK;
}
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]) {
    for (size_t k = 0; k < n; k++) {
        if (vr[k] >= (fmi2ValueReference)nb) return bad_vr(c, vr[k]);
        v[k] = M->b[vr[k]];
    }
    return fmi2OK;
}
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[]) {
    for (size_t k = 0; k < n; k++) {
        if (vr[k] >= (fmi2ValueReference)nb) return bad_vr(c, vr[k]);
        M->b[vr[k]] = v[k] != fmi2False;
    }
    return fmi2OK;
}
fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]) {
    (void)v; return n ? bad_vr(c, vr[0]) : fmi2OK;
}
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]) {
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
    step(M, h);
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
    (void)c; (void)s; (void)v; return fmi2Discard;
}
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *v) {
    (void)c; (void)s; (void)v; return fmi2Discard;
}
