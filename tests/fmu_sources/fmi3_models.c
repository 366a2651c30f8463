/* Tiny FMI 3.0 FMUs (Model Exchange and Co-Simulation in one binary) for the tests. Compile one with -DMODEL_<NAME>:
 *   ARRAYS       x' = A x + u with x, u of dimension n (a structural parameter, 2), A a 2x2 tunable parameter;
 *                output y[3] = (x1, x2, x1 + x2 + u1 + u2)                        (state x[2])
 *   COUNTER      count := floor(t) at time events every second, x' = 1; asks to terminate at t >= stop_at
 *                (event update / doStep) and fails (fmi3Error) at t >= fail_at   (state x)
 *   FEEDTHROUGH  y = u (direct feedthrough), x' = u                               (state x)
 * Float64 variables are slices of r[]: value reference vr covers r[OFF[vr] .. OFF[vr] + LEN[vr]). CS advances
 * with classic RK4 in SUBSTEPS substeps per doStep, stopping at time events; value reference 100 is `time`.
 * The framework below the models is common. Co-Simulation instantiation refuses eventModeUsed (the descriptions
 * declare no hasEventMode), as a strict FMU does.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi3Functions.h"

#define SUBSTEPS 100
#define VR_TIME 100   /* the independent variable */

typedef struct {
    double time, next_event;   /* next_event < 0: no time event pending */
    int cs, terminate;
    double r[16];
    int count;
    fmi3InstanceEnvironment env;
    fmi3LogMessageCallback log;
} Model;

#if defined(MODEL_ARRAYS)
/* vr: 0 n (UInt64), 1 x[2], 2 der(x)[2], 3 A[2,2], 4 u[2], 5 y[3] */
enum { NX = 2, NVR = 6, STATE = 1, DERIV = 2 };
static const int OFF[NVR] = {0, 0, 2, 4, 8, 10}, LEN[NVR] = {0, 2, 2, 4, 2, 3};
static void start(Model *m) {
    const double r0[] = {1, 0.5, 0, 0, -1, 0.5, 0, -2, 0, 0};
    memcpy(m->r, r0, sizeof r0);
}
static void derivatives(Model *m) {
    const double *x = m->r, *A = m->r + 4, *u = m->r + 8;
    m->r[2] = A[0] * x[0] + A[1] * x[1] + u[0];
    m->r[3] = A[2] * x[0] + A[3] * x[1] + u[1];
}
static void outputs(Model *m) { m->r[10] = m->r[0]; m->r[11] = m->r[1]; m->r[12] = m->r[0] + m->r[1] + m->r[8] + m->r[9]; }
static int event(Model *m) { (void)m; return 0; }

#elif defined(MODEL_COUNTER)
/* vr: 0 x, 1 der(x), 2 stop_at, 3 fail_at, 4 count (Int32) */
enum { NX = 1, NVR = 4, STATE = 0, DERIV = 1, VR_COUNT = 4 };
static const int OFF[NVR] = {0, 1, 2, 3}, LEN[NVR] = {1, 1, 1, 1};
static void start(Model *m) { m->r[0] = 0; m->r[2] = 9; m->r[3] = 1e300; m->count = 0; }
static void derivatives(Model *m) { m->r[1] = 1; }
static void outputs(Model *m) { (void)m; }
static int event(Model *m) {   /* at a time event (and at initialization): count, maybe terminate */
    m->count = (int)floor(m->time + 1e-9);
    m->next_event = m->count + 1;
    if (m->time >= m->r[2] - 1e-9) m->terminate = 1;
    return m->time >= m->r[3] - 1e-9;
}

#elif defined(MODEL_FEEDTHROUGH)
/* vr: 0 x, 1 der(x), 2 u, 3 y */
enum { NX = 1, NVR = 4, STATE = 0, DERIV = 1 };
static const int OFF[NVR] = {0, 1, 2, 3}, LEN[NVR] = {1, 1, 1, 1};
static void start(Model *m) { m->r[0] = 0; m->r[2] = 0; }
static void derivatives(Model *m) { m->r[1] = m->r[2]; }
static void outputs(Model *m) { m->r[3] = m->r[2]; }
static int event(Model *m) { (void)m; return 0; }

#else
#error "define one of MODEL_ARRAYS, MODEL_COUNTER, MODEL_FEEDTHROUGH"
#endif

/* ---- framework ---------------------------------------------------------------------------------------- */

static void logf_(Model *m, fmi3Status s, const char *msg) { if (m->log) m->log(m->env, s, "logStatusError", msg); }

static void update(Model *m) { derivatives(m); outputs(m); }

static Model *create(fmi3InstanceEnvironment env, fmi3LogMessageCallback log, int cs) {
    Model *m = calloc(1, sizeof(Model));
    if (!m) return NULL;
    m->env = env; m->log = log; m->cs = cs; m->next_event = -1;
    start(m);
    update(m);
    return m;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String name, fmi3String token, fmi3String res, fmi3Boolean visible,
                                          fmi3Boolean loggingOn, fmi3InstanceEnvironment env,
                                          fmi3LogMessageCallback log) {
    (void)name; (void)token; (void)res; (void)visible; (void)loggingOn;
    return create(env, log, 0);
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String name, fmi3String token, fmi3String res, fmi3Boolean visible,
                                         fmi3Boolean loggingOn, fmi3Boolean eventModeUsed,
                                         fmi3Boolean earlyReturnAllowed, const fmi3ValueReference req[],
                                         size_t nreq, fmi3InstanceEnvironment env, fmi3LogMessageCallback log,
                                         fmi3IntermediateUpdateCallback cb) {
    (void)name; (void)token; (void)res; (void)visible; (void)loggingOn;
    (void)earlyReturnAllowed; (void)req; (void)nreq; (void)cb;
    if (eventModeUsed) {   /* the description declares no hasEventMode: an importer may not use event mode */
        if (log) log(env, fmi3Error, "logStatusError", "eventModeUsed, but hasEventMode is false");
        return NULL;
    }
    return create(env, log, 1);
}

const char *fmi3GetVersion(void) { return fmi3Version; }
fmi3Status fmi3SetDebugLogging(fmi3Instance i, fmi3Boolean on, size_t n, const fmi3String c[]) {
    (void)i; (void)on; (void)n; (void)c; return fmi3OK;
}
void fmi3FreeInstance(fmi3Instance i) { free(i); }

fmi3Status fmi3EnterInitializationMode(fmi3Instance i, fmi3Boolean tolDefined, fmi3Float64 tol, fmi3Float64 t0,
                                       fmi3Boolean stopDefined, fmi3Float64 stop) {
    (void)tolDefined; (void)tol; (void)stopDefined; (void)stop;
    ((Model *)i)->time = t0;
    return fmi3OK;
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance i) {
    Model *m = i;
    update(m);
    if (event(m)) { logf_(m, fmi3Error, "fail_at reached"); return fmi3Error; }
    return fmi3OK;
}

fmi3Status fmi3EnterEventMode(fmi3Instance i) { (void)i; return fmi3OK; }
fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance i) { (void)i; return fmi3OK; }
fmi3Status fmi3EnterStepMode(fmi3Instance i) { (void)i; return fmi3OK; }
fmi3Status fmi3Terminate(fmi3Instance i) { (void)i; return fmi3OK; }

fmi3Status fmi3Reset(fmi3Instance i) {
    Model *m = i;
    m->time = 0; m->next_event = -1; m->terminate = 0;
    memset(m->r, 0, sizeof m->r);
    start(m);
    update(m);
    return fmi3OK;
}

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance i, fmi3Boolean *needed, fmi3Boolean *terminate,
                                    fmi3Boolean *nominalsChanged, fmi3Boolean *valuesChanged,
                                    fmi3Boolean *nextDefined, fmi3Float64 *next) {
    Model *m = i;
    int failed = 0;
    if (m->next_event < 0 || m->time >= m->next_event - 1e-9) failed = event(m);
    *needed = fmi3False; *nominalsChanged = fmi3False; *valuesChanged = fmi3False;
    *terminate = m->terminate ? fmi3True : fmi3False;
    *nextDefined = m->next_event >= 0 ? fmi3True : fmi3False;
    *next = m->next_event;
    update(m);
    if (failed) { logf_(m, fmi3Error, "fail_at reached"); return fmi3Error; }
    return fmi3OK;
}

fmi3Status fmi3CompletedIntegratorStep(fmi3Instance i, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode, fmi3Boolean *terminate) {
    (void)i; (void)noSetFMUStatePriorToCurrentPoint;
    *enterEventMode = fmi3False; *terminate = fmi3False;
    return fmi3OK;
}

fmi3Status fmi3SetTime(fmi3Instance i, fmi3Float64 t) { ((Model *)i)->time = t; return fmi3OK; }

fmi3Status fmi3SetContinuousStates(fmi3Instance i, const fmi3Float64 x[], size_t nx) {
    Model *m = i;
    if (nx != NX) return fmi3Error;
    memcpy(m->r + OFF[STATE], x, NX * sizeof(double));
    update(m);
    return fmi3OK;
}

fmi3Status fmi3GetContinuousStates(fmi3Instance i, fmi3Float64 x[], size_t nx) {
    Model *m = i;
    if (nx != NX) return fmi3Error;
    memcpy(x, m->r + OFF[STATE], NX * sizeof(double));
    return fmi3OK;
}

fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance i, fmi3Float64 dx[], size_t nx) {
    Model *m = i;
    if (nx != NX) return fmi3Error;
    update(m);
    memcpy(dx, m->r + OFF[DERIV], NX * sizeof(double));
    return fmi3OK;
}

fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance i, fmi3Float64 n[], size_t nx) {
    (void)i;
    for (size_t k = 0; k < nx; k++) n[k] = 1.0;
    return fmi3OK;
}

fmi3Status fmi3GetEventIndicators(fmi3Instance i, fmi3Float64 z[], size_t nz) { (void)i; (void)z; (void)nz; return fmi3OK; }
fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance i, size_t *nz) { (void)i; *nz = 0; return fmi3OK; }
fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance i, size_t *nx) { (void)i; *nx = NX; return fmi3OK; }

fmi3Status fmi3GetFloat64(fmi3Instance i, const fmi3ValueReference vr[], size_t nvr, fmi3Float64 v[], size_t nv) {
    Model *m = i;
    size_t k = 0;
    update(m);
    for (size_t j = 0; j < nvr; j++) {
        if (vr[j] == VR_TIME && k < nv) { v[k++] = m->time; continue; }
        if (vr[j] >= NVR || LEN[vr[j]] == 0 || k + LEN[vr[j]] > nv) return fmi3Error;
        memcpy(v + k, m->r + OFF[vr[j]], LEN[vr[j]] * sizeof(double));
        k += LEN[vr[j]];
    }
    return k == nv ? fmi3OK : fmi3Error;
}

fmi3Status fmi3SetFloat64(fmi3Instance i, const fmi3ValueReference vr[], size_t nvr, const fmi3Float64 v[],
                          size_t nv) {
    Model *m = i;
    size_t k = 0;
    for (size_t j = 0; j < nvr; j++) {
        if (vr[j] >= NVR || LEN[vr[j]] == 0 || k + LEN[vr[j]] > nv) return fmi3Error;
        memcpy(m->r + OFF[vr[j]], v + k, LEN[vr[j]] * sizeof(double));
        k += LEN[vr[j]];
    }
    update(m);
    return k == nv ? fmi3OK : fmi3Error;
}

fmi3Status fmi3GetInt32(fmi3Instance i, const fmi3ValueReference vr[], size_t nvr, fmi3Int32 v[], size_t nv) {
#if defined(MODEL_COUNTER)
    Model *m = i;
    if (nvr != nv) return fmi3Error;
    for (size_t j = 0; j < nvr; j++) {
        if (vr[j] != VR_COUNT) return fmi3Error;
        v[j] = m->count;
    }
    return fmi3OK;
#else
    (void)i; (void)vr; (void)v; return nvr == 0 && nv == 0 ? fmi3OK : fmi3Error;
#endif
}

fmi3Status fmi3GetUInt64(fmi3Instance i, const fmi3ValueReference vr[], size_t nvr, fmi3UInt64 v[], size_t nv) {
    (void)i;  /* the structural parameter n of ARRAYS (vr 0) is fixed at 2 */
    if (nvr != nv) return fmi3Error;
    for (size_t j = 0; j < nvr; j++) {
        if (vr[j] != 0) return fmi3Error;
        v[j] = 2;
    }
    return fmi3OK;
}

fmi3Status fmi3DoStep(fmi3Instance i, fmi3Float64 t, fmi3Float64 h, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                      fmi3Boolean *eventHandlingNeeded, fmi3Boolean *terminate, fmi3Boolean *earlyReturn,
                      fmi3Float64 *lastSuccessfulTime) {
    Model *m = i;
    double end = t + h, k1[NX], k2[NX], k3[NX], k4[NX], x0[NX], *x = m->r + OFF[STATE], *dx = m->r + OFF[DERIV];
    (void)noSetFMUStatePriorToCurrentPoint;
    *eventHandlingNeeded = fmi3False; *earlyReturn = fmi3False; *terminate = fmi3False;
    m->time = t;
    if (m->next_event < 0) event(m);
    while (m->time < end - 1e-12 * fabs(end)) {
        double stop = (m->next_event >= 0 && m->next_event < end) ? m->next_event : end;
        double s = (stop - m->time) / SUBSTEPS;
        for (int n = 0; n < SUBSTEPS; n++) {
            memcpy(x0, x, sizeof x0);
            update(m); memcpy(k1, dx, sizeof k1);
            for (int j = 0; j < NX; j++) x[j] = x0[j] + s / 2 * k1[j];
            update(m); memcpy(k2, dx, sizeof k2);
            for (int j = 0; j < NX; j++) x[j] = x0[j] + s / 2 * k2[j];
            update(m); memcpy(k3, dx, sizeof k3);
            for (int j = 0; j < NX; j++) x[j] = x0[j] + s * k3[j];
            update(m); memcpy(k4, dx, sizeof k4);
            for (int j = 0; j < NX; j++) x[j] = x0[j] + s / 6 * (k1[j] + 2 * k2[j] + 2 * k3[j] + k4[j]);
        }
        m->time = stop;
        update(m);
        if (m->next_event >= 0 && m->time >= m->next_event - 1e-9 && event(m)) {
            *lastSuccessfulTime = m->time;
            logf_(m, fmi3Error, "fail_at reached");
            return fmi3Error;
        }
        if (m->terminate) break;
    }
    *terminate = m->terminate ? fmi3True : fmi3False;
    *lastSuccessfulTime = m->time;
    return fmi3OK;
}
