/* Occlusion rays against hair as Embree's native round curves and meshes as
 * triangles: the ray tracer a renderer would use, as the peer of hairgi's
 * point-based AO (benches/native_curves.py drives it through ctypes).
 *
 * Build: cc -O2 -fPIC -shared -fopenmp hg_embree.c -lembree3 -o libhg_embree.so
 * (Debian's libembree-dev, Embree 3.13).
 *
 * A ray may carry its receiver's own strand (geometry, curve, distance): hits
 * on that curve nearer than the distance are passed through, as
 * hairgi.groundtruth passes through the own strand near the receiver; and so
 * is a hit where the ray leaves a curve.
 */
#include <embree3/rtcore.h>
#include <math.h>
#include <stdlib.h>
#include <time.h>
#include <omp.h>

typedef struct {
    RTCDevice device;
    RTCScene scene;
    /* Per geometry: the curve of each primitive (NULL for a mesh). */
    int n_geoms;
    int *geom_is_curve;
    const int **prim_curve;
} HgScene;

typedef struct {
    struct RTCIntersectContext base; /* first: Embree passes this pointer */
    int own_geom, own_curve;
    float own_dist;
    const HgScene *s;
} HgContext;

static double now(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec + 1e-9 * t.tv_nsec;
}

HgScene *hg_scene_new(void) {
    HgScene *s = calloc(1, sizeof *s);
    s->device = rtcNewDevice(NULL);
    if (!s->device) {
        free(s);
        return NULL;
    }
    s->scene = rtcNewScene(s->device);
    return s;
}

static void remember(HgScene *s, unsigned id, int is_curve, const int *prim_curve) {
    if ((int)id >= s->n_geoms) {
        int n = id + 1;
        s->geom_is_curve = realloc(s->geom_is_curve, n * sizeof(int));
        s->prim_curve = realloc(s->prim_curve, n * sizeof(int *));
        for (int i = s->n_geoms; i < n; i++) {
            s->geom_is_curve[i] = 0;
            s->prim_curve[i] = NULL;
        }
        s->n_geoms = n;
    }
    s->geom_is_curve[id] = is_curve;
    s->prim_curve[id] = prim_curve;
}

/* Round curves: kind 0 linear, 1 bezier, 2 bspline, 3 catmull-rom;
 * `xyzr` 4 floats per vertex, `first` the first vertex of each segment
 * (2 or 4 consecutive vertices), `prim_curve` the curve of each segment
 * (kept by reference: it must outlive the scene). Returns the geometry id. */
int hg_add_curves(HgScene *s, int kind, const float *xyzr, int n_vertices, const unsigned *first, int n_segments, const int *prim_curve) {
    enum RTCGeometryType type = kind == 0 ? RTC_GEOMETRY_TYPE_ROUND_LINEAR_CURVE
                              : kind == 1 ? RTC_GEOMETRY_TYPE_ROUND_BEZIER_CURVE
                              : kind == 2 ? RTC_GEOMETRY_TYPE_ROUND_BSPLINE_CURVE
                                          : RTC_GEOMETRY_TYPE_ROUND_CATMULL_ROM_CURVE;
    RTCGeometry g = rtcNewGeometry(s->device, type);
    float *v = rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT4, 4 * sizeof(float), n_vertices);
    for (long i = 0; i < 4L * n_vertices; i++) v[i] = xyzr[i];
    unsigned *ix = rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT, sizeof(unsigned), n_segments);
    for (int i = 0; i < n_segments; i++) ix[i] = first[i];
    rtcCommitGeometry(g);
    unsigned id = rtcAttachGeometry(s->scene, g);
    rtcReleaseGeometry(g);
    remember(s, id, 1, prim_curve);
    return (int)id;
}

int hg_add_mesh(HgScene *s, const float *xyz, int n_vertices, const unsigned *tris, int n_tris) {
    RTCGeometry g = rtcNewGeometry(s->device, RTC_GEOMETRY_TYPE_TRIANGLE);
    float *v = rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3, 3 * sizeof(float), n_vertices);
    for (long i = 0; i < 3L * n_vertices; i++) v[i] = xyz[i];
    unsigned *ix = rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3, 3 * sizeof(unsigned), n_tris);
    for (long i = 0; i < 3L * n_tris; i++) ix[i] = tris[i];
    rtcCommitGeometry(g);
    unsigned id = rtcAttachGeometry(s->scene, g);
    rtcReleaseGeometry(g);
    remember(s, id, 0, NULL);
    return (int)id;
}

/* Builds the BVH; returns the seconds it took. */
double hg_commit(HgScene *s) {
    double t0 = now();
    rtcSetSceneFlags(s->scene, RTC_SCENE_FLAG_CONTEXT_FILTER_FUNCTION);
    rtcSetSceneBuildQuality(s->scene, RTC_BUILD_QUALITY_MEDIUM);
    rtcCommitScene(s->scene);
    return now() - t0;
}

/* Passes through a hit on a curve that the ray is leaving (it started inside
 * a strand: its own, or one that interpenetrates it) and a hit on the
 * receiver's own strand nearer than its distance, as hairgi.groundtruth does
 * with its tubes. */
static void strand_filter(const struct RTCFilterFunctionNArguments *args) {
    const HgContext *c = (const HgContext *)args->context;
    const unsigned N = args->N;
    for (unsigned i = 0; i < N; i++) {
        if (args->valid[i] != -1) continue;
        /* The SoA layouts of rtcore_ray.h (its accessors are C++ only). */
        const float *hit = (const float *)args->hit, *ray = (const float *)args->ray;
        unsigned prim = ((const unsigned *)args->hit)[5 * N + i];
        unsigned geom = ((const unsigned *)args->hit)[6 * N + i];
        if (!c->s->geom_is_curve[geom]) continue;
        float ng_dot_d = hit[0 * N + i] * ray[4 * N + i] + hit[1 * N + i] * ray[5 * N + i] + hit[2 * N + i] * ray[6 * N + i];
        float t = ray[8 * N + i]; /* the hit's distance */
        if (ng_dot_d > 0.0f || ((int)geom == c->own_geom && c->s->prim_curve[geom][prim] == c->own_curve && t < c->own_dist))
            args->valid[i] = 0;
    }
}

/* Occluded flags of n rays (origins, unit directions, far ends; own strand
 * per ray or geometry -1) into `out`, on `threads` threads (0: all).
 * Returns the seconds the tracing took. */
double hg_occluded(const HgScene *s, long n, const float *org, const float *dir, const float *tfar, const int *own_geom, const int *own_curve, const float *own_dist, unsigned char *out, int threads) {
    double t0 = now();
    (void)threads;
#pragma omp parallel for schedule(dynamic, 4096) num_threads(threads > 0 ? threads : omp_get_max_threads())
    for (long i = 0; i < n; i++) {
        HgContext c;
        rtcInitIntersectContext(&c.base);
        c.base.filter = strand_filter;
        c.own_geom = own_geom ? own_geom[i] : -1;
        c.own_curve = own_curve ? own_curve[i] : -1;
        c.own_dist = own_dist ? own_dist[i] : 0.0f;
        c.s = s;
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
        rtcOccluded1(s->scene, &c.base, &r);
        out[i] = r.tfar < 0.0f; /* Embree sets tfar to -inf on a hit */
    }
    return now() - t0;
}

void hg_scene_free(HgScene *s) {
    if (!s) return;
    rtcReleaseScene(s->scene);
    rtcReleaseDevice(s->device);
    free(s->geom_is_curve);
    free(s->prim_curve);
    free(s);
}
