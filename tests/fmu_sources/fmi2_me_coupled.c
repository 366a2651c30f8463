/* FMI 2.0 Model Exchange models for strongly coupled systems (cosim.plants.strong), on the framework of
 * fmi2_me_models.c: compile with -DMODEL_INCLUDE='"fmi2_me_coupled.c"' and -DMODEL_<NAME>:
 *   LAG   x' = -k x + b u,  y = x + d u  (direct feedthrough u -> y)                              (state x)
 *   PAIR  two LAGs as one model, u1 = y2 and u2 = f y1 + o, the algebraic loop solved exactly  (states x1, x2)
 * Value references as in fmi2_me_models.c: states first, then their derivatives, then the rest.
 */
#if defined(MODEL_LAG)
enum { NX = 1, NZ = 0, NR = 7, NI = 0, X = 0, DER_X, U, Y, K, B, D };
static void start(Model *m) { m->r[X] = 0; m->r[U] = 0; m->r[K] = 1; m->r[B] = 1; m->r[D] = 0; }
static void derivatives(Model *m) { m->r[DER_X] = -m->r[K] * m->r[X] + m->r[B] * m->r[U]; }
static void indicators(Model *m, double *z) { (void)m; (void)z; }
static void event(Model *m) { (void)m; }
static void outputs(Model *m) { m->r[Y] = m->r[X] + m->r[D] * m->r[U]; }

#elif defined(MODEL_PAIR)
enum { NX = 2, NZ = 0, NR = 14, NI = 0, X1 = 0, X2, DER_X1, DER_X2, Y1, Y2, K1, B1, D1, K2, B2, D2, F, O };
static void start(Model *m) {
    m->r[X1] = 0; m->r[X2] = 0; m->r[K1] = 1; m->r[B1] = 1; m->r[D1] = 0; m->r[K2] = 1; m->r[B2] = 1; m->r[D2] = 0;
    m->r[F] = 1; m->r[O] = 0;
}
static double input1(Model *m) {   /* u1 = y2 = x2 + d2 (f (x1 + d1 u1) + o), solved for u1 */
    double *r = m->r;
    return (r[X2] + r[D2] * r[F] * r[X1] + r[D2] * r[O]) / (1 - r[D2] * r[F] * r[D1]);
}
static void derivatives(Model *m) {
    double *r = m->r, u1 = input1(m), u2 = r[F] * (r[X1] + r[D1] * u1) + r[O];
    r[DER_X1] = -r[K1] * r[X1] + r[B1] * u1;
    r[DER_X2] = -r[K2] * r[X2] + r[B2] * u2;
}
static void indicators(Model *m, double *z) { (void)m; (void)z; }
static void event(Model *m) { (void)m; }
static void outputs(Model *m) {
    double *r = m->r, u1 = input1(m);
    r[Y1] = r[X1] + r[D1] * u1;
    r[Y2] = r[X2] + r[D2] * (r[F] * r[Y1] + r[O]);
}

#else
#error "define one of MODEL_LAG, MODEL_PAIR"
#endif
