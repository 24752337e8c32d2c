/* Occlusion rays against hair as Embree's native round curves and meshes as
 * triangles: the ground truth of `hairgi verify --truth native`
 * (hairgi/native_curves.py loads it through ctypes and compiles it on first
 * use into a per-user cache).
 *
 * Build (hairgi/native_curves.py does it on first use), against the Embree 4
 * library of the embreex wheel (no headers there: native_curves_embree4.h
 * declares what is used):
 *   cc -O2 -fPIC -shared -fopenmp -DHG_EMBREE4 native_curves.c \
 *      .../embreex.libs/libembree4-*.so.4 -Wl,-rpath,.../embreex.libs -o libhg_embree.so
 * or against Debian's libembree-dev (Embree 3.13), the fallback:
 *   cc -O2 -fPIC -shared -fopenmp native_curves.c -lembree3 -o libhg_embree.so
 *
 * Each ray belongs to a receiver (ray i to receiver i / rays_per_receiver).
 * A receiver may carry its own strand: a geometry and a range [lo, hi] of
 * "ring intervals" (primitive * rings_per_segment + ring within the
 * segment, from the hit's segment parameter u). Hits on that geometry in
 * that range are passed through, as hairgi.groundtruth passes through the
 * tube triangles of the own strand near the receiver; and so is a hit where
 * the ray leaves a curve (it started inside a strand).
 */
#ifdef HG_EMBREE4
#include "native_curves_embree4.h"
#define HG_SCENE_FILTER_FLAG RTC_SCENE_FLAG_FILTER_FUNCTION_IN_ARGUMENTS
typedef struct RTCRayQueryContext HgBaseContext;
#else
#include <embree3/rtcore.h>
#define HG_SCENE_FILTER_FLAG RTC_SCENE_FLAG_CONTEXT_FILTER_FUNCTION
typedef struct RTCIntersectContext HgBaseContext;
#endif
#include <math.h>
#include <stdlib.h>
#include <time.h>
#include <omp.h>

typedef struct {
    RTCDevice device;
    RTCScene scene;
    /* Per geometry: rings per segment (0 for a mesh). */
    int n_geoms;
    int *geom_rings;
} HgScene;

typedef struct {
    HgBaseContext base; /* first: Embree passes this pointer to the filter */
    int own_geom;
    long long own_lo, own_hi;
    const HgScene *s;
} HgContext;

static double now(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec + 1e-9 * t.tv_nsec;
}

/* Embree's version as major * 10000 + minor * 100 + patch. */
long hg_embree_version(void) {
    RTCDevice d = rtcNewDevice(NULL);
    if (!d) return -1;
    long v = (long)rtcGetDeviceProperty(d, RTC_DEVICE_PROPERTY_VERSION);
    rtcReleaseDevice(d);
    return v;
}

HgScene *hg_scene_new(void) {
    HgScene *s = calloc(1, sizeof *s);
    if (!s) return NULL;
    s->device = rtcNewDevice(NULL);
    if (!s->device) {
        free(s);
        return NULL;
    }
    s->scene = rtcNewScene(s->device);
    return s;
}

static int remember(HgScene *s, unsigned id, int rings) {
    if ((int)id >= s->n_geoms) {
        int n = id + 1;
        int *g = realloc(s->geom_rings, n * sizeof(int));
        if (!g) return -1;
        s->geom_rings = g;
        for (int i = s->n_geoms; i < n; i++) g[i] = 0;
        s->n_geoms = n;
    }
    s->geom_rings[id] = rings;
    return (int)id;
}

/* Round curves: kind 0 linear, 1 bezier, 2 bspline, 3 catmull-rom;
 * `xyzr` 4 floats per vertex, `first` the first vertex of each segment
 * (its 2 or 4 vertices are consecutive), `rings` the ring intervals per
 * segment of the own-strand ranges. Returns the geometry id, -1 on failure. */
int hg_add_curves(HgScene *s, int kind, const float *xyzr, long n_vertices, const unsigned *first, long n_segments, int rings) {
    enum RTCGeometryType type = kind == 0 ? RTC_GEOMETRY_TYPE_ROUND_LINEAR_CURVE
                              : kind == 1 ? RTC_GEOMETRY_TYPE_ROUND_BEZIER_CURVE
                              : kind == 2 ? RTC_GEOMETRY_TYPE_ROUND_BSPLINE_CURVE
                                          : RTC_GEOMETRY_TYPE_ROUND_CATMULL_ROM_CURVE;
    RTCGeometry g = rtcNewGeometry(s->device, type);
    if (!g) return -1;
    float *v = rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT4, 4 * sizeof(float), n_vertices);
    unsigned *ix = rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT, sizeof(unsigned), n_segments);
    if (!v || !ix) {
        rtcReleaseGeometry(g);
        return -1;
    }
    for (long i = 0; i < 4L * n_vertices; i++) v[i] = xyzr[i];
    for (long i = 0; i < n_segments; i++) ix[i] = first[i];
    rtcCommitGeometry(g);
    unsigned id = rtcAttachGeometry(s->scene, g);
    rtcReleaseGeometry(g);
    return remember(s, id, rings > 0 ? rings : 1);
}

int hg_add_mesh(HgScene *s, const float *xyz, long n_vertices, const unsigned *tris, long n_tris) {
    RTCGeometry g = rtcNewGeometry(s->device, RTC_GEOMETRY_TYPE_TRIANGLE);
    if (!g) return -1;
    float *v = rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3, 3 * sizeof(float), n_vertices);
    unsigned *ix = rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3, 3 * sizeof(unsigned), n_tris);
    if (!v || !ix) {
        rtcReleaseGeometry(g);
        return -1;
    }
    for (long i = 0; i < 3L * n_vertices; i++) v[i] = xyz[i];
    for (long i = 0; i < 3L * n_tris; i++) ix[i] = tris[i];
    rtcCommitGeometry(g);
    unsigned id = rtcAttachGeometry(s->scene, g);
    rtcReleaseGeometry(g);
    return remember(s, id, 0);
}

/* Builds the BVH; returns the seconds it took, or -1 when Embree reports an error.
 * Compact: at 12M curve segments (30k curves x 400 CVs) 1.6 GiB of peak RSS
 * instead of 2.4 GiB and 15% less build CPU, for 25% fewer rays per CPU
 * second; the ground truth traces a few hundred thousand rays per scene, so
 * there the build and the memory count; a speed peer traces more. */
double hg_commit(HgScene *s, int compact) {
    double t0 = now();
    rtcSetSceneFlags(s->scene, HG_SCENE_FILTER_FLAG | (compact ? RTC_SCENE_FLAG_COMPACT : 0));
    rtcSetSceneBuildQuality(s->scene, RTC_BUILD_QUALITY_MEDIUM);
    rtcCommitScene(s->scene);
    if (rtcGetDeviceError(s->device) != RTC_ERROR_NONE) return -1.0;
    return now() - t0;
}

/* Passes through a hit on a curve that the ray is leaving and a hit on the
 * receiver's own strand within its ring-interval range. */
static void strand_filter(const struct RTCFilterFunctionNArguments *args) {
    const HgContext *c = (const HgContext *)args->context;
    const unsigned N = args->N;
    for (unsigned i = 0; i < N; i++) {
        if (args->valid[i] != -1) continue;
        /* The SoA layouts of rtcore_ray.h (its accessors are C++ only). */
        const float *hit = (const float *)args->hit, *ray = (const float *)args->ray;
        unsigned prim = ((const unsigned *)args->hit)[5 * N + i];
        unsigned geom = ((const unsigned *)args->hit)[6 * N + i];
        int rings = c->s->geom_rings[geom];
        if (!rings) continue; /* a mesh: always an occluder */
        float ng_dot_d = hit[0 * N + i] * ray[4 * N + i] + hit[1 * N + i] * ray[5 * N + i] + hit[2 * N + i] * ray[6 * N + i];
        if (ng_dot_d > 0.0f) {
            args->valid[i] = 0;
            continue;
        }
        if ((int)geom == c->own_geom) {
            float u = hit[3 * N + i];
            int ring = (int)floorf(u * rings);
            ring = ring < 0 ? 0 : (ring >= rings ? rings - 1 : ring);
            long long key = (long long)prim * rings + ring;
            if (key >= c->own_lo && key <= c->own_hi) args->valid[i] = 0;
        }
    }
}

/* A ray's context: the receiver's own strand (geometry, ring-interval range; -1: none). */
static void init_context(HgContext *c, const HgScene *s, int own_geom, long long lo, long long hi) {
#ifdef HG_EMBREE4
    for (int k = 0; k < 16; k++) c->base.words[k] = RTC_INVALID_GEOMETRY_ID;
#else
    rtcInitIntersectContext(&c->base);
    c->base.filter = strand_filter;
#endif
    c->own_geom = own_geom;
    c->own_lo = lo;
    c->own_hi = hi;
    c->s = s;
}

static void occluded1(const HgScene *s, HgContext *c, struct RTCRay *r) {
#ifdef HG_EMBREE4
    struct RTCOccludedArguments a = {0};
    a.flags = RTC_RAY_QUERY_FLAG_INVOKE_ARGUMENT_FILTER;
    a.feature_mask = RTC_FEATURE_FLAG_ALL;
    a.context = &c->base;
    a.filter = strand_filter;
    rtcOccluded1(s->scene, r, &a);
#else
    rtcOccluded1(s->scene, &c->base, r);
#endif
}

static void intersect1(const HgScene *s, HgContext *c, struct RTCRayHit *rh) {
#ifdef HG_EMBREE4
    struct RTCIntersectArguments a = {0};
    a.flags = RTC_RAY_QUERY_FLAG_INVOKE_ARGUMENT_FILTER;
    a.feature_mask = RTC_FEATURE_FLAG_ALL;
    a.context = &c->base;
    a.filter = strand_filter;
    rtcIntersect1(s->scene, rh, &a);
#else
    rtcIntersect1(s->scene, &c->base, rh);
#endif
}

/* Occluded flags of n rays (origins, unit directions, relative to the
 * scene; far end tfar) into `out`, on `threads` threads (0: all). Ray i
 * belongs to receiver i / per; own_geom[r] (-1: none), own_lo[r],
 * own_hi[r] its own strand's ring-interval range. Returns the seconds the
 * tracing took. */
double hg_occluded(const HgScene *s, long n, long per, const float *org, const float *dir, float tfar,
                   const int *own_geom, const long long *own_lo, const long long *own_hi, unsigned char *out, int threads) {
    double t0 = now();
#pragma omp parallel for schedule(dynamic, 4096) num_threads(threads > 0 ? threads : omp_get_max_threads())
    for (long i = 0; i < n; i++) {
        long r_ = i / per;
        HgContext c;
        init_context(&c, s, own_geom ? own_geom[r_] : -1, own_lo ? own_lo[r_] : 0, own_hi ? own_hi[r_] : -1);
        struct RTCRay r;
        r.org_x = org[3 * i];
        r.org_y = org[3 * i + 1];
        r.org_z = org[3 * i + 2];
        r.dir_x = dir[3 * i];
        r.dir_y = dir[3 * i + 1];
        r.dir_z = dir[3 * i + 2];
        r.tnear = 0.0f;
        r.tfar = tfar;
        r.mask = 0xFFFFFFFF;
        r.flags = 0;
        r.time = 0.0f;
        occluded1(s, &c, &r);
        out[i] = r.tfar < 0.0f; /* Embree sets tfar to -inf on a hit */
    }
    return now() - t0;
}

/* Occluded flags of n single rays, each with its own far end tfar[i]
 * (shadow rays towards a sphere light); hits leaving a curve pass. */
double hg_occluded_each(const HgScene *s, long n, const float *org, const float *dir, const float *tfar,
                        unsigned char *out, int threads) {
    double t0 = now();
#pragma omp parallel for schedule(dynamic, 4096) num_threads(threads > 0 ? threads : omp_get_max_threads())
    for (long i = 0; i < n; i++) {
        HgContext c;
        init_context(&c, s, -1, 0, -1);
        struct RTCRay r;
        r.org_x = org[3 * i];
        r.org_y = org[3 * i + 1];
        r.org_z = org[3 * i + 2];
        r.dir_x = dir[3 * i];
        r.dir_y = dir[3 * i + 1];
        r.dir_z = dir[3 * i + 2];
        r.tnear = 0.0f;
        r.tfar = tfar[i];
        r.mask = 0xFFFFFFFF;
        r.flags = 0;
        r.time = 0.0f;
        if (!(r.tfar > 0.0f)) {
            out[i] = 0;
            continue;
        }
        occluded1(s, &c, &r);
        out[i] = r.tfar < 0.0f;
    }
    return now() - t0;
}

/* Closest hits of n rays, with the same pass-through rules as hg_occluded
 * (a hit where the ray leaves a curve; the receiver's own strand in its
 * ring-interval range). Per ray: out_geom the geometry id (-1: no hit),
 * out_prim the primitive (curve segment or triangle), out_uvt (u, v, t)
 * and out_ng the unnormalised geometric normal Embree reports (for round
 * curves, the normal of the swept surface at the hit). Returns seconds. */
double hg_intersect(const HgScene *s, long n, long per, const float *org, const float *dir, float tfar,
                    const int *own_geom, const long long *own_lo, const long long *own_hi,
                    int *out_geom, unsigned *out_prim, float *out_uvt, float *out_ng, int threads) {
    double t0 = now();
#pragma omp parallel for schedule(dynamic, 4096) num_threads(threads > 0 ? threads : omp_get_max_threads())
    for (long i = 0; i < n; i++) {
        long r_ = i / per;
        HgContext c;
        init_context(&c, s, own_geom ? own_geom[r_] : -1, own_lo ? own_lo[r_] : 0, own_hi ? own_hi[r_] : -1);
        struct RTCRayHit rh;
        rh.ray.org_x = org[3 * i];
        rh.ray.org_y = org[3 * i + 1];
        rh.ray.org_z = org[3 * i + 2];
        rh.ray.dir_x = dir[3 * i];
        rh.ray.dir_y = dir[3 * i + 1];
        rh.ray.dir_z = dir[3 * i + 2];
        rh.ray.tnear = 0.0f;
        rh.ray.tfar = tfar;
        rh.ray.mask = 0xFFFFFFFF;
        rh.ray.flags = 0;
        rh.ray.time = 0.0f;
        rh.hit.geomID = RTC_INVALID_GEOMETRY_ID;
        rh.hit.primID = RTC_INVALID_GEOMETRY_ID;
#ifdef HG_EMBREE4
        rh.hit.inst[0] = RTC_INVALID_GEOMETRY_ID;
#else
        rh.hit.instID[0] = RTC_INVALID_GEOMETRY_ID;
#endif
        intersect1(s, &c, &rh);
        if (rh.hit.geomID == RTC_INVALID_GEOMETRY_ID) {
            out_geom[i] = -1;
            out_prim[i] = 0;
            out_uvt[3 * i] = out_uvt[3 * i + 1] = out_uvt[3 * i + 2] = 0.0f;
            out_ng[3 * i] = out_ng[3 * i + 1] = out_ng[3 * i + 2] = 0.0f;
            continue;
        }
        out_geom[i] = (int)rh.hit.geomID;
        out_prim[i] = rh.hit.primID;
        out_uvt[3 * i] = rh.hit.u;
        out_uvt[3 * i + 1] = rh.hit.v;
        out_uvt[3 * i + 2] = rh.ray.tfar;
        out_ng[3 * i] = rh.hit.Ng_x;
        out_ng[3 * i + 1] = rh.hit.Ng_y;
        out_ng[3 * i + 2] = rh.hit.Ng_z;
    }
    return now() - t0;
}

void hg_scene_free(HgScene *s) {
    if (!s) return;
    rtcReleaseScene(s->scene);
    rtcReleaseDevice(s->device);
    free(s->geom_rings);
    free(s);
}
