/* A minimal C client of include/codemapping.h: three keyframes of a camera sliding in front of a
 * textured wall at z = 2 m, with sparse map points on it; windows refined, depth read back, the
 * mesh extracted with the two-call buffer protocol, and a bad keyframe rejected with a message.
 * Build: cc -I include examples/c/minimal.c -L target/release -lcodemapping -lm -o minimal
 * Run:   LD_LIBRARY_PATH=target/release ./minimal  (prints "ok" and exits 0) */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "codemapping.h"

#define W 160
#define H 120

static int fail(const char *what, cm_status s) {
    fprintf(stderr, "%s failed: status %d: %s\n", what, (int)s, cm_last_error());
    return 1;
}

/* Keyframe i: camera at x = 0.03 i, looking down +z at the wall z = 2. */
static void make_keyframe(uint64_t i, float *gray, cm_observation *obs, size_t *n_obs, cm_keyframe *kf) {
    double fx = 140.0, cx = 79.5, cy = 59.5, tx = 0.03 * (double)i;
    for (int y = 0; y < H; y++)
        for (int x = 0; x < W; x++)
            gray[y * W + x] = 0.5f + 0.4f * (float)sin(((x - cx) * 2.0 / fx + tx) * 20.0);
    size_t n = 0;
    for (uint64_t l = 0; l < 200; l++) {
        double wx = -1.0 + 0.02 * (double)(l % 100), wy = -0.6 + 0.6 * (double)(l / 100), wz = 2.0;
        double u = fx * (wx - tx) / wz + cx, v = fx * wy / wz + cy;
        if (u < 0 || v < 0 || u > W - 1 || v > H - 1) continue;
        obs[n].u = (float)u;
        obs[n].v = (float)v;
        obs[n].depth_z = (float)wz;
        obs[n].reprojection_error_px = 0.5f;
        obs[n].landmark_id = l;
        n++;
    }
    *n_obs = n;
    memset(kf, 0, sizeof *kf);
    kf->id = i;
    kf->timestamp = 0.1 * (double)i;
    kf->fx = fx; kf->fy = fx; kf->cx = cx; kf->cy = cy;
    kf->width = W; kf->height = H;
    double t[16] = {1, 0, 0, tx, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
    memcpy(kf->t_wc, t, sizeof t);
    kf->gray = gray;
    kf->gray_len = W * H;
    kf->observations = obs;
    kf->num_observations = n;
}

/* The library's log messages, counted here (a host would pass them to its own log). */
static int refinement_notes = 0;
static void on_log(int level, const char *message, void *user_data) {
    (void)user_data;
    if (level <= 3 && strstr(message, "refinement") != NULL) refinement_notes++;
}

int main(void) {
    cm_status s = cm_set_log_callback(on_log, 3, NULL);
    if (s != CM_OK) return fail("cm_set_log_callback", s);
    /* Voxel blocks on demand (max_blocks > 0): no bounds needed. */
    /* refinement 1 (always): auto (0) skips it for the embedded weights, whose code has no per-pixel
     * basis; this example shows a refined window. flip_average 0: the default (on). */
    cm_options opt = {{0, 0, 0}, {0, 0, 0}, 0.04f, 4.0f, 0, 4096, 0, 1, 0};
    cm_mapper *m = NULL;
    s = cm_mapper_create(NULL, &opt, &m);
    if (s != CM_OK) return fail("cm_mapper_create", s);
    if (refinement_notes != 1) {
        fprintf(stderr, "expected 1 logged refinement note, got %d\n", refinement_notes);
        return 1;
    }
    if ((s = cm_set_log_callback(on_log, 7, NULL)) != CM_ERR_INVALID || strstr(cm_last_error(), "log level: 7") == NULL)
        return fail("log level 7 (expected CM_ERR_INVALID)", s);
    if ((s = cm_set_log_callback(NULL, 3, NULL)) != CM_OK) return fail("removing the log callback", s);

    static float gray[3][W * H];
    static cm_observation obs[3][200];
    cm_keyframe kf[3];
    size_t n_obs;
    for (uint64_t i = 0; i < 3; i++) {
        make_keyframe(i, gray[i], obs[i], &n_obs, &kf[i]);
        uint64_t window[3] = {0, 1, 2};
        size_t len = (size_t)i + 1;
        uint32_t coalesced = 0;
        s = cm_submit_window(m, &kf[i], 1, window, len, &coalesced);
        if (s != CM_OK) return fail("cm_submit_window", s);
    }
    if ((s = cm_flush(m)) != CM_OK) return fail("cm_flush", s);

    uint32_t w = 0, h = 0, rev = 0;
    s = cm_get_depth(m, 2, NULL, NULL, 0, &w, &h, &rev);
    if (s != CM_ERR_NULL) return fail("cm_get_depth with a NULL buffer (expected CM_ERR_NULL)", s);
    float small[4];
    s = cm_get_depth(m, 2, small, NULL, 4, &w, &h, &rev);
    if (s != CM_ERR_BUFFER_TOO_SMALL || w == 0 || h == 0) return fail("cm_get_depth sizes", s);
    float *depth = malloc(sizeof(float) * w * h), *sigma = malloc(sizeof(float) * w * h);
    if ((s = cm_get_depth(m, 2, depth, sigma, (size_t)w * h, &w, &h, &rev)) != CM_OK) return fail("cm_get_depth", s);
    double sum = 0;
    size_t valid = 0;
    for (size_t p = 0; p < (size_t)w * h; p++)
        if (depth[p] > 0) { sum += depth[p]; valid++; }
    if (valid < (size_t)w * h / 2 || rev < 1) {
        fprintf(stderr, "depth of keyframe 2: %zu valid pixels, revision %u\n", valid, rev);
        return 1;
    }
    if ((s = cm_get_depth(m, 99, depth, NULL, (size_t)w * h, &w, &h, &rev)) != CM_ERR_NOT_FOUND) return fail("unknown id", s);

    size_t nv = 0, nt = 0;
    s = cm_extract_mesh(m, NULL, NULL, 0, NULL, 0, &nv, &nt);
    if (s != CM_ERR_BUFFER_TOO_SMALL && !(s == CM_OK && nv == 0)) return fail("cm_extract_mesh sizes", s);
    float *pos = malloc(sizeof(float) * 3 * (nv + 1)), *nrm = malloc(sizeof(float) * 3 * (nv + 1));
    uint32_t *tri = malloc(sizeof(uint32_t) * 3 * (nt + 1));
    if ((s = cm_extract_mesh(m, pos, nrm, nv, tri, nt, &nv, &nt)) != CM_OK) return fail("cm_extract_mesh", s);
    for (size_t t = 0; t < 3 * nt; t++)
        if (tri[t] >= nv) { fprintf(stderr, "triangle index %u >= %zu vertices\n", tri[t], nv); return 1; }

    /* A bad keyframe: NaN depth on one observation. */
    float g3[W * H];
    cm_observation o3[200];
    cm_keyframe bad;
    make_keyframe(3, g3, o3, &n_obs, &bad);
    o3[0].depth_z = NAN;
    uint64_t window[2] = {2, 3};
    s = cm_submit_window(m, &bad, 1, window, 2, NULL);
    if (s != CM_ERR_INVALID || strstr(cm_last_error(), "keyframe 3") == NULL) return fail("bad keyframe (expected CM_ERR_INVALID)", s);

    printf("ok: %ux%u depth, mean %.3f m over %zu pixels, revision %u; mesh %zu vertices, %zu triangles\n",
           w, h, sum / (double)valid, valid, rev, nv, nt);
    cm_mapper_destroy(m);
    free(depth); free(sigma); free(pos); free(nrm); free(tri);
    return 0;
}
