/* The C ABI against the float64 reference, and every kind of misuse (DESIGN section 4).
 *
 *   test_abi MODEL_DIR EXPORT_DIR                       reference, determinism, pixel formats
 *   test_abi MODEL_DIR EXPORT_DIR CORRUPT_DIR MISSING   ... and the misuse cases
 *   test_abi --text MODEL_DIR TEXT_DIR                  instructions as text (MODEL_DIR has a
 *                                                       tokenizer.json; TEXT_DIR: texts.txt, one
 *                                                       text a line, and ids.txt, their ids)
 *
 * EXPORT_DIR holds the fixture's raw inputs and reference outputs (written by the Rust harness).
 * Prints "N passed, N failed"-style totals; exits non-zero on any failure. */
#include <pthread.h>

#include "common.h"

#define TOL 1e-4
#define SENTINEL 7.0f
#define SEQ_SENTINEL 0xdeadbeefull

static fixture fx;
static ftact_model_info info;
static size_t K6, HA;
static ftact_image imgs[8];

static ftact_observation make_obs(const ftact_image *images) { return fixture_obs(&fx, images); }

typedef struct result {
    float wp[1024], ac[1024];
    ftact_step_output out;
} result;

static void prep(result *r) {
    for (size_t i = 0; i < 1024; i++) r->wp[i] = r->ac[i] = SENTINEL;
    memset(&r->out, 0, sizeof r->out);
    r->out.struct_size = sizeof r->out;
    r->out.waypoints = r->wp;
    r->out.waypoints_capacity = K6;
    r->out.actions = HA ? r->ac : NULL;
    r->out.actions_capacity = HA;
    r->out.plan_seq = SEQ_SENTINEL;
    r->out.plan_ms = r->out.act_ms = r->out.plan_age_ms = SENTINEL;
}

static int untouched(const result *r) {
    for (size_t i = 0; i < 1024; i++)
        if (r->wp[i] != SENTINEL || r->ac[i] != SENTINEL) return 0;
    return r->out.plan_seq == SEQ_SENTINEL && r->out.plan_ms == SENTINEL && r->out.act_ms == SENTINEL &&
           r->out.plan_age_ms == SENTINEL;
}

static int same(const result *a, const result *b) {
    return memcmp(a->wp, b->wp, K6 * 4) == 0 && memcmp(a->ac, b->ac, HA * 4) == 0;
}

static void rgb_images(ftact_image *im) {
    for (size_t i = 0; i < fx.n_images; i++) {
        im[i].data = fx.frames + i * fx.h * fx.w * 3;
        im[i].width = (uint32_t)fx.w;
        im[i].height = (uint32_t)fx.h;
        im[i].stride_bytes = 0;
        im[i].format = FTACT_PIXEL_RGB8;
    }
}

/* The fixture's frames in another layout, rows `pad` bytes longer than needed. */
static uint8_t *convert(uint32_t format, size_t pad, ftact_image *im) {
    size_t ch = (format == FTACT_PIXEL_RGB8 || format == FTACT_PIXEL_BGR8) ? 3 : 4;
    size_t stride = fx.w * ch + pad;
    uint8_t *buf = (uint8_t *)malloc(fx.n_images * fx.h * stride);
    memset(buf, 0xa5, fx.n_images * fx.h * stride);
    for (size_t i = 0; i < fx.n_images; i++) {
        const uint8_t *src = fx.frames + i * fx.h * fx.w * 3;
        uint8_t *dst = buf + i * fx.h * stride;
        for (size_t y = 0; y < fx.h; y++)
            for (size_t x = 0; x < fx.w; x++) {
                const uint8_t *s = src + (y * fx.w + x) * 3;
                uint8_t *d = dst + y * stride + x * ch;
                int bgr = format == FTACT_PIXEL_BGR8 || format == FTACT_PIXEL_BGRA8;
                d[0] = bgr ? s[2] : s[0];
                d[1] = s[1];
                d[2] = bgr ? s[0] : s[2];
                if (ch == 4) d[3] = (uint8_t)(x * 7 + y); /* alpha is ignored */
            }
        im[i].data = dst;
        im[i].width = (uint32_t)fx.w;
        im[i].height = (uint32_t)fx.h;
        im[i].stride_bytes = pad ? (uint32_t)stride : 0;
        im[i].format = format;
    }
    return buf;
}

static void expect_status(int32_t st, int32_t want, const char *needle, const char *what) {
    const char *msg = ftact_last_error(NULL);
    CHECK(st == want, "%s: status %d (%s), want %d (%s); last error: %s", what, st, ftact_status_string(st), want,
          ftact_status_string(want), msg);
    CHECK(msg != NULL && msg[0] != 0, "%s: empty ftact_last_error", what);
    CHECK(msg != NULL && strstr(msg, needle) != NULL, "%s: last error `%s` does not mention `%s`", what, msg, needle);
}

/* A misuse of ftact_step (and of ftact_act where act reads the faulty argument): the status, the
 * message, and outputs untouched. */
enum { STEP = 1, ACT = 2, PLAN = 4 };
static void misuse(ftact_engine *e, int calls, const ftact_observation *obs, size_t wcap, size_t acap, int32_t want,
                   const char *needle, const char *what) {
    for (int c = STEP; c <= PLAN; c <<= 1) {
        if (!(calls & c)) continue;
        result r;
        prep(&r);
        r.out.waypoints_capacity = wcap;
        r.out.actions_capacity = acap;
        int32_t st = c == STEP ? ftact_step(e, obs, &r.out) : c == ACT ? ftact_act(e, obs, &r.out) : ftact_plan(e, obs);
        char label[256];
        snprintf(label, sizeof label, "%s: %s", c == STEP ? "step" : c == ACT ? "act" : "plan", what);
        expect_status(st, want, needle, label);
        CHECK(untouched(&r), "%s: outputs written on failure", label);
    }
}

static void *fresh_thread_error(void *arg) {
    const char *m = ftact_last_error(NULL);
    *(int *)arg = (m != NULL && m[0] == 0);
    return NULL;
}

static ftact_engine *open_engine(const char *dir, uint32_t threads) {
    ftact_options o;
    ftact_options_init(&o);
    o.plan_threads = threads;
    o.act_threads = threads;
    o.backend = test_backend();
    ftact_engine *e = NULL;
    REQUIRE_OK(ftact_open(dir, &o, &e));
    return e;
}

static void reference_checks(ftact_engine *e, result *good) {
    ftact_observation obs = make_obs(imgs);
    prep(good);
    REQUIRE_OK(ftact_step(e, &obs, &good->out));
    double ew = rel_l2(good->wp, fx.ref_waypoints, K6), ea = HA ? rel_l2(good->ac, fx.ref_actions, HA) : 0;
    printf("  waypoints rel L2 %.2e, actions rel L2 %.2e, plan %.2f ms, act %.2f ms, plan_seq %llu\n", ew, ea,
           good->out.plan_ms, good->out.act_ms, (unsigned long long)good->out.plan_seq);
    CHECK(fx.n_waypoints == K6 && fx.n_actions == HA, "reference sizes %zu %zu vs %zu %zu", fx.n_waypoints,
          fx.n_actions, K6, HA);
    CHECK(ew <= TOL, "waypoints rel L2 %.3e > %.0e", ew, TOL);
    CHECK(ea <= TOL, "actions rel L2 %.3e > %.0e", ea, TOL);
    CHECK(good->out.plan_seq >= 1, "plan_seq %llu", (unsigned long long)good->out.plan_seq);
    CHECK(good->out.plan_ms > 0 && good->out.act_ms > 0 && good->out.plan_age_ms >= 0, "times %f %f %f",
          good->out.plan_ms, good->out.act_ms, good->out.plan_age_ms);
    for (size_t i = K6; i < 1024; i++) CHECK(good->wp[i] == SENTINEL, "waypoints written past spatial_tokens*6");

    /* same inputs, same bits; act on that plan gives the same too */
    result r;
    prep(&r);
    REQUIRE_OK(ftact_step(e, &obs, &r.out));
    CHECK(same(&r, good), "same inputs gave different bits");
    CHECK(r.out.plan_seq == good->out.plan_seq + 1, "plan_seq %llu after %llu", (unsigned long long)r.out.plan_seq,
          (unsigned long long)good->out.plan_seq);
    prep(&r);
    REQUIRE_OK(ftact_act(e, &obs, &r.out));
    CHECK(same(&r, good), "act on the published plan differs from the step");

    /* seeded noise: the same seed draws the same noise; another seed changes the actions only */
    ftact_observation so = obs;
    so.noise = NULL;
    so.n_noise = 0;
    so.seed = 1234;
    result s1, s2, s3;
    prep(&s1);
    prep(&s2);
    prep(&s3);
    REQUIRE_OK(ftact_step(e, &so, &s1.out));
    REQUIRE_OK(ftact_step(e, &so, &s2.out));
    CHECK(same(&s1, &s2), "the same seed gave different bits");
    so.seed = 1235;
    REQUIRE_OK(ftact_step(e, &so, &s3.out));
    CHECK(memcmp(s1.wp, s3.wp, K6 * 4) == 0, "waypoints depend on the seed");
    CHECK(HA == 0 || memcmp(s1.ac, s3.ac, HA * 4) != 0, "actions do not depend on the seed");
    if (fx.noise_is_seed) {
        so.seed = fx.seed;
        prep(&s3);
        REQUIRE_OK(ftact_step(e, &so, &s3.out));
        CHECK(same(&s3, good), "noise drawn from the fixture's seed differs from its explicit noise");
    }
    /* ctrl_freq 0 is the model's default */
    ftact_observation fo = obs;
    fo.ctrl_freq = 0.0f;
    prep(&r);
    REQUIRE_OK(ftact_act(e, &fo, &r.out));
    CHECK(same(&r, good), "ctrl_freq 0 is not the default");

    /* every pixel format and padded strides give the RGB8 result */
    const uint32_t formats[4] = {FTACT_PIXEL_RGB8, FTACT_PIXEL_BGR8, FTACT_PIXEL_RGBA8, FTACT_PIXEL_BGRA8};
    const char *names[4] = {"RGB8", "BGR8", "RGBA8", "BGRA8"};
    for (int f = 0; f < 4; f++)
        for (size_t pad = 0; pad <= 13; pad += 13) {
            ftact_image conv[8];
            uint8_t *buf = convert(formats[f], pad, conv);
            ftact_observation co = make_obs(conv);
            prep(&r);
            REQUIRE_OK(ftact_step(e, &co, &r.out));
            CHECK(same(&r, good), "%s with %zu bytes of row padding differs from packed RGB8", names[f], pad);
            free(buf);
        }
}

static void misuse_checks(ftact_engine *e, const char *model_dir, const char *corrupt, const char *missing,
                          const result *good) {
    ftact_observation obs = make_obs(imgs);
    ftact_observation o;
    float bad[1024];

    /* NULL pointers */
    misuse(NULL, STEP | ACT | PLAN, &obs, K6, HA, FTACT_E_INVALID_ARGUMENT, "engine is NULL", "NULL engine");
    misuse(e, STEP | ACT | PLAN, NULL, K6, HA, FTACT_E_INVALID_ARGUMENT, "obs is NULL", "NULL obs");
    expect_status(ftact_step(e, &obs, NULL), FTACT_E_INVALID_ARGUMENT, "out is NULL", "step NULL out");
    expect_status(ftact_act(e, &obs, NULL), FTACT_E_INVALID_ARGUMENT, "out is NULL", "act NULL out");
    o = obs;
    o.images = NULL;
    misuse(e, STEP | PLAN, &o, K6, HA, FTACT_E_INVALID_ARGUMENT, "obs->images is NULL", "NULL images");
    o = obs;
    o.state = NULL;
    misuse(e, STEP | ACT, &o, K6, HA, FTACT_E_INVALID_ARGUMENT, "obs->state is NULL", "NULL state");
    o = obs;
    o.action_mask = NULL;
    o.n_action_mask = fx.n_state;
    misuse(e, STEP | ACT, &o, K6, HA, FTACT_E_INVALID_ARGUMENT, "obs->action_mask is NULL", "NULL mask");
    o = obs;
    o.noise = NULL;
    o.n_noise = HA;
    misuse(e, STEP | ACT, &o, K6, HA, FTACT_E_INVALID_ARGUMENT, "obs->noise is NULL", "NULL noise");
    {
        ftact_image im[8];
        memcpy(im, imgs, sizeof im);
        im[fx.n_images - 1].data = NULL;
        o = make_obs(im);
        misuse(e, STEP | PLAN, &o, K6, HA, FTACT_E_INVALID_ARGUMENT, "data is NULL", "NULL frame data");
    }
    {
        result r;
        prep(&r);
        r.out.waypoints = NULL;
        expect_status(ftact_step(e, &obs, &r.out), FTACT_E_INVALID_ARGUMENT, "out->waypoints is NULL", "NULL waypoints");
        CHECK(untouched(&r), "NULL waypoints: outputs written");
        if (HA) {
            prep(&r);
            r.out.actions = NULL;
            expect_status(ftact_act(e, &obs, &r.out), FTACT_E_INVALID_ARGUMENT, "out->actions is NULL", "NULL actions");
            CHECK(untouched(&r), "NULL actions: outputs written");
            prep(&r);
            r.out.actions = r.wp + 1; /* overlapping outputs */
            expect_status(ftact_act(e, &obs, &r.out), FTACT_E_INVALID_ARGUMENT, "overlap", "overlapping outputs");
        }
    }

    /* struct sizes */
    o = obs;
    o.struct_size = 8;
    misuse(e, STEP | ACT | PLAN, &o, K6, HA, FTACT_E_INVALID_ARGUMENT, "ftact_observation.struct_size", "small obs");
    {
        result r;
        prep(&r);
        r.out.struct_size = 4;
        expect_status(ftact_step(e, &obs, &r.out), FTACT_E_INVALID_ARGUMENT, "ftact_step_output.struct_size", "small out");
        CHECK(untouched(&r), "small out: outputs written");
        ftact_model_info mi;
        memset(&mi, 0x5a, sizeof mi);
        mi.struct_size = 12;
        expect_status(ftact_info(e, &mi), FTACT_E_INVALID_ARGUMENT, "ftact_model_info.struct_size", "small info");
        CHECK(mi.image_height == 0x5a5a5a5au, "info written on failure");
        expect_status(ftact_info(NULL, &mi), FTACT_E_INVALID_ARGUMENT, "engine is NULL", "info NULL engine");
        expect_status(ftact_info(e, NULL), FTACT_E_INVALID_ARGUMENT, "out is NULL", "info NULL out");
    }

    /* lengths */
    o = obs;
    o.n_images = fx.n_images + 1;
    misuse(e, STEP | PLAN, &o, K6, HA, FTACT_E_INVALID_ARGUMENT, "n_images", "too many images");
    o.n_images = 0;
    misuse(e, STEP | PLAN, &o, K6, HA, FTACT_E_INVALID_ARGUMENT, "n_images", "no images");
    if (HA) {
        o = obs;
        o.n_state = fx.n_state - 1;
        misuse(e, STEP | ACT, &o, K6, HA, FTACT_E_INVALID_ARGUMENT, "state has", "short state");
        float mask[64];
        for (int i = 0; i < 64; i++) mask[i] = 1;
        o = obs;
        o.action_mask = mask;
        o.n_action_mask = fx.n_state + 1;
        misuse(e, STEP | ACT, &o, K6, HA, FTACT_E_INVALID_ARGUMENT, "action_mask has", "long mask");
        o = obs;
        o.n_noise = HA - 1;
        misuse(e, STEP | ACT, &o, K6, HA, FTACT_E_INVALID_ARGUMENT, "noise has", "short noise");

        /* non-finite inputs */
        memcpy(bad, fx.state, fx.n_state * 4);
        bad[fx.n_state - 1] = NAN;
        o = obs;
        o.state = bad;
        misuse(e, STEP | ACT, &o, K6, HA, FTACT_E_INVALID_ARGUMENT, "is NaN", "NaN state");
        for (size_t i = 0; i < fx.n_state; i++) mask[i] = i == 0 ? INFINITY : 1;
        o = obs;
        o.action_mask = mask;
        o.n_action_mask = fx.n_state;
        misuse(e, STEP | ACT, &o, K6, HA, FTACT_E_INVALID_ARGUMENT, "action_mask[0] is inf", "Inf mask");
        memcpy(bad, fx.noise, HA * 4);
        bad[2] = -INFINITY;
        o = obs;
        o.noise = bad;
        misuse(e, STEP | ACT, &o, K6, HA, FTACT_E_INVALID_ARGUMENT, "noise[2] is -inf", "-Inf noise");
        o = obs;
        o.ctrl_freq = NAN;
        misuse(e, STEP | ACT, &o, K6, HA, FTACT_E_INVALID_ARGUMENT, "ctrl_freq", "NaN ctrl_freq");
    }

    /* frames */
    {
        ftact_image im[8];
        memcpy(im, imgs, sizeof im);
        im[0].stride_bytes = (uint32_t)(fx.w * 3 - 1);
        o = make_obs(im);
        misuse(e, STEP | PLAN, &o, K6, HA, FTACT_E_INVALID_ARGUMENT, "stride", "stride smaller than a row");
        memcpy(im, imgs, sizeof im);
        im[0].format = 7;
        misuse(e, STEP | PLAN, &o, K6, HA, FTACT_E_INVALID_ARGUMENT, "unknown pixel format 7", "unknown format");
        /* larger than the default max frame size 1920x1080 */
        size_t bw = 1921, bh = 64;
        uint8_t *big = (uint8_t *)calloc(bw * bh * 3, 1);
        memcpy(im, imgs, sizeof im);
        im[0].data = big;
        im[0].width = (uint32_t)bw;
        im[0].height = (uint32_t)bh;
        misuse(e, STEP | PLAN, &o, K6, HA, FTACT_E_INVALID_ARGUMENT, "larger than the maximum frame size",
               "frame over max");
        free(big);
        memcpy(im, imgs, sizeof im);
        im[0].width = 4;
        im[0].height = 4;
        misuse(e, STEP | PLAN, &o, K6, HA, FTACT_E_INVALID_ARGUMENT, "too small", "tiny frame");
    }

    /* capacities */
    misuse(e, STEP | ACT, &obs, K6 - 1, HA, FTACT_E_BUFFER_TOO_SMALL, "waypoints", "small waypoints");
    misuse(e, STEP | ACT, &obs, 0, HA, FTACT_E_BUFFER_TOO_SMALL, "waypoints", "no waypoints");
    if (HA) misuse(e, STEP | ACT, &obs, K6, HA - 1, FTACT_E_BUFFER_TOO_SMALL, "actions", "small actions");

    /* instruction ids */
    {
        int64_t many[4096];
        for (int i = 0; i < 4096; i++) many[i] = fx.ids[0];
        expect_status(ftact_set_instruction_ids(e, many, info.max_instruction_tokens + 1), FTACT_E_INVALID_ARGUMENT,
                      "too many instruction ids", "too many ids");
        expect_status(ftact_set_instruction_ids(e, NULL, 2), FTACT_E_INVALID_ARGUMENT, "ids is NULL", "NULL ids");
        expect_status(ftact_set_instruction_ids(NULL, fx.ids, fx.n_ids), FTACT_E_INVALID_ARGUMENT, "engine is NULL",
                      "ids NULL engine");
        int64_t neg = -5;
        expect_status(ftact_set_instruction_ids(e, &neg, 1), FTACT_E_INVALID_ARGUMENT, "instruction_ids[0]",
                      "bad id");
        /* the fixtures have no tokenizer.json: text is unsupported, and names what is missing */
        const char *text = "pick up the red block";
        expect_status(ftact_set_instruction(e, text, strlen(text)), FTACT_E_UNSUPPORTED, "has no tokenizer.json",
                      "text without tokenizer.json");
        expect_status(ftact_set_instruction(NULL, text, strlen(text)), FTACT_E_INVALID_ARGUMENT, "engine is NULL",
                      "text NULL engine");
        expect_status(ftact_set_instruction(e, NULL, 4), FTACT_E_INVALID_ARGUMENT, "utf8 is NULL", "NULL text");
    }

    /* the published plan survived all that: act gives the first good result, bit for bit */
    {
        result r;
        prep(&r);
        REQUIRE_OK(ftact_act(e, &obs, &r.out));
        CHECK(same(&r, good), "act after misuse differs");
    }

    /* a new instruction: act is NOT_READY until a plan for it completes */
    {
        REQUIRE_OK(ftact_set_instruction_ids(e, fx.ids, fx.n_ids > 1 ? fx.n_ids - 1 : 1));
        misuse(e, ACT, &obs, K6, HA, FTACT_E_NOT_READY, "not ready", "act after a new instruction");
        REQUIRE_OK(ftact_set_instruction_ids(e, fx.ids, fx.n_ids));
        misuse(e, ACT, &obs, K6, HA, FTACT_E_NOT_READY, "current instruction", "act before the plan");
        REQUIRE_OK(ftact_plan(e, &obs));
        result r;
        prep(&r);
        REQUIRE_OK(ftact_act(e, &obs, &r.out));
        CHECK(same(&r, good), "plan + act differs from step");
    }

    /* a fresh engine: plan before an instruction, act before a plan */
    {
        ftact_engine *f = open_engine(model_dir, 1);
        misuse(f, ACT, &obs, K6, HA, FTACT_E_NOT_READY, "no plan has completed", "act before any plan");
        misuse(f, PLAN | STEP, &obs, K6, HA, FTACT_E_NOT_READY, "no instruction", "plan before any instruction");
        REQUIRE_OK(ftact_set_instruction_ids(f, fx.ids, fx.n_ids));
        misuse(f, ACT, &obs, K6, HA, FTACT_E_NOT_READY, "no plan has completed", "act before the first plan");
        /* double open: two engines on the same model are independent and agree */
        result r;
        prep(&r);
        REQUIRE_OK(ftact_step(f, &obs, &r.out));
        CHECK(same(&r, good), "a second engine on the same model differs");
        CHECK(r.out.plan_seq == 1, "second engine plan_seq %llu", (unsigned long long)r.out.plan_seq);
        ftact_close(f);
    }

    /* a caught panic: FTACT_E_INTERNAL, then the engine still works */
    {
        REQUIRE_OK(ftact_test_panic_plan(e, "latents"));
        result r;
        prep(&r);
        expect_status(ftact_step(e, &obs, &r.out), FTACT_E_INTERNAL, "panic", "panic in step");
        CHECK(untouched(&r), "panic: outputs written");
        prep(&r);
        REQUIRE_OK(ftact_act(e, &obs, &r.out));
        CHECK(same(&r, good), "the published plan changed with a panicking step");
        REQUIRE_OK(ftact_test_panic_plan(e, "vision"));
        expect_status(ftact_plan(e, &obs), FTACT_E_INTERNAL, "panic requested at stage vision", "panic in plan");
        prep(&r);
        REQUIRE_OK(ftact_step(e, &obs, &r.out));
        CHECK(same(&r, good), "step after a panic differs");
    }

    /* open */
    {
        ftact_engine *sentinel = (ftact_engine *)(uintptr_t)0x1234;
        ftact_engine *out = sentinel;
        ftact_options op;
        ftact_options_init(&op);
        /* the GPU backend opens where there is an adapter, else it names the backend's problem */
        op.backend = FTACT_BACKEND_WGPU;
        int32_t gs = ftact_open(model_dir, &op, &out);
        if (gs == FTACT_OK) {
            ftact_close(out);
            out = sentinel;
        } else {
            expect_status(gs, FTACT_E_BACKEND, "FTACT_BACKEND_WGPU", "WGPU backend without an adapter");
        }
        op.backend = 9;
        expect_status(ftact_open(model_dir, &op, &out), FTACT_E_INVALID_ARGUMENT, "backend", "unknown backend");
        ftact_options_init(&op);
        op.flags = 1u << 7;
        expect_status(ftact_open(model_dir, &op, &out), FTACT_E_INVALID_ARGUMENT, "flags", "unknown flag");
        ftact_options_init(&op);
        op.struct_size = 8;
        expect_status(ftact_open(model_dir, &op, &out), FTACT_E_INVALID_ARGUMENT, "ftact_options.struct_size",
                      "small options");
        expect_status(ftact_open(missing, NULL, &out), FTACT_E_IO, missing, "missing dir");
        expect_status(ftact_open(corrupt, NULL, &out), FTACT_E_MODEL_FORMAT, "safetensors", "corrupt model");
        expect_status(ftact_open(NULL, NULL, &out), FTACT_E_INVALID_ARGUMENT, "model_dir is NULL", "NULL dir");
        expect_status(ftact_open("\xff\xfe/model", NULL, &out), FTACT_E_INVALID_ARGUMENT, "UTF-8", "bad UTF-8");
        CHECK(out == sentinel, "ftact_open wrote *out on failure");
        expect_status(ftact_open(model_dir, NULL, NULL), FTACT_E_INVALID_ARGUMENT, "out is NULL", "NULL out");
        /* thread-local: a thread that never failed sees "" */
        pthread_t t;
        int empty = 0;
        pthread_create(&t, NULL, fresh_thread_error, &empty);
        pthread_join(t, NULL);
        CHECK(empty, "another thread's ftact_last_error is not empty");
        /* mlock: either works or is a documented failure */
        ftact_options_init(&op);
        op.flags = FTACT_FLAG_MLOCK;
        int32_t st = ftact_open(model_dir, &op, &out);
        CHECK(st == FTACT_OK || st == FTACT_E_IO, "mlock open: %d %s", st, ftact_last_error(NULL));
        if (st == FTACT_OK) ftact_close(out);
        /* exact activations: accepted (only q8_0 models compute differently) */
        ftact_options_init(&op);
        op.flags = FTACT_FLAG_EXACT_ACTIVATIONS;
        REQUIRE_OK(ftact_open(model_dir, &op, &out));
        ftact_close(out);
        ftact_close(NULL);
    }

    /* afterwards the engine still gives the reference result */
    {
        result r;
        prep(&r);
        REQUIRE_OK(ftact_step(e, &obs, &r.out));
        CHECK(same(&r, good), "step after all the misuse differs");
    }
}

static void static_checks(void) {
    CHECK(ftact_abi_version() == FTACT_ABI_VERSION, "abi version %#x", ftact_abi_version());
    CHECK(FTACT_ABI_VERSION == 0x10000u, "FTACT_ABI_VERSION %#x", FTACT_ABI_VERSION);
    CHECK(strcmp(ftact_last_error(NULL), "") == 0, "last error before any failure: %s", ftact_last_error(NULL));
    const int32_t all[] = {FTACT_OK, FTACT_E_INVALID_ARGUMENT, FTACT_E_IO, FTACT_E_MODEL_FORMAT, FTACT_E_UNSUPPORTED,
                           FTACT_E_BUFFER_TOO_SMALL, FTACT_E_NOT_READY, FTACT_E_BACKEND, FTACT_E_NUMERIC, FTACT_E_BUSY,
                           FTACT_E_INTERNAL};
    for (size_t i = 0; i < sizeof all / sizeof all[0]; i++) {
        const char *s = ftact_status_string(all[i]);
        CHECK(s && *s && strcmp(s, "unknown status") != 0, "status %d has no string", all[i]);
    }
    CHECK(strcmp(ftact_status_string(12345), "unknown status") == 0, "unknown status string");
    CHECK(strcmp(ftact_status_string(-10), "unknown status") == 0, "unknown status string");
    ftact_options o;
    memset(&o, 0xff, sizeof o);
    ftact_options_init(&o);
    CHECK(o.struct_size == sizeof o && o.backend == FTACT_BACKEND_CPU && o.flags == 0 && o.plan_threads == 0 &&
              o.act_threads == 0 && o.max_frame_width == 0 && o.max_frame_height == 0 && o.reserved[8] == 0 &&
              o.max_memory_mib == 0,
          "ftact_options_init");
    ftact_options_init(NULL);
}

/* ---- instructions as text (test_abi --text) -------------------------------------------------- */

/* ftact_set_instruction on each text of TEXT_DIR/texts.txt: the ids in force are the tokenizer's
 * (TEXT_DIR/ids.txt, written by the Rust harness), act is NOT_READY until a plan for it has
 * completed, and plan + act (and step) give what the same ids through ftact_set_instruction_ids
 * give, bit for bit. */
static int text_checks(const char *model_dir, const char *text_dir) {
    size_t n_texts, n_ids_text;
    char *texts = (char *)read_all(text_dir, "texts.txt", &n_texts);
    char *ids_text = (char *)read_all(text_dir, "ids.txt", &n_ids_text);
    if (!texts || !ids_text) {
        fprintf(stderr, "FATAL: no texts.txt / ids.txt in %s\n", text_dir);
        return 2;
    }
    texts = (char *)realloc(texts, n_texts + 1);
    texts[n_texts] = 0;
    ids_text = (char *)realloc(ids_text, n_ids_text + 1);
    ids_text[n_ids_text] = 0;
    ftact_engine *e = open_engine(model_dir, 1);
    static synthetic in;
    synthetic_inputs(e, &in, 1024, 77);
    info = in.info;
    K6 = in.k6;
    HA = in.ha;
    ftact_observation obs = in.obs;
    int n = 0;
    char *save_t = NULL, *save_i = NULL;
    for (char *t = strtok_r(texts, "\n", &save_t), *l = strtok_r(ids_text, "\n", &save_i); t && l;
         t = strtok_r(NULL, "\n", &save_t), l = strtok_r(NULL, "\n", &save_i), n++) {
        int64_t want[64], got[64];
        size_t n_want = 0, n_got = 0;
        for (char *p = l, *end; n_want < 64; p = end) {
            long long v = strtoll(p, &end, 10);
            if (end == p) break;
            want[n_want++] = v;
        }
        REQUIRE_OK(ftact_set_instruction(e, t, strlen(t)));
        REQUIRE_OK(ftact_test_instruction_ids(e, got, 64, &n_got));
        CHECK(n_got == n_want && memcmp(got, want, n_got * 8) == 0, "text \"%s\": %zu ids in force, %zu from the tokenizer", t,
              n_got, n_want);
        result a, b, c;
        prep(&a);
        misuse(e, ACT, &obs, K6, HA, FTACT_E_NOT_READY, "not ready", "act after a text instruction");
        REQUIRE_OK(ftact_plan(e, &obs));
        REQUIRE_OK(ftact_act(e, &obs, &a.out));
        CHECK(a.out.plan_seq >= 1, "plan_seq %llu", (unsigned long long)a.out.plan_seq);
        /* the same ids as ids: the same plan and actions */
        REQUIRE_OK(ftact_set_instruction_ids(e, want, n_want));
        misuse(e, ACT, &obs, K6, HA, FTACT_E_NOT_READY, "not ready", "act after the same ids");
        prep(&b);
        REQUIRE_OK(ftact_step(e, &obs, &b.out));
        CHECK(same(&a, &b), "text \"%s\" and its ids give different results", t);
        /* and a step right after the text */
        REQUIRE_OK(ftact_set_instruction(e, t, strlen(t)));
        prep(&c);
        REQUIRE_OK(ftact_step(e, &obs, &c.out));
        CHECK(same(&a, &c), "text \"%s\": step differs from plan + act", t);
        CHECK(c.out.plan_seq == b.out.plan_seq + 1, "plan_seq %llu after %llu", (unsigned long long)c.out.plan_seq,
              (unsigned long long)b.out.plan_seq);
    }
    CHECK(n >= 2, "only %d texts", n);
    ftact_close(e);
    free(in.pixels);
    free(texts);
    free(ids_text);
    printf("test_abi --text: %d texts, %d failed checks\n", n, failures);
    return failures ? 1 : 0;
}

int main(int argc, char **argv) {
    if (argc == 4 && strcmp(argv[1], "--text") == 0) return text_checks(argv[2], argv[3]);
    if (argc != 3 && argc != 5) {
        fprintf(stderr, "usage: %s MODEL_DIR EXPORT_DIR [CORRUPT_DIR MISSING_DIR] | --text MODEL_DIR TEXT_DIR\n", argv[0]);
        return 2;
    }
    static_checks();
    fx = load_fixture(argv[2]);
    ftact_engine *e = open_engine(argv[1], 2);
    memset(&info, 0, sizeof info);
    info.struct_size = sizeof info;
    REQUIRE_OK(ftact_info(e, &info));
    CHECK(info.image_height == fx.h && info.image_width == fx.w && info.n_images == fx.n_images, "info %u %u %u",
          info.image_height, info.image_width, info.n_images);
    CHECK(info.action_dim == fx.n_state && info.spatial_tokens * 6 == fx.n_waypoints && info.latent_steps > 0 &&
              info.max_instruction_tokens >= fx.n_ids && info.horizon * info.action_dim == fx.n_actions,
          "info sizes");
    K6 = (size_t)info.spatial_tokens * 6;
    HA = (size_t)info.horizon * info.action_dim;
    if (K6 > 1024 || HA > 1024 || fx.n_images > 8) {
        fprintf(stderr, "FATAL: fixture larger than the test's buffers\n");
        return 2;
    }
    rgb_images(imgs);
    REQUIRE_OK(ftact_set_instruction_ids(e, fx.ids, fx.n_ids));
    result good;
    reference_checks(e, &good);
    if (argc == 5) misuse_checks(e, argv[1], argv[3], argv[4], &good);
    ftact_close(e);
    free_fixture(&fx);
    printf("test_abi (%s backend): %d failed checks\n", test_backend() == FTACT_BACKEND_WGPU ? "wgpu" : "cpu", failures);
    return failures ? 1 : 0;
}
