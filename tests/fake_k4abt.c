/* A stand-in for libk4abt + the parts of libk4a that kinfuse's ctypes binding calls.
 *
 * Compiled by tests/test_record_k4abt.py into a temporary shared library. Struct layouts are
 * declared the way k4atypes.h / k4abttypes.h declare them, so a layout mistake on the Python
 * side shows up as wrong numbers. The "tracker" is deterministic: a capture's body count is
 * depth[0] % 4, body i gets id 100 + i + depth[1], joint j of body i sits at
 * (1000 i + j, depth[2], ir[0]) with orientation (1, i, j, 0.5) and confidence (i + j) % 4.
 * The queue holds QUEUE_CAP captures; a full queue answers TIMEOUT, like the SDK. With
 * fake_set_paused(1) results are only handed out to a blocking pop or after shutdown.
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef struct { float rotation[9]; float translation[3]; } k4a_calibration_extrinsics_t;
typedef struct { int type; unsigned int parameter_count; float v[15]; } k4a_calibration_intrinsics_t;
typedef struct {
    k4a_calibration_extrinsics_t extrinsics;
    k4a_calibration_intrinsics_t intrinsics;
    int resolution_width;
    int resolution_height;
    float metric_radius;
} k4a_calibration_camera_t;
typedef struct {
    k4a_calibration_camera_t depth_camera_calibration;
    k4a_calibration_camera_t color_camera_calibration;
    k4a_calibration_extrinsics_t extrinsics[4][4];
    int depth_mode;
    int color_resolution;
} k4a_calibration_t;

typedef struct { float x, y, z; } k4a_float3_t;
typedef struct { float w, x, y, z; } k4a_quaternion_t;
typedef struct { k4a_float3_t position; k4a_quaternion_t orientation; int confidence_level; } k4abt_joint_t;
typedef struct { k4abt_joint_t joints[32]; } k4abt_skeleton_t;
typedef struct { int sensor_orientation; int processing_mode; int gpu_device_id; const char *model_path; } k4abt_tracker_configuration_t;

typedef struct image { int refs; int format, w, h, stride; uint64_t ts; uint8_t *buffer; } image_t;
typedef struct capture { int refs; image_t *depth; image_t *ir; } capture_t;

#define QUEUE_CAP 2
typedef struct {
    int shut;
    int width, height;
    capture_t *queue[QUEUE_CAP];
    int count;
} tracker_t;

typedef struct { uint32_t n; uint32_t ids[4]; k4abt_skeleton_t skel[4]; uint64_t ts; } frame_t;

static k4abt_tracker_configuration_t last_config;
static char last_model[256];
static int live_trackers = 0;
static int live_captures = 0;
static int live_images = 0;
static int paused = 0; /* results wait (as if the GPU were busy) unless the caller blocks */

void fake_set_paused(int value) { paused = value; }

int fake_live_objects(void) { return live_trackers + live_captures + live_images; }
int fake_last_config(int *orientation, int *mode, int *gpu, char *model, int size) {
    *orientation = last_config.sensor_orientation;
    *mode = last_config.processing_mode;
    *gpu = last_config.gpu_device_id;
    strncpy(model, last_model, size);
    return 0;
}

int k4a_calibration_get_from_raw(char *raw, size_t size, int depth_mode, int color_resolution,
                                 k4a_calibration_t *calib) {
    static const int dims[5][2] = {{0, 0}, {320, 288}, {640, 576}, {512, 512}, {1024, 1024}};
    if (raw == NULL || size != strlen(raw) + 1 || strstr(raw, "CalibrationInformation") == NULL)
        return 1;
    if (depth_mode < 1 || depth_mode > 4) return 1;
    memset(calib, 0, sizeof(*calib));
    calib->depth_mode = depth_mode;
    calib->color_resolution = color_resolution;
    calib->depth_camera_calibration.resolution_width = dims[depth_mode][0];
    calib->depth_camera_calibration.resolution_height = dims[depth_mode][1];
    calib->depth_camera_calibration.metric_radius = 1.7f;
    return 0;
}

int k4a_image_create(int format, int w, int h, int stride, image_t **out) {
    image_t *im = calloc(1, sizeof(image_t));
    im->refs = 1; im->format = format; im->w = w; im->h = h; im->stride = stride;
    im->buffer = calloc((size_t)h, (size_t)stride);
    live_images++;
    *out = im;
    return 0;
}
uint8_t *k4a_image_get_buffer(image_t *im) { return im ? im->buffer : NULL; }
void k4a_image_set_device_timestamp_usec(image_t *im, uint64_t ts) { im->ts = ts; }
void k4a_image_release(image_t *im) {
    if (im && --im->refs == 0) { free(im->buffer); free(im); live_images--; }
}

int k4a_capture_create(capture_t **out) {
    capture_t *c = calloc(1, sizeof(capture_t));
    c->refs = 1;
    live_captures++;
    *out = c;
    return 0;
}
void k4a_capture_release(capture_t *c) {
    if (c && --c->refs == 0) {
        k4a_image_release(c->depth);
        k4a_image_release(c->ir);
        free(c);
        live_captures--;
    }
}
void k4a_capture_set_depth_image(capture_t *c, image_t *im) { im->refs++; c->depth = im; }
void k4a_capture_set_ir_image(capture_t *c, image_t *im) { im->refs++; c->ir = im; }

int k4abt_tracker_create(const k4a_calibration_t *calib, k4abt_tracker_configuration_t config,
                         tracker_t **out) {
    last_config = config;
    last_model[0] = 0;
    if (config.model_path) strncpy(last_model, config.model_path, sizeof(last_model) - 1);
    if (calib->depth_mode == 0 || config.processing_mode > 4) return 1;
    tracker_t *t = calloc(1, sizeof(tracker_t));
    t->width = calib->depth_camera_calibration.resolution_width;
    t->height = calib->depth_camera_calibration.resolution_height;
    live_trackers++;
    *out = t;
    return 0;
}
void k4abt_tracker_shutdown(tracker_t *t) { t->shut = 1; }
void k4abt_tracker_destroy(tracker_t *t) {
    for (int i = 0; i < t->count; i++) k4a_capture_release(t->queue[i]);
    free(t);
    live_trackers--;
}

int k4abt_tracker_enqueue_capture(tracker_t *t, capture_t *c, int timeout_ms) {
    (void)timeout_ms;
    if (t->shut || c == NULL || c->depth == NULL || c->ir == NULL) return 1;
    if (c->depth->w != t->width || c->depth->h != t->height) return 1;
    if (t->count == QUEUE_CAP) return 2;
    c->refs++;
    t->queue[t->count++] = c;
    return 0;
}

int k4abt_tracker_pop_result(tracker_t *t, frame_t **out, int timeout_ms) {
    if (t->count == 0) return t->shut ? 1 : 2;
    if (paused && !t->shut && timeout_ms == 0) return 2;
    capture_t *c = t->queue[0];
    memmove(t->queue, t->queue + 1, sizeof(capture_t *) * (size_t)(t->count - 1));
    t->count--;
    const uint16_t *depth = (const uint16_t *)c->depth->buffer;
    const uint16_t *ir = (const uint16_t *)c->ir->buffer;
    frame_t *f = calloc(1, sizeof(frame_t));
    f->n = depth[0] % 4;
    f->ts = c->depth->ts;
    for (uint32_t i = 0; i < f->n; i++) {
        f->ids[i] = 100 + i + depth[1];
        for (int j = 0; j < 32; j++) {
            k4abt_joint_t *jt = &f->skel[i].joints[j];
            jt->position.x = 1000.0f * i + j;
            jt->position.y = depth[2];
            jt->position.z = ir[0];
            jt->orientation.w = 1.0f;
            jt->orientation.x = (float)i;
            jt->orientation.y = (float)j;
            jt->orientation.z = 0.5f;
            jt->confidence_level = (int)((i + j) % 4);
        }
    }
    k4a_capture_release(c);
    *out = f;
    return 0;
}

void k4abt_frame_release(frame_t *f) { free(f); }
uint32_t k4abt_frame_get_num_bodies(frame_t *f) { return f->n; }
int k4abt_frame_get_body_skeleton(frame_t *f, uint32_t i, k4abt_skeleton_t *s) {
    if (i >= f->n) return 1;
    *s = f->skel[i];
    return 0;
}
uint32_t k4abt_frame_get_body_id(frame_t *f, uint32_t i) { return i < f->n ? f->ids[i] : 0xFFFFFFFFu; }
uint64_t k4abt_frame_get_device_timestamp_usec(frame_t *f) { return f->ts; }
