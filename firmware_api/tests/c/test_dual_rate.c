/* Dual rate through the C ABI (pthreads): a planner thread alternates two frames while the
 * control thread acts. Every act equals, bit for bit, the act of one of the two plans (each
 * computed first with ftact_step); plan_seq never decreases; and acts keep completing, on the
 * plan published before, while a plan is parked half-way by the test hook (library built with
 * the `test-hooks` feature), at each of the four stages.
 *
 *   test_dual_rate MODEL_DIR EXPORT_DIR */
#include <pthread.h>
#include <stdatomic.h>
#include <time.h>
#include <unistd.h>

#include "common.h"

static fixture fx;
static size_t K6, HA;
static ftact_engine *eng;
static ftact_image frames_a[8], frames_b[8];
static uint8_t *pixels_b;
static atomic_int stop_flag, plans_done;
static int planner_errors;

static ftact_observation obs_for(const ftact_image *im) { return fixture_obs(&fx, im); }

typedef struct res {
    float wp[1024], ac[1024];
    uint64_t seq;
} res;

static int32_t call(int step, const ftact_observation *o, res *r) {
    ftact_step_output out;
    memset(&out, 0, sizeof out);
    out.struct_size = sizeof out;
    out.waypoints = r->wp;
    out.waypoints_capacity = K6;
    out.actions = r->ac;
    out.actions_capacity = HA;
    int32_t st = step ? ftact_step(eng, o, &out) : ftact_act(eng, o, &out);
    r->seq = out.plan_seq;
    return st;
}

static int eq(const res *a, const res *b) {
    return memcmp(a->wp, b->wp, K6 * 4) == 0 && memcmp(a->ac, b->ac, HA * 4) == 0;
}

static void *planner(void *arg) {
    int n = *(int *)arg;
    for (int i = 0; i < n; i++) {
        ftact_observation o = obs_for(i % 2 == 0 ? frames_a : frames_b);
        int32_t st = ftact_plan(eng, &o);
        if (st != FTACT_OK) {
            fprintf(stderr, "planner: %d %s\n", st, ftact_last_error(NULL));
            planner_errors++;
        }
        atomic_fetch_add(&plans_done, 1);
        /* the planner is the slow side: give the actor time to see each plan */
        struct timespec ts = {0, (long)(i % 3 + 1) * 4000000L};
        nanosleep(&ts, NULL);
    }
    atomic_store(&stop_flag, 1);
    return NULL;
}

int main(int argc, char **argv) {
    if (argc != 3) {
        fprintf(stderr, "usage: %s MODEL_DIR EXPORT_DIR\n", argv[0]);
        return 2;
    }
    fx = load_fixture(argv[2]);
    ftact_options op;
    ftact_options_init(&op);
    /* on the GPU backend the planner and actor have their own device contexts, so the acts
       below must still complete beside a parked plan */
    op.backend = test_backend();
    op.plan_threads = 2;
    op.act_threads = 1;
    REQUIRE_OK(ftact_open(argv[1], &op, &eng));
    ftact_model_info info;
    info.struct_size = sizeof info;
    REQUIRE_OK(ftact_info(eng, &info));
    K6 = (size_t)info.spatial_tokens * 6;
    HA = (size_t)info.horizon * info.action_dim;
    size_t fsz = fx.h * fx.w * 3;
    pixels_b = (uint8_t *)malloc(fx.n_images * fsz);
    for (size_t i = 0; i < fx.n_images * fsz; i++) pixels_b[i] = (uint8_t)(255 - fx.frames[i]);
    for (size_t i = 0; i < fx.n_images; i++) {
        ftact_image a = {fx.frames + i * fsz, (uint32_t)fx.w, (uint32_t)fx.h, 0, FTACT_PIXEL_RGB8};
        ftact_image b = {pixels_b + i * fsz, (uint32_t)fx.w, (uint32_t)fx.h, 0, FTACT_PIXEL_RGB8};
        frames_a[i] = a;
        frames_b[i] = b;
    }
    REQUIRE_OK(ftact_set_instruction_ids(eng, fx.ids, fx.n_ids));

    /* the act of each plan, one after the other */
    static res ra, rb;
    ftact_observation oa = obs_for(frames_a), ob = obs_for(frames_b);
    REQUIRE_OK(call(1, &oa, &ra));
    REQUIRE_OK(call(1, &ob, &rb));
    CHECK(!eq(&ra, &rb), "the two frames give the same plan");

    /* planner beside actor */
    int n_plans = 8;
    pthread_t t;
    pthread_create(&t, NULL, planner, &n_plans);
    uint64_t last = 0;
    int acts = 0, seen_a = 0, seen_b = 0, others = 0;
    while (!atomic_load(&stop_flag) || acts < 4) {
        static res r;
        int32_t st = call(0, &oa, &r);
        CHECK(st == FTACT_OK, "act beside plan: %d %s", st, ftact_last_error(NULL));
        if (st != FTACT_OK) break;
        CHECK(r.seq >= last, "plan_seq went back from %llu to %llu", (unsigned long long)last,
              (unsigned long long)r.seq);
        last = r.seq;
        if (eq(&r, &ra))
            seen_a++;
        else if (eq(&r, &rb))
            seen_b++;
        else
            others++;
        acts++;
    }
    pthread_join(t, NULL);
    printf("dual rate: %d acts beside %d plans: %d on plan A, %d on plan B, %d on neither; last plan_seq %llu\n",
           acts, n_plans, seen_a, seen_b, others, (unsigned long long)last);
    CHECK(others == 0, "%d acts matched neither plan", others);
    CHECK(seen_a > 0 && seen_b > 0, "acts saw plan A %d times and plan B %d times", seen_a, seen_b);
    CHECK(planner_errors == 0, "planner errors");
    {
        static res r;
        REQUIRE_OK(call(0, &oa, &r));
        CHECK(r.seq == 2 + (uint64_t)n_plans, "plan_seq %llu after all plans, want %d", (unsigned long long)r.seq,
              2 + n_plans);
        CHECK(eq(&r, &rb), "the last plan (frame B) gave another result");
    }

    /* a plan parked half-way at each stage: acts keep completing on the plan published before,
     * a second plan or a step on the engine is BUSY, and the parked plan then completes */
    const char *stages[4] = {"vision", "prefill", "latents", "spatial"};
    for (int s = 0; s < 4; s++) {
        static res before;
        REQUIRE_OK(call(0, &oa, &before)); /* the newest plan: frame B */
        CHECK(eq(&before, &rb), "the published plan is not B's");
        REQUIRE_OK(ftact_test_park_plan(eng, stages[s]));
        atomic_store(&stop_flag, 0);
        int one = 1; /* planner() plans frame A first: a leak of the parked plan would show */
        pthread_create(&t, NULL, planner, &one);
        int32_t st = ftact_test_wait_parked(eng, 20000);
        CHECK(st == FTACT_OK, "no plan parked at %s: %s", stages[s], ftact_last_error(NULL));
        int parked_acts = 0;
        for (int i = 0; i < 20; i++) {
            static res r;
            st = call(0, &oa, &r);
            CHECK(st == FTACT_OK, "act while a plan is parked at %s: %d %s", stages[s], st, ftact_last_error(NULL));
            CHECK(eq(&r, &before) && r.seq == before.seq, "act while parked at %s saw another plan", stages[s]);
            parked_acts += st == FTACT_OK;
        }
        ftact_observation o2 = obs_for(frames_b);
        st = ftact_plan(eng, &o2);
        CHECK(st == FTACT_E_BUSY, "second plan while parked: %d", st);
        static res r2;
        st = call(1, &o2, &r2);
        CHECK(st == FTACT_E_BUSY, "step while parked: %d", st);
        REQUIRE_OK(ftact_test_release(eng));
        pthread_join(t, NULL);
        static res after;
        REQUIRE_OK(call(0, &oa, &after));
        CHECK(after.seq == before.seq + 1, "after the parked plan: plan_seq %llu, before %llu",
              (unsigned long long)after.seq, (unsigned long long)before.seq);
        CHECK(eq(&after, &ra), "the parked plan (frame A) gave another result");
        printf("parked at %-8s: %d acts completed on plan_seq %llu; then plan_seq %llu\n", stages[s], parked_acts,
               (unsigned long long)before.seq, (unsigned long long)after.seq);
        /* publish plan B again so the next round parks a plan that changes the result */
        REQUIRE_OK(ftact_plan(eng, &o2));
    }
    ftact_close(eng);
    free(pixels_b);
    free_fixture(&fx);
    printf("test_dual_rate: %d failed checks\n", failures);
    return failures ? 1 : 0;
}
