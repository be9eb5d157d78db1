/* A fixed-rate robot controller on libftact: the control loop acts at ACT_HZ on the newest plan
 * while a planner thread re-plans at PLAN_HZ from the newest camera frame (DESIGN section 4's
 * dual rate). Prints each tick's act latency, the plan it used and its age, and counts missed
 * deadlines (an act that ends after the tick's deadline).
 *
 *   cc controller.c $(pkg-config --cflags --libs ftact) -lpthread -o controller
 *   ftact synth --preset tiny --out /tmp/tiny && ./controller /tmp/tiny 50
 *
 * usage: controller MODEL_DIR [TICKS=50] [ACT_HZ=10] [PLAN_HZ=2] [PLAN_THREADS=0] */
#define _POSIX_C_SOURCE 200809L
#include <errno.h>
#include <pthread.h>
#include <stdatomic.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "ftact.h"

static ftact_engine *engine;
static ftact_model_info info;
static atomic_int running = 1;
static double plan_hz = 2.0;

/* A synthetic camera: 160x120 BGR8 frames (the engine resizes them) with a moving pattern. */
enum { CAM_W = 160, CAM_H = 120 };
static void camera_frame(uint8_t *px, unsigned t) {
    for (unsigned y = 0; y < CAM_H; y++)
        for (unsigned x = 0; x < CAM_W; x++) {
            uint8_t *p = px + (y * CAM_W + x) * 3;
            p[0] = (uint8_t)(x + 4 * t);
            p[1] = (uint8_t)(y * 2);
            p[2] = (uint8_t)((x ^ y) + t);
        }
}

static double now_ms(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec * 1e3 + ts.tv_nsec / 1e6;
}

static void add_ns(struct timespec *t, long ns) {
    t->tv_nsec += ns;
    while (t->tv_nsec >= 1000000000L) {
        t->tv_nsec -= 1000000000L;
        t->tv_sec++;
    }
}

static void sleep_until(const struct timespec *t) {
    while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, t, NULL) == EINTR) {
    }
}

static void *planner(void *arg) {
    (void)arg;
    uint8_t *px = malloc((size_t)CAM_W * CAM_H * 3 * info.n_images);
    ftact_image imgs[16];
    unsigned t = 0;
    struct timespec next;
    clock_gettime(CLOCK_MONOTONIC, &next);
    while (atomic_load(&running)) {
        for (uint32_t i = 0; i < info.n_images && i < 16; i++) {
            camera_frame(px + (size_t)i * CAM_W * CAM_H * 3, t + i);
            ftact_image im = {px + (size_t)i * CAM_W * CAM_H * 3, CAM_W, CAM_H, 0, FTACT_PIXEL_BGR8};
            imgs[i] = im;
        }
        ftact_observation obs;
        memset(&obs, 0, sizeof obs);
        obs.struct_size = sizeof obs;
        obs.images = imgs;
        obs.n_images = info.n_images;
        double t0 = now_ms();
        int32_t st = ftact_plan(engine, &obs);
        if (st != FTACT_OK)
            fprintf(stderr, "plan: %s: %s\n", ftact_status_string(st), ftact_last_error(engine));
        else
            printf("  plan %u done in %.1f ms\n", t, now_ms() - t0);
        t++;
        add_ns(&next, (long)(1e9 / plan_hz));
        sleep_until(&next);
    }
    free(px);
    return NULL;
}

/* `s` as a number within [lo, hi] (all of it: no trailing characters). */
static int parse_number(const char *s, double lo, double hi, double *out) {
    char *end = NULL;
    double v = strtod(s, &end);
    if (end == s || *end != 0 || !(v >= lo && v <= hi)) return 0;
    *out = v;
    return 1;
}

int main(int argc, char **argv) {
    if (argc < 2) {
        fprintf(stderr, "usage: %s MODEL_DIR [TICKS=50] [ACT_HZ=10] [PLAN_HZ=2] [PLAN_THREADS=0]\n", argv[0]);
        return 2;
    }
    /* arguments parsed with range checks: a bad number is a usage error, not a division by zero */
    double ticks_d = 50, act_hz = 10.0, threads_d = 0;
    plan_hz = 2.0;
    if ((argc > 2 && !parse_number(argv[2], 1, 1e9, &ticks_d)) || (argc > 3 && !parse_number(argv[3], 0.01, 10000, &act_hz)) ||
        (argc > 4 && !parse_number(argv[4], 0.01, 10000, &plan_hz)) || (argc > 5 && !parse_number(argv[5], 0, 256, &threads_d))) {
        fprintf(stderr, "usage: %s MODEL_DIR [TICKS=50 (1..1e9)] [ACT_HZ=10 (0.01..10000)] [PLAN_HZ=2 (0.01..10000)] "
                        "[PLAN_THREADS=0 (0..256)]\n", argv[0]);
        return 2;
    }
    int ticks = (int)ticks_d;
    ftact_options opt;
    ftact_options_init(&opt);
    opt.plan_threads = (uint32_t)threads_d;
    opt.max_frame_width = CAM_W;
    opt.max_frame_height = CAM_H;
    int32_t st = ftact_open(argv[1], &opt, &engine);
    if (st != FTACT_OK) {
        fprintf(stderr, "open %s: %s: %s\n", argv[1], ftact_status_string(st), ftact_last_error(NULL));
        return 1;
    }
    info.struct_size = sizeof info;
    if (ftact_info(engine, &info) != FTACT_OK) {
        fprintf(stderr, "info: %s\n", ftact_last_error(engine));
        ftact_close(engine);
        return 1;
    }
    printf("model %ux%u, %u image(s), %u spatial tokens, horizon %u x action_dim %u; act %.1f Hz, plan %.1f Hz\n",
           info.image_width, info.image_height, info.n_images, info.spatial_tokens, info.horizon, info.action_dim,
           act_hz, plan_hz);
    /* the task instruction as text (tokenized by the model directory's tokenizer.json); a model
     * without tokenizer.json takes token ids instead */
    const char *text = "pick up the red block";
    st = ftact_set_instruction(engine, text, strlen(text));
    if (st == FTACT_OK) {
        printf("instruction: \"%s\"\n", text);
    } else if (st == FTACT_E_UNSUPPORTED) {
        const int64_t instruction[3] = {20, 21, 22};
        st = ftact_set_instruction_ids(engine, instruction, 3);
        printf("instruction: token ids 20 21 22 (the model has no tokenizer.json)\n");
    }
    if (st != FTACT_OK) {
        fprintf(stderr, "instruction: %s\n", ftact_last_error(engine));
        ftact_close(engine);
        return 1;
    }
    size_t n_wp = (size_t)info.spatial_tokens * 6, n_ac = (size_t)info.horizon * info.action_dim;
    float *waypoints = calloc(n_wp, sizeof(float)), *actions = calloc(n_ac ? n_ac : 1, sizeof(float));
    float *state = calloc(info.action_dim ? info.action_dim : 1, sizeof(float));
    pthread_t plan_thread;
    pthread_create(&plan_thread, NULL, planner, NULL);

    long period_ns = (long)(1e9 / act_hz);
    struct timespec next;
    clock_gettime(CLOCK_MONOTONIC, &next);
    int missed = 0, acted = 0, not_ready = 0, errors = 0;
    double worst = 0, sum = 0;
    for (int tick = 0; tick < ticks; tick++) {
        add_ns(&next, period_ns);
        double deadline = next.tv_sec * 1e3 + next.tv_nsec / 1e6;
        ftact_observation obs;
        memset(&obs, 0, sizeof obs);
        obs.struct_size = sizeof obs;
        obs.state = state;
        obs.n_state = info.action_dim;
        obs.seed = (uint64_t)tick; /* vary the seed: the same seed draws the same noise */
        ftact_step_output out;
        memset(&out, 0, sizeof out);
        out.struct_size = sizeof out;
        out.waypoints = waypoints;
        out.waypoints_capacity = n_wp;
        out.actions = n_ac ? actions : NULL;
        out.actions_capacity = n_ac;
        double t0 = now_ms();
        st = ftact_act(engine, &obs, &out);
        double t1 = now_ms(), lat = t1 - t0;
        int late = t1 > deadline;
        if (st == FTACT_OK) {
            acted++;
            sum += lat;
            if (lat > worst) worst = lat;
            /* a real controller sends actions[0 .. action_dim) to the robot; here the state follows */
            for (uint32_t i = 0; i < info.action_dim; i++) state[i] = actions[i];
            printf("tick %3d: act %6.2f ms, plan_seq %llu (age %6.1f ms)%s\n", tick, lat,
                   (unsigned long long)out.plan_seq, out.plan_age_ms, late ? "  MISSED DEADLINE" : "");
        } else if (st == FTACT_E_NOT_READY) {
            not_ready++;
            printf("tick %3d: no plan yet (%s)\n", tick, ftact_last_error(engine));
        } else {
            errors++;
            printf("tick %3d: act failed: %s: %s\n", tick, ftact_status_string(st), ftact_last_error(engine));
        }
        missed += late;
        if (!late) sleep_until(&next);
        else clock_gettime(CLOCK_MONOTONIC, &next); /* resynchronise after an overrun */
    }
    atomic_store(&running, 0);
    pthread_join(plan_thread, NULL);
    printf("%d ticks: %d acts (mean %.2f ms, worst %.2f ms), %d before the first plan, %d errors, %d missed "
           "deadlines\n",
           ticks, acted, acted ? sum / acted : 0.0, worst, not_ready, errors, missed);
    ftact_close(engine);
    free(waypoints);
    free(actions);
    free(state);
    return errors ? 1 : 0;
}
