/* Tiny FMI 2.0 Model Exchange FMUs for FMUPlant's tests. Compile one model with -DMODEL_<NAME>:
 *   BALL    bouncing ball, state event h = 0, v := -e v, at rest once v < V_MIN    (states h, v)
 *   TIMER   x' = a*gain + u with a = +1/-1 toggled by time events every `period`  (state x, Integer input gain)
 *   BLOWUP  x' = x^2 from x(0) = 1: blow-up at t = 1; from x > 1e5 on, logs and returns fmi2Error (state x)
 *   NANOUT  x' = 1, output y = x, but NaN once t > 1                                  (state x)
 *   STOPPER x' = 1, output x; a time event at t = stop_at sets terminateSimulation   (state x)
 * Value references: Reals are indices into r[] (states first, then their derivatives, then the rest);
 * Integers follow the Reals (vr = NR + index into i[]). The framework part below the models is common.
 */
#include <float.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

typedef struct {
    double time, next_event;   /* next_event < 0: no time event pending */
    int resting, failed, logging;
    int terminate;             /* set by a model's event(): fmi2NewDiscreteStates reports terminateSimulation */
    double r[16];
    int i[2];
    fmi2CallbackFunctions cb;
    char name[64];   /* a copy: the caller's instanceName need not outlive fmi2Instantiate */
} Model;

#if defined(MODEL_BALL)
enum { NX = 2, NZ = 1, NR = 6, NI = 0, H = 0, V, DER_H, DER_V, G, E };
#define V_MIN 0.1
static void start(Model *m) { m->r[H] = 1; m->r[V] = 0; m->r[G] = 9.81; m->r[E] = 0.7; }
static void derivatives(Model *m) {
    m->r[DER_H] = m->resting ? 0 : m->r[V];
    m->r[DER_V] = m->resting ? 0 : -m->r[G];
}
static void indicators(Model *m, double *z) { z[0] = m->resting ? 1 : m->r[H]; }
static void event(Model *m) {
    if (!m->resting && m->r[H] <= 0 && m->r[V] < 0) {
        m->r[H] = DBL_MIN;
        m->r[V] = -m->r[E] * m->r[V];
        if (m->r[V] < V_MIN) { m->resting = 1; m->r[H] = 0; m->r[V] = 0; }
    }
}
static void outputs(Model *m) { (void)m; }

#elif defined(MODEL_TIMER)
enum { NX = 1, NZ = 0, NR = 5, NI = 1, X = 0, DER_X, U, A, PERIOD, GAIN = 0 };
static void start(Model *m) { m->r[X] = 0; m->r[U] = 0; m->r[A] = 1; m->r[PERIOD] = 0.5; m->i[GAIN] = 1; }
static void derivatives(Model *m) { m->r[DER_X] = m->r[A] * m->i[GAIN] + m->r[U]; }
static void indicators(Model *m, double *z) { (void)m; (void)z; }
static void event(Model *m) {
    if (m->next_event < 0) m->next_event = m->time + m->r[PERIOD];
    else if (m->time >= m->next_event) { m->r[A] = -m->r[A]; m->next_event += m->r[PERIOD]; }
}
static void outputs(Model *m) { (void)m; }

#elif defined(MODEL_BLOWUP)
enum { NX = 1, NZ = 0, NR = 2, NI = 0, X = 0, DER_X };
static void start(Model *m) { m->r[X] = 1; }
static void derivatives(Model *m) {
    m->r[DER_X] = m->r[X] * m->r[X];
    if (m->r[X] > 1e5 && !m->failed) {
        m->failed = 1;
        m->cb.logger(m->cb.componentEnvironment, m->name, fmi2Error, "logStatusError",
                     "x = %g at t = %g has blown up", m->r[X], m->time);
    }
}
static void indicators(Model *m, double *z) { (void)m; (void)z; }
static void event(Model *m) { (void)m; }
static void outputs(Model *m) { (void)m; }

#elif defined(MODEL_NANOUT)
enum { NX = 1, NZ = 0, NR = 3, NI = 0, X = 0, DER_X, Y };
static void start(Model *m) { m->r[X] = 0; }
static void derivatives(Model *m) { m->r[DER_X] = 1; }
static void indicators(Model *m, double *z) { (void)m; (void)z; }
static void event(Model *m) { (void)m; }
static void outputs(Model *m) { m->r[Y] = m->time > 1 ? NAN : m->r[X]; }

#elif defined(MODEL_STOPPER)
enum { NX = 1, NZ = 0, NR = 3, NI = 0, X = 0, DER_X, STOP_AT };
static void start(Model *m) { m->r[X] = 0; m->r[STOP_AT] = 9; }
static void derivatives(Model *m) { m->r[DER_X] = 1; }
static void indicators(Model *m, double *z) { (void)m; (void)z; }
static void event(Model *m) {   /* after initialization: the time event at stop_at; at it: ask to terminate */
    if (m->time >= m->r[STOP_AT]) { m->terminate = 1; m->next_event = -1; }
    else m->next_event = m->r[STOP_AT];
}
static void outputs(Model *m) { (void)m; }

#elif defined(MODEL_INCLUDE)   /* a model defined in another file (e.g. fmi2_me_coupled.c) */
#include MODEL_INCLUDE

#else
#error "define one of MODEL_BALL, MODEL_TIMER, MODEL_BLOWUP, MODEL_NANOUT, MODEL_STOPPER"
#endif

/* ---- FMI 2.0 framework --------------------------------------------------------------------------- */

#define M ((Model *)c)

static fmi2Status bad_vr(fmi2Component c, fmi2ValueReference vr) {
    M->cb.logger(M->cb.componentEnvironment, M->name, fmi2Error, "logStatusError",
                 "unknown value reference %u", (unsigned)vr);
    return fmi2Error;
}

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }
fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cat[]) {
    (void)n; (void)cat; M->logging = on; return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String res,
                              const fmi2CallbackFunctions *cb, fmi2Boolean visible, fmi2Boolean logging) {
    (void)guid; (void)res; (void)visible;
    if (type != fmi2ModelExchange || !cb || !cb->logger) return NULL;
    Model *m = calloc(1, sizeof(Model));
    if (!m) return NULL;
    m->cb = *cb;
    strncpy(m->name, name, sizeof m->name - 1);
    m->logging = logging;
    m->next_event = -1;
    start(m);
    if (logging) cb->logger(cb->componentEnvironment, name, fmi2OK, "logAll", "instantiated %s", name);
    return m;
}
void fmi2FreeInstance(fmi2Component c) { free(c); }
fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tolDef, fmi2Real tol, fmi2Real t0,
                               fmi2Boolean stopDef, fmi2Real stop) {
    (void)tolDef; (void)tol; (void)stopDef; (void)stop;
    M->time = t0; return fmi2OK;
}
fmi2Status fmi2EnterInitializationMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2ExitInitializationMode(fmi2Component c) { M->next_event = -1; event(M); return fmi2OK; }
fmi2Status fmi2Terminate(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2Reset(fmi2Component c) {
    Model keep = *M;
    memset(M, 0, sizeof(Model));
    M->cb = keep.cb; memcpy(M->name, keep.name, sizeof M->name); M->logging = keep.logging; M->next_event = -1;
    start(M);
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]) {
    derivatives(M); outputs(M);
    for (size_t k = 0; k < n; k++) { if (vr[k] >= NR) return bad_vr(c, vr[k]); v[k] = M->r[vr[k]]; }
    return fmi2OK;
}
fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]) {
    for (size_t k = 0; k < n; k++) { if (vr[k] >= NR) return bad_vr(c, vr[k]); M->r[vr[k]] = v[k]; }
    return fmi2OK;
}
fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]) {
    for (size_t k = 0; k < n; k++) { if (vr[k] < NR || vr[k] >= NR + NI) return bad_vr(c, vr[k]); v[k] = M->i[vr[k] - NR]; }
    return fmi2OK;
}
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]) {
    for (size_t k = 0; k < n; k++) { if (vr[k] < NR || vr[k] >= NR + NI) return bad_vr(c, vr[k]); M->i[vr[k] - NR] = v[k]; }
    return fmi2OK;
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

/* canGetAndSetFMUstate="false": the state functions exist (the API requires them) but refuse. */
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

fmi2Status fmi2EnterEventMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *info) {
    event(M);
    info->newDiscreteStatesNeeded = fmi2False;
    info->terminateSimulation = M->terminate ? fmi2True : fmi2False;
    info->nominalsOfContinuousStatesChanged = fmi2False;
    info->valuesOfContinuousStatesChanged = fmi2True;
    info->nextEventTimeDefined = M->next_event >= 0;
    info->nextEventTime = M->next_event;
    return fmi2OK;
}
fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSet, fmi2Boolean *enter, fmi2Boolean *term) {
    (void)c; (void)noSet; *enter = fmi2False; *term = fmi2False; return fmi2OK;
}
fmi2Status fmi2SetTime(fmi2Component c, fmi2Real t) { M->time = t; return fmi2OK; }
fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t n) {
    memcpy(M->r, x, n * sizeof(double)); return fmi2OK;
}
fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t n) {
    memcpy(x, M->r, n * sizeof(double)); return fmi2OK;
}
fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real dx[], size_t n) {
    derivatives(M); memcpy(dx, M->r + NX, n * sizeof(double)); return M->failed ? fmi2Error : fmi2OK;
}
fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real z[], size_t n) {
    (void)n; indicators(M, z); return fmi2OK;
}
fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x[], size_t n) {
    (void)c; for (size_t k = 0; k < n; k++) x[k] = 1; return fmi2OK;
}
