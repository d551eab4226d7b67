/* codemapping C ABI: a dense mapper beside a SLAM system (ORB-SLAM3 and the like).
 *
 * One cm_mapper owns a worker thread and the GPU. Submitting never blocks on the GPU: when the
 * mapper falls behind, pending windows are coalesced (their keyframes are kept). Every call
 * returns a cm_status; on failure cm_last_error() gives a message naming the input and the
 * problem (thread-local, valid until the next call on this thread). No Rust panic crosses this
 * boundary. All buffers are caller-owned with explicit sizes. Conventions: camera x right,
 * y down, z forward; pixel centres at integer coordinates; poses are camera-to-world T_wc,
 * row-major 4x4; depth in metres (camera z), 0 = invalid.
 */
#ifndef CODEMAPPING_H
#define CODEMAPPING_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef enum cm_status {
    CM_OK = 0,
    CM_ERR_INVALID = 1,          /* a caller-supplied value is invalid (message names it) */
    CM_ERR_GPU = 2,              /* no adapter, device lost, kernel failure */
    CM_ERR_IO = 3,               /* a file could not be read or written */
    CM_ERR_WEIGHTS = 4,          /* the weights file is malformed or mismatched */
    CM_ERR_NULL = 5,             /* a required pointer is NULL */
    CM_ERR_NOT_FOUND = 6,        /* no depth yet for that keyframe id */
    CM_ERR_BUFFER_TOO_SMALL = 7, /* sizes were written; call again with larger buffers */
    CM_ERR_PANIC = 8             /* an internal error was caught at the boundary */
} cm_status;

typedef struct cm_mapper cm_mapper;

typedef struct cm_options {
    float volume_min[3];      /* dense grid only: the world-space box fused (m) */
    float volume_max[3];
    float voxel_size;         /* m; a dense grid must fit the GPU's largest binding */
    float truncation_voxels;  /* TSDF truncation in voxels (>= 1), e.g. 4 */
    uint32_t queue_capacity;  /* pending windows before coalescing, >= 1 (0 = default 2) */
    uint32_t max_blocks;      /* 0: dense grid over the box; > 0: voxel blocks (8^3 voxels, 4 KiB
                                 each) allocated on demand, at most this many, within 512 blocks
                                 of the origin along each axis; the box is ignored */
    uint32_t retained_keyframes; /* keyframes whose host copies are kept (~0.8 MB each), >= 8
                                    (0 = default 128); older ones are frozen: still in the volume,
                                    never refined again, no longer given by cm_get_depth */
    uint32_t refinement;      /* 0: auto (refine windows when the weights' code has a per-pixel
                                 basis; the embedded v2 weights have none, and refining them
                                 changes nothing), 1: always, 2: never */
    uint32_t flip_average;    /* 0: default (on), 1: on, 2: off. On: each keyframe is predicted
                                 from its image and its mirror image, averaged (a little more
                                 accurate, twice the network's time) */
} cm_options;

typedef struct cm_observation {
    float u, v;                  /* pixel in the keyframe's image */
    float depth_z;               /* camera-z depth of the map point (m), > 0 */
    float reprojection_error_px; /* mean reprojection error of the map point, >= 0 */
    uint64_t landmark_id;        /* the SLAM map point id (shared across keyframes) */
} cm_observation;

typedef struct cm_keyframe {
    uint64_t id;
    double timestamp;
    double fx, fy, cx, cy;       /* pinhole intrinsics of `gray` */
    uint32_t width, height;
    double t_wc[16];             /* camera-to-world, row-major */
    const float *gray;           /* width * height values in [0, 1], row-major */
    size_t gray_len;
    const cm_observation *observations;
    size_t num_observations;
    const uint64_t *covisible_ids;     /* may be NULL when num_covisible == 0 */
    const uint32_t *covisible_weights; /* shared landmarks with each covisible keyframe */
    size_t num_covisible;
} cm_keyframe;

/* The message of the last failed call on this thread ("" if none). */
const char *cm_last_error(void);

/* Creates a mapper. weights_path NULL: the embedded default weights. */
cm_status cm_mapper_create(const char *weights_path, const cm_options *options, cm_mapper **out);

/* Submits the keyframes not sent before and a window of ids in time order (newest last; ids
 * from this call or earlier ones; 1 id = prediction and fusion only). *coalesced (may be NULL)
 * gets the number of pending windows dropped to make room (their keyframes are kept). */
cm_status cm_submit_window(cm_mapper *m, const cm_keyframe *new_keyframes, size_t num_new,
                           const uint64_t *window_ids, size_t window_len, uint32_t *coalesced);

/* Waits until every submitted window is processed (offline use). */
cm_status cm_flush(cm_mapper *m);

/* The latest depth (and, if `uncertainty` is not NULL, its Laplace scale in metres) of a keyframe,
 * at the network resolution: *width x *height values (written even on CM_ERR_BUFFER_TOO_SMALL).
 * *revision: 0 = single-view prediction, +1 per refinement. */
cm_status cm_get_depth(cm_mapper *m, uint64_t id, float *depth, float *uncertainty, size_t capacity,
                       uint32_t *width, uint32_t *height, uint32_t *revision);

/* Extracts the mesh of the volume fused so far into caller buffers: positions and normals
 * (3 floats per vertex), triangles (3 indices each). Sizes are written first; on
 * CM_ERR_BUFFER_TOO_SMALL call again with larger buffers (the extracted mesh is kept until the
 * next extraction, so the second call does not extract again). */
cm_status cm_extract_mesh(cm_mapper *m, float *positions, float *normals, size_t vertex_capacity,
                          uint32_t *triangles, size_t triangle_capacity, size_t *num_vertices,
                          size_t *num_triangles);

/* Extracts the mesh and writes it as binary PLY: positions, normals and gray vertex colours (the
 * keyframes' fused intensity; cm_extract_mesh does not return them). */
cm_status cm_write_mesh_ply(cm_mapper *m, const char *path, size_t *num_vertices, size_t *num_triangles);

/* Drains the queue, stops the worker and frees the mapper (NULL is a no-op). Call it before the
 * process exits: a mapper still alive then has a worker thread and a Vulkan device running while
 * the process's static destructors (the driver's among them) run. */
void cm_mapper_destroy(cm_mapper *m);

/* Hands the library's log messages (its refinement choice, coalesced windows, device rebuilds, a
 * slow driver) to `callback`, from any thread, up to `max_level` (1 error, 2 warning, 3 info,
 * 4 debug, 5 trace); `message` is valid during the call only. NULL removes the callback.
 * CM_ERR_INVALID for another level, or when the process already has another (Rust) logger. */
typedef void (*cm_log_callback)(int level, const char *message, void *user_data);
cm_status cm_set_log_callback(cm_log_callback callback, int max_level, void *user_data);

#ifdef __cplusplus
}
#endif

#endif /* CODEMAPPING_H */
