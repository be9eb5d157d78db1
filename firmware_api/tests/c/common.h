/* Helpers shared by the C test programs: raw fixture files, checks, observations. */
#ifndef FTACT_TEST_COMMON_H
#define FTACT_TEST_COMMON_H

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "ftact.h"

/* Test-only exports of a library built with the cargo feature `test-hooks` (not in ftact.h). */
int32_t ftact_test_park_plan(ftact_engine *engine, const char *stage);
int32_t ftact_test_wait_parked(ftact_engine *engine, uint32_t timeout_ms);
int32_t ftact_test_release(ftact_engine *engine);
int32_t ftact_test_panic_plan(ftact_engine *engine, const char *stage);
/* The token ids of the last successful ftact_set_instruction (none after ids were set): *n is
   their number; out NULL with cap 0 asks for the number only. Allocates. */
int32_t ftact_test_instruction_ids(const ftact_engine *engine, int64_t *out, size_t cap, size_t *n);

static int failures = 0;

#define CHECK(cond, ...)                                                       \
    do {                                                                       \
        if (!(cond)) {                                                         \
            fprintf(stderr, "FAIL %s:%d: (%s) ", __FILE__, __LINE__, #cond);   \
            fprintf(stderr, __VA_ARGS__);                                      \
            fputc('\n', stderr);                                               \
            failures++;                                                        \
        }                                                                      \
    } while (0)

#define REQUIRE_OK(expr)                                                                  \
    do {                                                                                  \
        int32_t st_ = (expr);                                                             \
        if (st_ != FTACT_OK) {                                                            \
            fprintf(stderr, "FATAL %s:%d: %s -> %d (%s): %s\n", __FILE__, __LINE__, #expr, \
                    st_, ftact_status_string(st_), ftact_last_error(NULL));               \
            exit(2);                                                                      \
        }                                                                                 \
    } while (0)

/* Reads a whole file; exits when it cannot. */
static inline void *read_all(const char *dir, const char *name, size_t *size) {
    char path[4096];
    snprintf(path, sizeof path, "%s/%s", dir, name);
    FILE *f = fopen(path, "rb");
    if (!f) {
        if (size) *size = 0;
        return NULL;
    }
    fseek(f, 0, SEEK_END);
    long n = ftell(f);
    fseek(f, 0, SEEK_SET);
    void *p = malloc(n > 0 ? (size_t)n : 1);
    if (n > 0 && fread(p, 1, (size_t)n, f) != (size_t)n) {
        fprintf(stderr, "FATAL: short read of %s\n", path);
        exit(2);
    }
    fclose(f);
    if (size) *size = (size_t)n;
    return p;
}

/* A fixture as exported by the Rust harness (tests/common/mod.rs: export_fixture). */
typedef struct fixture {
    size_t n_images, h, w;
    uint8_t *frames; /* RGB8, n_images x h x w x 3 */
    int64_t *ids;
    size_t n_ids;
    float *state, *noise, *mask;
    size_t n_state, n_noise, n_mask;
    double *ref_waypoints, *ref_actions;
    size_t n_waypoints, n_actions;
    uint64_t seed;
    int noise_is_seed; /* the fixture's noise is what `seed` draws */
} fixture;

static inline fixture load_fixture(const char *dir) {
    fixture fx;
    memset(&fx, 0, sizeof fx);
    size_t n;
    char *meta = (char *)read_all(dir, "meta.txt", &n);
    if (!meta) {
        fprintf(stderr, "FATAL: no meta.txt in %s\n", dir);
        exit(2);
    }
    unsigned long long seed = 0;
    int k = sscanf(meta, "%zu %zu %zu %llu %d", &fx.n_images, &fx.h, &fx.w, &seed, &fx.noise_is_seed);
    if (k != 5) {
        fprintf(stderr, "FATAL: bad meta.txt\n");
        exit(2);
    }
    free(meta);
    fx.seed = seed;
    fx.frames = (uint8_t *)read_all(dir, "frames.u8", &n);
    fx.ids = (int64_t *)read_all(dir, "ids.i64", &n);
    fx.n_ids = n / 8;
    fx.state = (float *)read_all(dir, "state.f32", &n);
    fx.n_state = n / 4;
    fx.noise = (float *)read_all(dir, "noise.f32", &n);
    fx.n_noise = n / 4;
    fx.mask = (float *)read_all(dir, "mask.f32", &n);
    fx.n_mask = fx.mask ? n / 4 : 0;
    fx.ref_waypoints = (double *)read_all(dir, "waypoints.f64", &n);
    fx.n_waypoints = n / 8;
    fx.ref_actions = (double *)read_all(dir, "actions.f64", &n);
    fx.n_actions = n / 8;
    return fx;
}

static inline void free_fixture(fixture *fx) {
    free(fx->frames);
    free(fx->ids);
    free(fx->state);
    free(fx->noise);
    free(fx->mask);
    free(fx->ref_waypoints);
    free(fx->ref_actions);
}

/* The observation of fixture `fx` on `images` (its state, mask, explicit noise and seed). */
static inline ftact_observation fixture_obs(const fixture *fx, const ftact_image *images) {
    ftact_observation o;
    memset(&o, 0, sizeof o);
    o.struct_size = sizeof o;
    o.images = images;
    o.n_images = fx->n_images;
    o.state = fx->state;
    o.n_state = fx->n_state;
    o.action_mask = fx->mask;
    o.n_action_mask = fx->n_mask;
    o.noise = fx->noise;
    o.n_noise = fx->n_noise;
    o.seed = fx->seed;
    return o;
}

/* Synthetic inputs for an open engine: its info and output sizes, RGB8 frames of a fixed
 * pattern (every image the same), a state of action_dim values 0.1 * i and the observation over
 * them (no mask, noise from `seed`). */
typedef struct synthetic {
    ftact_model_info info;
    size_t k6, ha; /* spatial_tokens * 6, horizon * action_dim */
    uint8_t *pixels;
    ftact_image images[8];
    float state[64];
    ftact_observation obs; /* points into this struct: it must stay where it is */
} synthetic;

/* Fills `s` for engine `e`; exits when the model is larger than the buffers (8 images,
 * action_dim 64, outputs of `max_out` floats). */
static inline void synthetic_inputs(ftact_engine *e, synthetic *s, size_t max_out, uint64_t seed) {
    memset(s, 0, sizeof *s);
    s->info.struct_size = sizeof s->info;
    REQUIRE_OK(ftact_info(e, &s->info));
    s->k6 = (size_t)s->info.spatial_tokens * 6;
    s->ha = (size_t)s->info.horizon * s->info.action_dim;
    if (s->k6 > max_out || s->ha > max_out || s->info.n_images > 8 || s->info.action_dim > 64) {
        fprintf(stderr, "FATAL: model larger than the test's buffers\n");
        exit(2);
    }
    size_t n = (size_t)s->info.image_width * s->info.image_height * 3;
    s->pixels = (uint8_t *)malloc(n);
    for (size_t i = 0; i < n; i++) s->pixels[i] = (uint8_t)(i * 37 % 251);
    for (size_t i = 0; i < s->info.n_images; i++) {
        ftact_image im = {s->pixels, s->info.image_width, s->info.image_height, 0, FTACT_PIXEL_RGB8};
        s->images[i] = im;
    }
    for (size_t i = 0; i < s->info.action_dim; i++) s->state[i] = 0.1f * (float)i;
    s->obs.struct_size = sizeof s->obs;
    s->obs.images = s->images;
    s->obs.n_images = s->info.n_images;
    s->obs.state = s->state;
    s->obs.n_state = s->info.action_dim;
    s->obs.seed = seed;
}

/* FTACT_TEST_BACKEND=wgpu runs a test program's engines on the GPU backend (the Rust harness
   sets it where an adapter exists). */
static inline uint32_t test_backend(void) {
    const char *b = getenv("FTACT_TEST_BACKEND");
    return b && strcmp(b, "wgpu") == 0 ? FTACT_BACKEND_WGPU : FTACT_BACKEND_CPU;
}

static inline double rel_l2(const float *got, const double *ref, size_t n) {
    double num = 0, den = 0;
    for (size_t i = 0; i < n; i++) {
        double d = (double)got[i] - ref[i];
        num += d * d;
        den += ref[i] * ref[i];
    }
    return den == 0 ? sqrt(num) : sqrt(num / den);
}

#endif
