/* Winograd transforms, portable reference: a 4-lane vector of plain C that compilers map to
 * whatever SIMD the baseline has. */
typedef struct {
    float v[4];
} pyd_vec4;

static inline pyd_vec4 vec4_load(const float *p) {
    pyd_vec4 r = {{p[0], p[1], p[2], p[3]}};
    return r;
}
static inline void vec4_store(float *p, pyd_vec4 a) {
    for (int i = 0; i < 4; i++) p[i] = a.v[i];
}
static inline pyd_vec4 vec4_zero(void) {
    pyd_vec4 r = {{0, 0, 0, 0}};
    return r;
}
static inline pyd_vec4 vec4_add(pyd_vec4 a, pyd_vec4 b) {
    for (int i = 0; i < 4; i++) a.v[i] += b.v[i];
    return a;
}
static inline pyd_vec4 vec4_sub(pyd_vec4 a, pyd_vec4 b) {
    for (int i = 0; i < 4; i++) a.v[i] -= b.v[i];
    return a;
}
static inline pyd_vec4 vec4_muls(pyd_vec4 a, float s) {
    for (int i = 0; i < 4; i++) a.v[i] *= s;
    return a;
}
static inline pyd_vec4 vec4_fmas(pyd_vec4 a, pyd_vec4 b, float s) {
    for (int i = 0; i < 4; i++) a.v[i] += b.v[i] * s;
    return a;
}
static inline pyd_vec4 vec4_leaky(pyd_vec4 a, float alpha) {
    for (int i = 0; i < 4; i++) a.v[i] = a.v[i] < 0.0f ? a.v[i] * alpha : a.v[i];
    return a;
}

/* And a 2-lane vector of doubles for the kernel transform. */
typedef struct {
    double v[2];
} pyd_dvec2;

static inline pyd_dvec2 dvec2_load(const double *p) {
    pyd_dvec2 r = {{p[0], p[1]}};
    return r;
}
static inline void dvec2_store(double *p, pyd_dvec2 a) {
    p[0] = a.v[0];
    p[1] = a.v[1];
}
static inline pyd_dvec2 dvec2_loadf(const float *p) {
    pyd_dvec2 r = {{p[0], p[1]}};
    return r;
}
static inline void dvec2_storef(float *p, pyd_dvec2 a) {
    p[0] = (float)a.v[0];
    p[1] = (float)a.v[1];
}
static inline pyd_dvec2 dvec2_add(pyd_dvec2 a, pyd_dvec2 b) {
    for (int i = 0; i < 2; i++) a.v[i] += b.v[i];
    return a;
}
static inline pyd_dvec2 dvec2_sub(pyd_dvec2 a, pyd_dvec2 b) {
    for (int i = 0; i < 2; i++) a.v[i] -= b.v[i];
    return a;
}
static inline pyd_dvec2 dvec2_muls(pyd_dvec2 a, double s) {
    for (int i = 0; i < 2; i++) a.v[i] *= s;
    return a;
}

#define PYD_WINO_SUFFIX scalar
#define VEC pyd_vec4
#define VL 4
#define VLOAD(p) vec4_load(p)
#define VSTORE(p, v) vec4_store(p, v)
#define VZERO() vec4_zero()
#define VADD(a, b) vec4_add(a, b)
#define VSUB(a, b) vec4_sub(a, b)
#define VMULS(a, s) vec4_muls(a, s)
#define VFMAS(a, b, s) vec4_fmas(a, b, s)
#define VLEAKY(x, alpha) vec4_leaky(x, alpha)
#define DVEC pyd_dvec2
#define DVL 2
#define DLOAD(p) dvec2_load(p)
#define DSTORE(p, v) dvec2_store(p, v)
#define DLOADF(p) dvec2_loadf(p)
#define DSTOREF(p, v) dvec2_storef(p, v)
#define DADD(a, b) dvec2_add(a, b)
#define DSUB(a, b) dvec2_sub(a, b)
#define DMULS(a, s) dvec2_muls(a, s)
#include "winograd_transforms.inc"
