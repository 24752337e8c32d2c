/* The part of Embree 4's C API that native_curves.c uses, declared here
 * because the Embree 4 library hairgi links against by default is the one
 * the `embreex` wheel ships (embreex.libs/libembree4-*.so.4), and that
 * wheel ships no headers. Values and layouts as in Embree 4.3 / 4.4 built
 * with its defaults (one instance level; instance arrays on; min-width
 * off): the structures Embree writes into (the hit, the ray query context)
 * are declared larger than that, so a library built with more instance
 * levels writes into padding, never past the end.
 *
 * Used only with -DHG_EMBREE4 (hairgi/native_curves.py); with Debian's
 * libembree-dev (Embree 3) the real <embree3/rtcore.h> is included instead.
 */
#pragma once
#include <stdbool.h>
#include <stddef.h>
#include <sys/types.h>

typedef struct RTCDeviceTy *RTCDevice;
typedef struct RTCSceneTy *RTCScene;
typedef struct RTCGeometryTy *RTCGeometry;

#define RTC_INVALID_GEOMETRY_ID ((unsigned int)-1)

enum RTCError { RTC_ERROR_NONE = 0 };
enum RTCDeviceProperty { RTC_DEVICE_PROPERTY_VERSION = 0 };
enum RTCBuildQuality { RTC_BUILD_QUALITY_LOW = 0, RTC_BUILD_QUALITY_MEDIUM = 1, RTC_BUILD_QUALITY_HIGH = 2 };
enum RTCSceneFlags {
    RTC_SCENE_FLAG_NONE = 0,
    RTC_SCENE_FLAG_COMPACT = 1 << 1,
    RTC_SCENE_FLAG_FILTER_FUNCTION_IN_ARGUMENTS = 1 << 3,
};
enum RTCGeometryType {
    RTC_GEOMETRY_TYPE_TRIANGLE = 0,
    RTC_GEOMETRY_TYPE_ROUND_LINEAR_CURVE = 16,
    RTC_GEOMETRY_TYPE_ROUND_BEZIER_CURVE = 24,
    RTC_GEOMETRY_TYPE_ROUND_BSPLINE_CURVE = 32,
    RTC_GEOMETRY_TYPE_ROUND_CATMULL_ROM_CURVE = 58,
};
enum RTCBufferType { RTC_BUFFER_TYPE_INDEX = 0, RTC_BUFFER_TYPE_VERTEX = 1 };
enum RTCFormat {
    RTC_FORMAT_UINT = 0x5001,
    RTC_FORMAT_UINT3 = 0x5003,
    RTC_FORMAT_FLOAT3 = 0x9003,
    RTC_FORMAT_FLOAT4 = 0x9004,
};
/* RTCRayQueryFlags and RTCFeatureFlags. */
#define RTC_RAY_QUERY_FLAG_INVOKE_ARGUMENT_FILTER (1u << 1)
#define RTC_FEATURE_FLAG_ALL 0xffffffffu

struct __attribute__((aligned(16))) RTCRay {
    float org_x, org_y, org_z, tnear;
    float dir_x, dir_y, dir_z, time;
    float tfar;
    unsigned int mask, id, flags;
};

struct __attribute__((aligned(16))) RTCHit {
    float Ng_x, Ng_y, Ng_z;
    float u, v;
    unsigned int primID, geomID;
    unsigned int inst[16]; /* instID[levels], then instPrimID[levels]: padding for us */
};

struct RTCRayHit {
    struct RTCRay ray;
    struct RTCHit hit;
};

/* instID[levels] (and instPrimID[levels]); padding for us: filled with
 * RTC_INVALID_GEOMETRY_ID by hg_init_context (one level: the stack is empty). */
struct RTCRayQueryContext {
    unsigned int words[16];
};

struct RTCFilterFunctionNArguments {
    int *valid;
    void *geometryUserPtr;
    struct RTCRayQueryContext *context;
    struct RTCRayN *ray;
    struct RTCHitN *hit;
    unsigned int N;
};
typedef void (*RTCFilterFunctionN)(const struct RTCFilterFunctionNArguments *args);

struct RTCIntersectArguments {
    unsigned int flags;        /* enum RTCRayQueryFlags */
    unsigned int feature_mask; /* enum RTCFeatureFlags */
    struct RTCRayQueryContext *context;
    RTCFilterFunctionN filter;
    void *intersect;
    float min_width_factor; /* only read by a library built with min-width: 0 */
};

struct RTCOccludedArguments {
    unsigned int flags;
    unsigned int feature_mask;
    struct RTCRayQueryContext *context;
    RTCFilterFunctionN filter;
    void *occluded;
    float min_width_factor;
};

RTCDevice rtcNewDevice(const char *config);
void rtcReleaseDevice(RTCDevice device);
ssize_t rtcGetDeviceProperty(RTCDevice device, enum RTCDeviceProperty prop);
enum RTCError rtcGetDeviceError(RTCDevice device);
RTCScene rtcNewScene(RTCDevice device);
void rtcReleaseScene(RTCScene scene);
void rtcSetSceneFlags(RTCScene scene, enum RTCSceneFlags flags);
void rtcSetSceneBuildQuality(RTCScene scene, enum RTCBuildQuality quality);
void rtcCommitScene(RTCScene scene);
unsigned int rtcAttachGeometry(RTCScene scene, RTCGeometry geometry);
RTCGeometry rtcNewGeometry(RTCDevice device, enum RTCGeometryType type);
void rtcReleaseGeometry(RTCGeometry geometry);
void rtcCommitGeometry(RTCGeometry geometry);
void *rtcSetNewGeometryBuffer(RTCGeometry geometry, enum RTCBufferType type, unsigned int slot, enum RTCFormat format,
                              size_t byteStride, size_t itemCount);
void rtcIntersect1(RTCScene scene, struct RTCRayHit *rayhit, struct RTCIntersectArguments *args);
void rtcOccluded1(RTCScene scene, struct RTCRay *ray, struct RTCOccludedArguments *args);
