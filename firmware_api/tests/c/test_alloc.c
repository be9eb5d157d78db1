/* After the first step, ftact_plan, ftact_act and ftact_step allocate nothing: this program
 * defines malloc, calloc, realloc, free, posix_memalign, aligned_alloc, memalign and valloc
 * itself (forwarding to glibc's __libc_* entry points), so every call in the process — the
 * library, its worker threads, libc — goes through the counters below. The counted window has a
 * planner thread (frames that need resizing, BGRA8 with padded rows) beside the control thread
 * acting with explicit and with seeded noise, then full steps.
 *
 * With --text, the same for ftact_set_instruction: after one text instruction and one step,
 * setting each text of TEXT_DIR/texts.txt (one a line, 16 tokens each: the model's
 * max_instruction_tokens)
 * and stepping on it makes no heap call.
 *
 *   test_alloc MODEL_DIR
 *   test_alloc --text MODEL_DIR TEXT_DIR */
#include <errno.h>
#include <pthread.h>
#include <stdatomic.h>

#include "common.h"

extern void *__libc_malloc(size_t);
extern void *__libc_calloc(size_t, size_t);
extern void *__libc_realloc(void *, size_t);
extern void __libc_free(void *);
extern void *__libc_memalign(size_t, size_t);

static atomic_int counting;
static atomic_long n_malloc, n_calloc, n_realloc, n_free, n_memalign;

#define COUNT(c) \
    if (atomic_load_explicit(&counting, memory_order_relaxed)) atomic_fetch_add_explicit(&c, 1, memory_order_relaxed)

void *malloc(size_t n) {
    COUNT(n_malloc);
    return __libc_malloc(n);
}
void *calloc(size_t a, size_t b) {
    COUNT(n_calloc);
    return __libc_calloc(a, b);
}
void *realloc(void *p, size_t n) {
    COUNT(n_realloc);
    return __libc_realloc(p, n);
}
void free(void *p) {
    if (p) COUNT(n_free);
    __libc_free(p);
}
int posix_memalign(void **out, size_t align, size_t n) {
    COUNT(n_memalign);
    if (align < sizeof(void *) || (align & (align - 1))) return EINVAL;
    void *p = __libc_memalign(align, n);
    if (!p && n) return ENOMEM;
    *out = p;
    return 0;
}
void *aligned_alloc(size_t align, size_t n) {
    COUNT(n_memalign);
    return __libc_memalign(align, n);
}
void *memalign(size_t align, size_t n) {
    COUNT(n_memalign);
    return __libc_memalign(align, n);
}
void *valloc(size_t n) {
    COUNT(n_memalign);
    return __libc_memalign(4096, n);
}

static ftact_engine *eng;

/* A version-1 step output writing `k6` waypoints to `wp` and `ha` actions to `ac`. */
static ftact_step_output step_output(float *wp, size_t k6, float *ac, size_t ha) {
    ftact_step_output out;
    memset(&out, 0, sizeof out);
    out.struct_size = sizeof out;
    out.waypoints = wp;
    out.waypoints_capacity = k6;
    out.actions = ac;
    out.actions_capacity = ha;
    return out;
}
static ftact_observation obs, obs2;
static atomic_int go, ready, done, may_exit;
static int plan_errors;

static void *planner(void *arg) {
    (void)arg;
    REQUIRE_OK(ftact_plan(eng, &obs2)); /* this thread's first call: not counted */
    atomic_store(&ready, 1);
    while (!atomic_load(&go)) {
    }
    for (int i = 0; i < 4; i++)
        if (ftact_plan(eng, i % 2 ? &obs : &obs2) != FTACT_OK) plan_errors++;
    atomic_store(&done, 1);
    while (!atomic_load(&may_exit)) { /* thread exit frees its TLS: not part of a plan */
    }
    return NULL;
}

/* ftact_set_instruction (then a step on it) on each line of TEXT_DIR/texts.txt, after a warm-up. */
static int text_alloc(const char *model_dir, const char *text_dir) {
    size_t n_bytes = 0;
    char *texts = (char *)read_all(text_dir, "texts.txt", &n_bytes);
    if (!texts) {
        fprintf(stderr, "FATAL: no texts.txt in %s\n", text_dir);
        return 2;
    }
    texts = (char *)realloc(texts, n_bytes + 1);
    texts[n_bytes] = 0;
    const char *lines[64];
    size_t lens[64], n = 0;
    char *save = NULL;
    for (char *t = strtok_r(texts, "\n", &save); t && n < 64; t = strtok_r(NULL, "\n", &save)) {
        lines[n] = t;
        lens[n++] = strlen(t);
    }
    ftact_options op;
    ftact_options_init(&op);
    op.plan_threads = 2;
    REQUIRE_OK(ftact_open(model_dir, &op, &eng));
    static synthetic in;
    synthetic_inputs(eng, &in, 4096, 9);
    obs = in.obs;
    float *wp = (float *)malloc(in.k6 * 4), *ac = (float *)malloc(in.ha * 4);
    ftact_step_output out = step_output(wp, in.k6, ac, in.ha);
    REQUIRE_OK(ftact_set_instruction(eng, lines[0], lens[0])); /* warm-up */
    REQUIRE_OK(ftact_step(eng, &obs, &out));
    int errors = 0;
    atomic_store(&counting, 1);
    for (size_t r = 0; r < 2; r++)
        for (size_t i = 0; i < n; i++) {
            if (ftact_set_instruction(eng, lines[i], lens[i]) != FTACT_OK) errors++;
            if (ftact_step(eng, &obs, &out) != FTACT_OK) errors++;
        }
    atomic_store(&counting, 0);
    long total = n_malloc + n_calloc + n_realloc + n_free + n_memalign;
    printf("test_alloc --text: %zu texts set twice, each with a step: malloc %ld, calloc %ld, realloc %ld, free %ld, "
           "memalign %ld\n",
           n, (long)n_malloc, (long)n_calloc, (long)n_realloc, (long)n_free, (long)n_memalign);
    CHECK(n >= 2, "only %zu texts", n);
    CHECK(errors == 0, "%d errors: %s", errors, ftact_last_error(NULL));
    CHECK(total == 0, "%ld heap calls while setting text instructions", total);
    /* the counters do see the library: a refused text allocates its message */
    long before = n_malloc + n_realloc + n_memalign + n_calloc;
    atomic_store(&counting, 1);
    int32_t st = ftact_set_instruction(eng, "\xff", 1);
    atomic_store(&counting, 0);
    long after = n_malloc + n_realloc + n_memalign + n_calloc;
    CHECK(st == FTACT_E_INVALID_ARGUMENT && after > before, "control: status %d, %ld heap calls", st, after - before);
    ftact_close(eng);
    free(in.pixels);
    free(wp);
    free(ac);
    free(texts);
    printf("test_alloc: %d failed checks\n", failures);
    return failures ? 1 : 0;
}

int main(int argc, char **argv) {
    if (argc == 4 && strcmp(argv[1], "--text") == 0) return text_alloc(argv[2], argv[3]);
    if (argc != 2) {
        fprintf(stderr, "usage: %s MODEL_DIR | --text MODEL_DIR TEXT_DIR\n", argv[0]);
        return 2;
    }
    ftact_options op;
    ftact_options_init(&op);
    op.plan_threads = 2;
    op.act_threads = 2;
    REQUIRE_OK(ftact_open(argv[1], &op, &eng));
    ftact_model_info info;
    info.struct_size = sizeof info;
    REQUIRE_OK(ftact_info(eng, &info));
    size_t k6 = (size_t)info.spatial_tokens * 6, ha = (size_t)info.horizon * info.action_dim;
    /* 320x200 BGRA8 frames with padded rows: every plan resizes them */
    uint32_t w = 320, h = 200, stride = 320 * 4 + 16;
    uint8_t *img = (uint8_t *)malloc((size_t)stride * h), *img2 = (uint8_t *)malloc((size_t)stride * h);
    for (size_t i = 0; i < (size_t)stride * h; i++) {
        img[i] = (uint8_t)(i * 131 % 253);
        img2[i] = img[i] ^ 0x5a;
    }
    ftact_image fr[8], fr2[8];
    for (uint32_t i = 0; i < info.n_images; i++) {
        ftact_image a = {img, w, h, stride, FTACT_PIXEL_BGRA8}, b = {img2, w, h, stride, FTACT_PIXEL_BGRA8};
        fr[i] = a;
        fr2[i] = b;
    }
    float *state = (float *)malloc(info.action_dim * 4), *noise = (float *)malloc(ha * 4);
    float *wp = (float *)malloc(k6 * 4), *ac = (float *)malloc(ha * 4);
    for (size_t i = 0; i < info.action_dim; i++) state[i] = 0.1f * (float)i;
    for (size_t i = 0; i < ha; i++) noise[i] = sinf(0.37f * (float)i);
    memset(&obs, 0, sizeof obs);
    obs.struct_size = sizeof obs;
    obs.images = fr;
    obs.n_images = info.n_images;
    obs.state = state;
    obs.n_state = info.action_dim;
    obs.seed = 9;
    obs2 = obs;
    obs2.images = fr2;
    ftact_observation obs_noise = obs;
    obs_noise.noise = noise;
    obs_noise.n_noise = ha;
    ftact_step_output out = step_output(wp, k6, ac, ha);
    int64_t ids[3] = {20, 21, 22};
    REQUIRE_OK(ftact_set_instruction_ids(eng, ids, 3));
    REQUIRE_OK(ftact_step(eng, &obs, &out)); /* warm-up */
    pthread_t t;
    pthread_create(&t, NULL, planner, NULL);
    while (!atomic_load(&ready)) {
    }
    int act_errors = 0, acts = 0, steps = 0;
    atomic_store(&counting, 1);
    atomic_store(&go, 1);
    while (!atomic_load(&done) || acts < 6) {
        ftact_observation *o = acts % 2 ? &obs : &obs_noise;
        obs.seed = 100 + (uint64_t)acts;
        if (ftact_act(eng, o, &out) != FTACT_OK) act_errors++;
        acts++;
    }
    atomic_store(&counting, 0);
    atomic_store(&may_exit, 1);
    pthread_join(t, NULL);
    atomic_store(&counting, 1);
    for (int i = 0; i < 3; i++) {
        if (ftact_step(eng, i % 2 ? &obs : &obs2, &out) != FTACT_OK) act_errors++;
        steps++;
    }
    atomic_store(&counting, 0);
    long total = n_malloc + n_calloc + n_realloc + n_free + n_memalign;
    printf("test_alloc: %d acts beside 4 plans, then %d steps: malloc %ld, calloc %ld, realloc %ld, free %ld, "
           "memalign %ld\n",
           acts, steps, (long)n_malloc, (long)n_calloc, (long)n_realloc, (long)n_free, (long)n_memalign);
    CHECK(act_errors == 0 && plan_errors == 0, "%d act/step errors, %d plan errors: %s", act_errors, plan_errors,
          ftact_last_error(NULL));
    CHECK(total == 0, "%ld heap calls during steps", total);
    /* the counters do see the library: a failing call allocates its message */
    ftact_observation bad_obs = obs;
    bad_obs.n_state = 1;
    long before = n_malloc + n_realloc + n_memalign + n_calloc;
    atomic_store(&counting, 1);
    int32_t st = ftact_act(eng, &bad_obs, &out);
    atomic_store(&counting, 0);
    long after = n_malloc + n_realloc + n_memalign + n_calloc;
    CHECK(st == FTACT_E_INVALID_ARGUMENT && after > before, "control: status %d, %ld heap calls", st, after - before);
    ftact_close(eng);
    free(img);
    free(img2);
    free(state);
    free(noise);
    free(wp);
    free(ac);
    printf("test_alloc: %d failed checks\n", failures);
    return failures ? 1 : 0;
}
