/* The struct_size rule (DESIGN §4) from the caller's side. Built twice by tests/struct_size.rs:
 * against the real ftact.h (a version 1 caller) and with -DFTACT_FUTURE_HEADER against a copy of
 * it whose structs with a struct_size end in an extra `uint64_t future_field[4]` (a caller of a
 * future minor version, which sets struct_size = its sizeof and the extra fields to sentinels).
 *
 *   test_struct_size MODEL_DIR V1_OPTIONS V1_INFO V1_OBS V1_OUT
 *
 * (the V1_* arguments: version 1's sizeof of each struct, from the Rust structs). Both builds
 * print the same `result` lines (outputs as float bits) for the tests to compare, and check:
 * - the library accepts the caller's size, reads only its own prefix (the sentinels in the
 *   caller's input structs change nothing) and writes nothing past it (the sentinels in output
 *   structs survive);
 * - a struct_size of 0 or version 1's size - 4 is FTACT_E_INVALID_ARGUMENT, the message naming
 *   the struct, the size given and version 1's, and nothing is written;
 * - structs of exactly version 1's size that end at a page followed by an inaccessible page work
 *   as usual (nothing past struct_size is read or written), and too short ones there are refused. */
#include <stddef.h>
#include <stdint.h>
#include <sys/mman.h>
#include <unistd.h>

#include "common.h"

#ifdef FTACT_FUTURE_HEADER
#define BUILD "future"
#define FUTURE_SENTINEL 0x5eed5eed5eed5eedull
/* the extra fields: set to sentinels on inputs and outputs */
#define SET_FUTURE(s)                                                                          \
    do {                                                                                       \
        for (int i_ = 0; i_ < 4; i_++) (s).future_field[i_] = FUTURE_SENTINEL + (uint64_t)i_; \
    } while (0)
#define FUTURE_INTACT(s) future_intact((s).future_field)
static int future_intact(const uint64_t *f) {
    for (int i = 0; i < 4; i++)
        if (f[i] != FUTURE_SENTINEL + (uint64_t)i) return 0;
    return 1;
}
#else
#define BUILD "v1"
#define SET_FUTURE(s) ((void)0)
#define FUTURE_INTACT(s) 1
#endif

static size_t V1_OPTIONS, V1_INFO, V1_OBS, V1_OUT;

#define WP_CAP 64
#define AC_CAP 256
#define OUT_SENTINEL 7.0f
#define SEQ_SENTINEL 0xdeadbeefull

typedef struct outs {
    float wp[WP_CAP], ac[AC_CAP];
    ftact_step_output out;
} outs;

static void prep(outs *r, size_t k6, size_t ha) {
    for (size_t i = 0; i < WP_CAP; i++) r->wp[i] = OUT_SENTINEL;
    for (size_t i = 0; i < AC_CAP; i++) r->ac[i] = OUT_SENTINEL;
    memset(&r->out, 0, sizeof r->out);
    r->out.struct_size = (uint32_t)sizeof r->out;
    r->out.waypoints = r->wp;
    r->out.waypoints_capacity = k6;
    r->out.actions = r->ac;
    r->out.actions_capacity = ha;
    r->out.plan_seq = SEQ_SENTINEL;
    r->out.plan_ms = r->out.act_ms = r->out.plan_age_ms = OUT_SENTINEL;
    SET_FUTURE(r->out);
}

static int untouched(const outs *r) {
    for (size_t i = 0; i < WP_CAP; i++)
        if (r->wp[i] != OUT_SENTINEL) return 0;
    for (size_t i = 0; i < AC_CAP; i++)
        if (r->ac[i] != OUT_SENTINEL) return 0;
    return r->out.plan_seq == SEQ_SENTINEL && r->out.plan_ms == OUT_SENTINEL && r->out.act_ms == OUT_SENTINEL &&
           r->out.plan_age_ms == OUT_SENTINEL && FUTURE_INTACT(r->out);
}

/* The outputs as bits, for the tests to compare the two builds. */
static void print_result(const char *what, const outs *r, size_t k6, size_t ha) {
    printf("result %s plan_seq=%llu wp=", what, (unsigned long long)r->out.plan_seq);
    for (size_t i = 0; i < k6; i++) {
        uint32_t b;
        memcpy(&b, &r->wp[i], 4);
        printf("%08x", b);
    }
    printf(" ac=");
    for (size_t i = 0; i < ha; i++) {
        uint32_t b;
        memcpy(&b, &r->ac[i], 4);
        printf("%08x", b);
    }
    printf("\n");
}

/* `status` is FTACT_E_INVALID_ARGUMENT and the message names `name`.struct_size, the size given
 * and version 1's. */
static void expect_small(int32_t status, const char *name, size_t given, size_t v1, int written, const char *what) {
    char needle[160];
    snprintf(needle, sizeof needle, "%s.struct_size is %zu, smaller than version 1's %zu", name, given, v1);
    const char *msg = ftact_last_error(NULL);
    CHECK(status == FTACT_E_INVALID_ARGUMENT, "%s: status %d (%s): %s", what, status, ftact_status_string(status), msg);
    CHECK(strstr(msg, needle) != NULL, "%s: message %s lacks \"%s\"", what, msg, needle);
    CHECK(!written, "%s: an output was written", what);
    if (status == FTACT_E_INVALID_ARGUMENT && strstr(msg, needle) && !written) printf("ok   %s refused: %s\n", what, msg);
}

/* `size` bytes ending at a page whose next page is inaccessible (unmapped with munmap_end). */
static void *at_page_end(size_t size, void **map) {
    size_t page = (size_t)sysconf(_SC_PAGESIZE);
    char *m = (char *)mmap(NULL, 2 * page, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
    if (m == MAP_FAILED || mprotect(m + page, page, PROT_NONE) != 0) {
        perror("mmap");
        exit(2);
    }
    *map = m;
    return m + page - size;
}

static void unmap(void *map) { munmap(map, 2 * (size_t)sysconf(_SC_PAGESIZE)); }

int main(int argc, char **argv) {
    if (argc != 6) {
        fprintf(stderr, "usage: %s MODEL_DIR V1_OPTIONS V1_INFO V1_OBS V1_OUT\n", argv[0]);
        return 2;
    }
    const char *model = argv[1];
    V1_OPTIONS = strtoul(argv[2], NULL, 10);
    V1_INFO = strtoul(argv[3], NULL, 10);
    V1_OBS = strtoul(argv[4], NULL, 10);
    V1_OUT = strtoul(argv[5], NULL, 10);
    printf("build %s: sizeof options %zu info %zu obs %zu out %zu (version 1: %zu %zu %zu %zu)\n", BUILD,
           sizeof(ftact_options), sizeof(ftact_model_info), sizeof(ftact_observation), sizeof(ftact_step_output),
           V1_OPTIONS, V1_INFO, V1_OBS, V1_OUT);
#ifdef FTACT_FUTURE_HEADER
    CHECK(sizeof(ftact_options) > V1_OPTIONS && sizeof(ftact_model_info) > V1_INFO && sizeof(ftact_observation) > V1_OBS &&
              sizeof(ftact_step_output) > V1_OUT,
          "the future header's structs are not larger");
#else
    CHECK(sizeof(ftact_options) == V1_OPTIONS && sizeof(ftact_model_info) == V1_INFO && sizeof(ftact_observation) == V1_OBS &&
              sizeof(ftact_step_output) == V1_OUT,
          "the header's structs are not version 1's");
#endif

    /* options: the caller's sizeof, its extra fields nonzero (the library must not read them) */
    ftact_options o;
    memset(&o, 0, sizeof o);
    SET_FUTURE(o);
    ftact_options_init(&o);
    CHECK(o.struct_size == V1_OPTIONS, "ftact_options_init set struct_size %u", o.struct_size);
    CHECK(FUTURE_INTACT(o), "ftact_options_init wrote past version 1's struct");
    o.struct_size = (uint32_t)sizeof o;
    o.plan_threads = 1;
    /* too small: refused, *out untouched */
    {
        const size_t small[] = {0, V1_OPTIONS - 4};
        for (size_t k = 0; k < 2; k++) {
            ftact_options s = o;
            s.struct_size = (uint32_t)small[k];
            ftact_engine *bad = (ftact_engine *)(uintptr_t)0x1234;
            char what[64];
            snprintf(what, sizeof what, "options struct_size %zu", small[k]);
            expect_small(ftact_open(model, &s, &bad), "ftact_options", small[k], V1_OPTIONS, bad != (ftact_engine *)(uintptr_t)0x1234,
                         what);
        }
    }
    ftact_engine *e = NULL;
    REQUIRE_OK(ftact_open(model, &o, &e));
    CHECK(FUTURE_INTACT(o), "ftact_open changed the options");

    /* info */
    ftact_model_info mi;
    memset(&mi, 0, sizeof mi);
    mi.struct_size = (uint32_t)sizeof mi;
    SET_FUTURE(mi);
    REQUIRE_OK(ftact_info(e, &mi));
    CHECK(mi.struct_size == sizeof mi, "ftact_info changed struct_size to %u", mi.struct_size);
    CHECK(FUTURE_INTACT(mi), "ftact_info wrote past version 1's struct");
    printf("result info %u %u %u %u %u %u %u %u\n", mi.image_height, mi.image_width, mi.n_images, mi.spatial_tokens,
           mi.latent_steps, mi.horizon, mi.action_dim, mi.max_instruction_tokens);
    const size_t k6 = (size_t)mi.spatial_tokens * 6, ha = (size_t)mi.horizon * mi.action_dim;
    if (k6 > WP_CAP || ha > AC_CAP || mi.action_dim == 0) {
        fprintf(stderr, "FATAL: the model's outputs (%zu waypoints, %zu actions) do not fit this test\n", k6, ha);
        return 2;
    }
    {
        const size_t small[] = {0, V1_INFO - 4};
        for (size_t k = 0; k < 2; k++) {
            ftact_model_info s;
            memset(&s, 0x5a, sizeof s);
            s.struct_size = (uint32_t)small[k];
            char what[64];
            snprintf(what, sizeof what, "info struct_size %zu", small[k]);
            expect_small(ftact_info(e, &s), "ftact_model_info", small[k], V1_INFO, s.image_height != 0x5a5a5a5au, what);
        }
    }

    const int64_t ids[] = {20, 21, 22, 23, 24};
    REQUIRE_OK(ftact_set_instruction_ids(e, ids, 5));

    /* observation: frames, state and the caller's sizeof, extra fields nonzero */
    const size_t n_img = mi.n_images, fsz = (size_t)mi.image_height * mi.image_width * 3;
    uint8_t *pix = (uint8_t *)malloc(n_img * fsz + 1);
    for (size_t i = 0; i < n_img * fsz; i++) pix[i] = (uint8_t)((i * 37 + 11) % 251);
    ftact_image imgs[8];
    for (size_t i = 0; i < n_img && i < 8; i++) {
        imgs[i].data = pix + i * fsz;
        imgs[i].width = mi.image_width;
        imgs[i].height = mi.image_height;
        imgs[i].stride_bytes = 0;
        imgs[i].format = FTACT_PIXEL_RGB8;
    }
    float state[64];
    for (size_t i = 0; i < mi.action_dim; i++) state[i] = 0.1f * (float)i - 0.3f;
    ftact_observation obs;
    memset(&obs, 0, sizeof obs);
    obs.struct_size = (uint32_t)sizeof obs;
    obs.images = imgs;
    obs.n_images = n_img;
    obs.state = state;
    obs.n_state = mi.action_dim;
    obs.seed = 42;
    SET_FUTURE(obs);

    outs r;
    prep(&r, k6, ha);
    REQUIRE_OK(ftact_step(e, &obs, &r.out));
    CHECK(r.out.struct_size == sizeof r.out, "ftact_step changed struct_size to %u", r.out.struct_size);
    CHECK(FUTURE_INTACT(r.out), "ftact_step wrote past version 1's struct");
    print_result("step", &r, k6, ha);
    outs step = r;

    prep(&r, k6, ha);
    obs.seed = 7;
    REQUIRE_OK(ftact_act(e, &obs, &r.out));
    CHECK(FUTURE_INTACT(r.out), "ftact_act wrote past version 1's struct");
    CHECK(FUTURE_INTACT(obs), "an observation field changed");
    print_result("act", &r, k6, ha);
    outs act = r;

    /* too small observations and outputs: refused, nothing written */
    {
        const size_t small_obs[] = {0, V1_OBS - 4}, small_out[] = {0, V1_OUT - 4};
        for (size_t k = 0; k < 2; k++) {
            ftact_observation s = obs;
            s.struct_size = (uint32_t)small_obs[k];
            char what[64];
            prep(&r, k6, ha);
            snprintf(what, sizeof what, "obs struct_size %zu (step)", small_obs[k]);
            expect_small(ftact_step(e, &s, &r.out), "ftact_observation", small_obs[k], V1_OBS, !untouched(&r), what);
            prep(&r, k6, ha);
            snprintf(what, sizeof what, "obs struct_size %zu (act)", small_obs[k]);
            expect_small(ftact_act(e, &s, &r.out), "ftact_observation", small_obs[k], V1_OBS, !untouched(&r), what);
            snprintf(what, sizeof what, "obs struct_size %zu (plan)", small_obs[k]);
            expect_small(ftact_plan(e, &s), "ftact_observation", small_obs[k], V1_OBS, 0, what);
            prep(&r, k6, ha);
            r.out.struct_size = (uint32_t)small_out[k];
            snprintf(what, sizeof what, "out struct_size %zu (step)", small_out[k]);
            expect_small(ftact_step(e, &obs, &r.out), "ftact_step_output", small_out[k], V1_OUT, !untouched(&r), what);
            prep(&r, k6, ha);
            r.out.struct_size = (uint32_t)small_out[k];
            snprintf(what, sizeof what, "out struct_size %zu (act)", small_out[k]);
            expect_small(ftact_act(e, &obs, &r.out), "ftact_step_output", small_out[k], V1_OUT, !untouched(&r), what);
        }
        /* the refused calls left the published plan as it was: act gives the same chunk */
        prep(&r, k6, ha);
        REQUIRE_OK(ftact_act(e, &obs, &r.out));
        CHECK(r.out.plan_seq == act.out.plan_seq && memcmp(r.wp, act.wp, k6 * 4) == 0 && memcmp(r.ac, act.ac, ha * 4) == 0,
              "act after the refused calls differs");
    }

    /* version 1's exact sizes at the end of a page: nothing past struct_size is read or written */
    {
        void *m_obs, *m_out, *m_info;
        ftact_observation *po = (ftact_observation *)at_page_end(V1_OBS, &m_obs);
        ftact_step_output *pr = (ftact_step_output *)at_page_end(V1_OUT, &m_out);
        ftact_model_info *pi = (ftact_model_info *)at_page_end(V1_INFO, &m_info);
        /* re-plan on the first observation (seed 42) so that step and act repeat the results above */
        memcpy(po, &obs, V1_OBS);
        po->struct_size = (uint32_t)V1_OBS;
        for (int c = 0; c < 2; c++) {
            const outs *want = c == 0 ? &step : &act;
            po->seed = c == 0 ? 42 : 7;
            prep(&r, k6, ha);
            memcpy(pr, &r.out, V1_OUT);
            pr->struct_size = (uint32_t)V1_OUT;
            REQUIRE_OK(c == 0 ? ftact_step(e, po, pr) : ftact_act(e, po, pr));
            memcpy(&r.out, pr, V1_OUT);
            CHECK(memcmp(r.wp, want->wp, k6 * 4) == 0 && memcmp(r.ac, want->ac, ha * 4) == 0, "%s at the page end differs",
                  c == 0 ? "step" : "act");
            /* the step re-planned once (plan_seq + 1), act used that plan */
            CHECK(r.out.plan_seq == step.out.plan_seq + 1, "%s at the page end: plan_seq %llu", c == 0 ? "step" : "act",
                  (unsigned long long)r.out.plan_seq);
        }
        REQUIRE_OK(ftact_plan(e, po));
        memset(pi, 0, V1_INFO);
        pi->struct_size = (uint32_t)V1_INFO;
        REQUIRE_OK(ftact_info(e, pi));
        CHECK(memcmp(&pi->image_height, &mi.image_height, V1_INFO - 4) == 0, "info at the page end differs");
        printf("ok   version 1 sizes at the end of a page (obs %zu, out %zu, info %zu bytes)\n", V1_OBS, V1_OUT, V1_INFO);
        unmap(m_obs);
        unmap(m_out);
        unmap(m_info);

        /* too short structs at the end of a page: refused (only struct_size read) */
        void *m1, *m2, *m3;
        ftact_observation *so = (ftact_observation *)at_page_end(V1_OBS - 8, &m1);
        memcpy(so, &obs, V1_OBS - 8);
        so->struct_size = (uint32_t)(V1_OBS - 8);
        prep(&r, k6, ha);
        expect_small(ftact_step(e, so, &r.out), "ftact_observation", V1_OBS - 8, V1_OBS, !untouched(&r), "short obs at the page end");
        ftact_step_output *sr = (ftact_step_output *)at_page_end(V1_OUT - 8, &m2);
        prep(&r, k6, ha);
        r.out.struct_size = (uint32_t)(V1_OUT - 8);
        memcpy(sr, &r.out, V1_OUT - 8);
        obs.seed = 7;
        int32_t st = ftact_act(e, &obs, sr);
        expect_small(st, "ftact_step_output", V1_OUT - 8, V1_OUT, memcmp(sr, &r.out, V1_OUT - 8) != 0 || !untouched(&r),
                     "short out at the page end");
        ftact_model_info *si = (ftact_model_info *)at_page_end(V1_INFO - 8, &m3);
        memset(si, 0x5a, V1_INFO - 8);
        si->struct_size = (uint32_t)(V1_INFO - 8);
        expect_small(ftact_info(e, si), "ftact_model_info", V1_INFO - 8, V1_INFO, si->image_height != 0x5a5a5a5au,
                     "short info at the page end");
        unmap(m1);
        unmap(m2);
        unmap(m3);
    }

    ftact_close(e);
    free(pix);
    printf("test_struct_size (%s header): %d failed checks\n", BUILD, failures);
    return failures != 0;
}
