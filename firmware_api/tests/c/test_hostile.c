/* A C host that survives hostile input (issue 11): every case must come back as a negative
 * status with ftact_last_error set and the out-parameter untouched, and the process must go on.
 *
 *   test_hostile dirs CASES_FILE      ftact_open on each hostile model directory of CASES_FILE
 *   test_hostile options MODEL_DIR    ftact_open of a good model with hostile option structs
 *   test_hostile calls MODEL_DIR      hostile calls on an open engine
 *   test_hostile text MODEL_DIR NO_TOKENIZER_DIR BOUND
 *                                     hostile ftact_set_instruction calls: MODEL_DIR has a
 *                                     tokenizer.json, BOUND is the most bytes it takes
 *
 * CASES_FILE (written by tests/hostile.rs) has one case a line, tab-separated:
 *   NAME <TAB> EXPECTED <TAB> NEEDLE <TAB> MODEL_DIR
 * EXPECTED is a status number or `neg` (any negative status); NEEDLE is a text the message must
 * contain (`-`: none).
 *
 * Each `dirs` case first runs in a forked child with a 4 GiB address-space limit and a time
 * limit, so that a case that still crashes or hangs is reported ("NAME: crashed with signal N",
 * "NAME: no answer after N s") instead of ending the test; then every case that passed runs
 * again, one after another, in this process, which must still be alive at the end. Prints one
 * line per case and "test_hostile MODE: N cases, N failed"; exits non-zero on any failure. */
#include <errno.h>
#include <poll.h>
#include <signal.h>
#include <stdint.h>
#include <sys/mman.h>
#include <sys/resource.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

#include "common.h"

#define SENTINEL_ENGINE ((ftact_engine *)(uintptr_t)0x5e5e5e5e)
#define CASE_TIMEOUT_S 10

typedef struct hostile_case {
    char name[256];
    int any_negative; /* EXPECTED was `neg` */
    int32_t expected;
    char needle[256];
    char dir[4096];
    int passed; /* the forked run came back (no crash, no hang) and passed every check */
} hostile_case;

/* The checks every hostile call gets; returns 1 when they hold (else prints why). */
static int judge(const char *name, int32_t st, int32_t expected, int any_negative, const char *needle, int out_untouched) {
    const char *msg = ftact_last_error(NULL);
    int ok = 1;
    if (any_negative ? st >= 0 : st != expected) {
        printf("FAIL %s: status %d (%s), want %s%d; message: %s\n", name, st, ftact_status_string(st),
               any_negative ? "any negative, e.g. " : "", expected, msg);
        ok = 0;
    }
    if (msg == NULL || msg[0] == 0) {
        printf("FAIL %s: empty ftact_last_error\n", name);
        ok = 0;
    } else if (needle[0] && strcmp(needle, "-") != 0 && strstr(msg, needle) == NULL) {
        printf("FAIL %s: message `%s` does not mention `%s`\n", name, msg, needle);
        ok = 0;
    }
    if (!out_untouched) {
        printf("FAIL %s: the out-parameter was written on failure\n", name);
        ok = 0;
    }
    if (ok) printf("ok   %s: %d (%s): %s\n", name, st, ftact_status_string(st), msg);
    return ok;
}

/* ---- dirs ----------------------------------------------------------------------------------- */

static size_t load_cases(const char *file, hostile_case **out) {
    FILE *f = fopen(file, "r");
    if (!f) {
        fprintf(stderr, "FATAL: cannot open %s\n", file);
        exit(2);
    }
    size_t n = 0, cap = 16;
    hostile_case *cs = (hostile_case *)calloc(cap, sizeof *cs);
    char line[8192];
    while (fgets(line, sizeof line, f)) {
        line[strcspn(line, "\n")] = 0;
        if (!line[0]) continue;
        char *fields[4];
        char *p = line;
        for (int i = 0; i < 4; i++) {
            fields[i] = p;
            p = i < 3 ? strchr(p, '\t') : NULL;
            if (i < 3) {
                if (!p) {
                    fprintf(stderr, "FATAL: bad case line: %s\n", line);
                    exit(2);
                }
                *p++ = 0;
            }
        }
        if (n == cap) {
            cap *= 2;
            cs = (hostile_case *)realloc(cs, cap * sizeof *cs);
        }
        hostile_case *c = &cs[n++];
        memset(c, 0, sizeof *c);
        snprintf(c->name, sizeof c->name, "%s", fields[0]);
        c->any_negative = strcmp(fields[1], "neg") == 0;
        c->expected = c->any_negative ? -1 : (int32_t)strtol(fields[1], NULL, 10);
        snprintf(c->needle, sizeof c->needle, "%s", fields[2]);
        snprintf(c->dir, sizeof c->dir, "%s", fields[3]);
    }
    fclose(f);
    *out = cs;
    return n;
}

/* ftact_open on the case's directory; the status and whether *out stayed untouched. */
static int32_t open_case(const hostile_case *c, int *untouched) {
    ftact_engine *e = SENTINEL_ENGINE;
    ftact_options o;
    ftact_options_init(&o);
    o.plan_threads = 1;
    o.act_threads = 1;
    int32_t st = ftact_open(c->dir, &o, &e);
    *untouched = e == SENTINEL_ENGINE;
    if (st == FTACT_OK && e != SENTINEL_ENGINE) ftact_close(e);
    return st;
}

static double now_s(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec + (double)t.tv_nsec * 1e-9;
}

/* One case in a forked child; 1 when it answered and passed. */
static int forked_case(hostile_case *c) {
    int fds[2];
    if (pipe(fds) != 0) {
        perror("pipe");
        exit(2);
    }
    fflush(stdout);
    pid_t pid = fork();
    if (pid < 0) {
        perror("fork");
        exit(2);
    }
    if (pid == 0) {
        close(fds[0]);
        /* a failed huge allocation aborts here instead of pushing a shared machine into swap */
        struct rlimit lim = {(rlim_t)4 << 30, (rlim_t)4 << 30};
        setrlimit(RLIMIT_AS, &lim);
        int untouched = 0;
        int32_t st = open_case(c, &untouched);
        char buf[8192];
        int n = snprintf(buf, sizeof buf, "%d %d %s", st, untouched, ftact_last_error(NULL));
        if (n > (int)sizeof buf - 1) n = (int)sizeof buf - 1;
        ssize_t w = write(fds[1], buf, (size_t)n);
        (void)w;
        _exit(0);
    }
    close(fds[1]);
    char buf[8192];
    size_t got = 0;
    int status = 0, exited = 0, eof = 0;
    double t0 = now_s();
    while (!(exited && eof)) {
        if (now_s() - t0 > CASE_TIMEOUT_S) {
            kill(pid, SIGKILL);
            waitpid(pid, &status, 0);
            close(fds[0]);
            printf("FAIL %s: no answer after %d s (killed)\n", c->name, CASE_TIMEOUT_S);
            return 0;
        }
        struct pollfd p = {fds[0], POLLIN, 0};
        if (!eof && poll(&p, 1, 50) > 0) {
            ssize_t r = read(fds[0], buf + got, sizeof buf - 1 - got);
            if (r > 0)
                got += (size_t)r;
            else if (r == 0 || errno != EINTR)
                eof = 1;
        } else if (eof) {
            usleep(1000);
        }
        if (!exited && waitpid(pid, &status, WNOHANG) == pid) exited = 1;
    }
    close(fds[0]);
    buf[got] = 0;
    if (WIFSIGNALED(status)) {
        printf("FAIL %s: crashed with signal %d (%s)\n", c->name, WTERMSIG(status), strsignal(WTERMSIG(status)));
        return 0;
    }
    if (!WIFEXITED(status) || WEXITSTATUS(status) != 0 || got == 0) {
        printf("FAIL %s: the child ended without an answer (status %#x)\n", c->name, status);
        return 0;
    }
    int st = 0, untouched = 0, off = 0;
    sscanf(buf, "%d %d %n", &st, &untouched, &off);
    const char *msg = buf + off;
    int ok = 1;
    if (c->any_negative ? st >= 0 : st != c->expected) {
        printf("FAIL %s: status %d (%s), want %s%d; message: %s\n", c->name, st, ftact_status_string(st),
               c->any_negative ? "any negative, e.g. " : "", c->expected, msg);
        ok = 0;
    }
    if (!msg[0]) {
        printf("FAIL %s: empty ftact_last_error\n", c->name);
        ok = 0;
    } else if (strcmp(c->needle, "-") != 0 && strstr(msg, c->needle) == NULL) {
        printf("FAIL %s: message `%s` does not mention `%s`\n", c->name, msg, c->needle);
        ok = 0;
    }
    if (!untouched) {
        printf("FAIL %s: *out was written on failure\n", c->name);
        ok = 0;
    }
    if (ok) printf("ok   %s: %d (%s): %s\n", c->name, st, ftact_status_string(st), msg);
    c->passed = ok;
    return ok;
}

static int run_dirs(const char *file) {
    hostile_case *cs;
    size_t n = load_cases(file, &cs);
    int failed = 0;
    printf("-- %zu hostile model directories, each in a forked child\n", n);
    for (size_t i = 0; i < n; i++) failed += !forked_case(&cs[i]);
    /* only the cases that passed in a child: one that failed (e.g. read /dev/zero until the
       child's address-space limit stopped it) would do the same to this process */
    printf("-- the cases that passed, one after another in this process\n");
    size_t again = 0;
    for (size_t i = 0; i < n; i++) {
        if (!cs[i].passed) continue;
        int untouched = 0;
        int32_t st = open_case(&cs[i], &untouched);
        char label[300];
        snprintf(label, sizeof label, "in-process %s", cs[i].name);
        failed += !judge(label, st, cs[i].expected, cs[i].any_negative, cs[i].needle, untouched);
        again++;
    }
    printf("host alive after %zu hostile opens in one process\n", again);
    printf("test_hostile dirs: %zu cases, %d failed\n", n, failed);
    free(cs);
    return failed;
}

/* ---- options -------------------------------------------------------------------------------- */

static int n_checks = 0; /* failures: common.h */

static void open_with(const char *model, const ftact_options *o, int32_t want, const char *needle, const char *name) {
    ftact_engine *e = SENTINEL_ENGINE;
    int32_t st = ftact_open(model, o, &e);
    n_checks++;
    if (st == FTACT_OK && e != SENTINEL_ENGINE) ftact_close(e);
    failures += !judge(name, st, want, 0, needle, e == SENTINEL_ENGINE);
}

/* An options struct of `size` bytes at the very end of a readable page, the next page
 * inaccessible: a library reading past struct_size crashes here. */
static ftact_options *options_at_page_end(size_t size, void **map, size_t *map_len) {
    size_t page = (size_t)sysconf(_SC_PAGESIZE);
    *map_len = 2 * page;
    char *m = (char *)mmap(NULL, *map_len, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
    if (m == MAP_FAILED || mprotect(m + page, page, PROT_NONE) != 0) {
        perror("mmap");
        exit(2);
    }
    *map = m;
    return (ftact_options *)(m + page - size);
}

static int run_options(const char *model) {
    ftact_options o;
    char name[256];
    const uint32_t huge_counts[] = {UINT32_MAX, UINT32_MAX - 1, 1u << 31, 65536, 257};
    for (size_t i = 0; i < sizeof huge_counts / sizeof huge_counts[0]; i++) {
        uint32_t v = huge_counts[i];
        char needle[128];
        ftact_options_init(&o);
        o.plan_threads = v;
        snprintf(name, sizeof name, "plan_threads %u", v);
        snprintf(needle, sizeof needle, "options->plan_threads is %u, more than the bound 256", v);
        open_with(model, &o, FTACT_E_INVALID_ARGUMENT, needle, name);
        ftact_options_init(&o);
        o.act_threads = v;
        snprintf(name, sizeof name, "act_threads %u", v);
        snprintf(needle, sizeof needle, "options->act_threads is %u, more than the bound 256", v);
        open_with(model, &o, FTACT_E_INVALID_ARGUMENT, needle, name);
    }
    const uint32_t huge_sides[] = {UINT32_MAX, 1u << 31, 1u << 20, 16385};
    for (size_t i = 0; i < sizeof huge_sides / sizeof huge_sides[0]; i++) {
        uint32_t v = huge_sides[i];
        char needle[128];
        ftact_options_init(&o);
        o.max_frame_width = v;
        snprintf(name, sizeof name, "max_frame_width %u", v);
        snprintf(needle, sizeof needle, "options->max_frame_width is %u, more than the bound 16384", v);
        open_with(model, &o, FTACT_E_INVALID_ARGUMENT, needle, name);
        ftact_options_init(&o);
        o.max_frame_height = v;
        snprintf(name, sizeof name, "max_frame_height %u", v);
        snprintf(needle, sizeof needle, "options->max_frame_height is %u, more than the bound 16384", v);
        open_with(model, &o, FTACT_E_INVALID_ARGUMENT, needle, name);
    }
    const uint32_t small_sizes[] = {0, 4, 8, 60, 63};
    for (size_t i = 0; i < sizeof small_sizes / sizeof small_sizes[0]; i++) {
        ftact_options_init(&o);
        o.struct_size = small_sizes[i];
        snprintf(name, sizeof name, "struct_size %u", small_sizes[i]);
        open_with(model, &o, FTACT_E_INVALID_ARGUMENT, "ftact_options.struct_size", name);
    }
    const uint32_t flags[] = {1u << 7, 1u << 31, UINT32_MAX, FTACT_FLAG_MLOCK | (1u << 5), FTACT_FLAG_EXACT_ACTIVATIONS | (1u << 2)};
    for (size_t i = 0; i < sizeof flags / sizeof flags[0]; i++) {
        ftact_options_init(&o);
        o.flags = flags[i];
        snprintf(name, sizeof name, "flags %#x", flags[i]);
        open_with(model, &o, FTACT_E_INVALID_ARGUMENT, "options->flags", name);
    }
    const uint32_t backends[] = {2, 9, 1u << 16, UINT32_MAX};
    for (size_t i = 0; i < sizeof backends / sizeof backends[0]; i++) {
        ftact_options_init(&o);
        o.backend = backends[i];
        snprintf(name, sizeof name, "backend %u", backends[i]);
        open_with(model, &o, FTACT_E_INVALID_ARGUMENT, "options->backend", name);
    }
    /* a scratch limit smaller than the model needs: refused before anything is allocated */
    const uint32_t small_mem[] = {1, 2};
    for (size_t i = 0; i < sizeof small_mem / sizeof small_mem[0]; i++) {
        ftact_options_init(&o);
        o.max_memory_mib = small_mem[i];
        /* frames up to 16K make the resize scratch alone ~2.6 MiB on any model */
        o.max_frame_width = 16384;
        o.max_frame_height = 16384;
        snprintf(name, sizeof name, "max_memory_mib %u", small_mem[i]);
        ftact_engine *e = SENTINEL_ENGINE;
        int32_t st = ftact_open(model, &o, &e);
        n_checks++;
        if (st == FTACT_OK && e != SENTINEL_ENGINE) ftact_close(e);
        failures += !judge(name, st, -1, 1, "memory limit", e == SENTINEL_ENGINE);
    }

    /* good structs of other sizes open: version 1's 64 bytes at the end of a page (reading past
       it would fault), and a newer, larger struct */
    const size_t sizes[] = {sizeof(ftact_options), sizeof(ftact_options) + 4, sizeof(ftact_options) + 64};
    for (size_t i = 0; i < sizeof sizes / sizeof sizes[0]; i++) {
        void *map;
        size_t map_len;
        ftact_options *p = options_at_page_end(sizes[i], &map, &map_len);
        memset(p, 0, sizes[i]);
        p->struct_size = (uint32_t)sizes[i];
        p->plan_threads = 1;
        ftact_engine *e = NULL;
        int32_t st = ftact_open(model, p, &e);
        n_checks++;
        if (st != FTACT_OK || e == NULL) {
            printf("FAIL options of %zu bytes: %d (%s): %s\n", sizes[i], st, ftact_status_string(st), ftact_last_error(NULL));
            failures++;
        } else {
            printf("ok   options of %zu bytes (struct_size %zu) open\n", sizes[i], sizes[i]);
            ftact_close(e);
        }
        munmap(map, map_len);
    }
    /* ftact_options_init writes exactly the version 1 struct: the bytes after it are untouched */
    {
        unsigned char buf[sizeof(ftact_options) + 16];
        memset(buf, 0xab, sizeof buf);
        ftact_options_init((ftact_options *)buf);
        int untouched = 1;
        for (size_t i = sizeof(ftact_options); i < sizeof buf; i++) untouched &= buf[i] == 0xab;
        n_checks++;
        if (!untouched || ((ftact_options *)buf)->struct_size != 64) {
            printf("FAIL ftact_options_init wrote past the 64-byte version 1 struct\n");
            failures++;
        } else {
            printf("ok   ftact_options_init writes 64 bytes\n");
        }
    }
    printf("test_hostile options: %d cases, %d failed\n", n_checks, failures);
    return failures;
}

/* ---- calls on an open engine ---------------------------------------------------------------- */

#define OUT_SENTINEL 7.0f
#define SEQ_SENTINEL 0xdeadbeefull

typedef struct outs {
    float wp[4096], ac[4096];
    ftact_step_output out;
} outs;

static void prep(outs *r, size_t k6, size_t ha) {
    for (size_t i = 0; i < 4096; i++) r->wp[i] = r->ac[i] = OUT_SENTINEL;
    memset(&r->out, 0, sizeof r->out);
    r->out.struct_size = sizeof r->out;
    r->out.waypoints = r->wp;
    r->out.waypoints_capacity = k6;
    r->out.actions = r->ac;
    r->out.actions_capacity = ha;
    r->out.plan_seq = SEQ_SENTINEL;
    r->out.plan_ms = r->out.act_ms = r->out.plan_age_ms = OUT_SENTINEL;
}

static int untouched(const outs *r) {
    for (size_t i = 0; i < 4096; i++)
        if (r->wp[i] != OUT_SENTINEL || r->ac[i] != OUT_SENTINEL) return 0;
    return r->out.plan_seq == SEQ_SENTINEL && r->out.plan_ms == OUT_SENTINEL && r->out.act_ms == OUT_SENTINEL &&
           r->out.plan_age_ms == OUT_SENTINEL;
}

enum { STEP = 1, ACT = 2, PLAN = 4 };
static size_t K6, HA;

/* The observation through step / act / plan (those in `calls`): status, message, outputs. */
static void hostile(ftact_engine *e, int calls, const ftact_observation *obs, int32_t want, const char *needle,
                    const char *what) {
    for (int c = STEP; c <= PLAN; c <<= 1) {
        if (!(calls & c)) continue;
        outs r;
        prep(&r, K6, HA);
        int32_t st = c == STEP ? ftact_step(e, obs, &r.out) : c == ACT ? ftact_act(e, obs, &r.out) : ftact_plan(e, obs);
        char label[300];
        snprintf(label, sizeof label, "%s: %s", c == STEP ? "step" : c == ACT ? "act" : "plan", what);
        n_checks++;
        failures += !judge(label, st, want, 0, needle, untouched(&r));
    }
}

/* An engine on `model` with one plan thread, synthetic inputs for it in `in`, K6 and HA set. */
static ftact_engine *open_synthetic(const char *model, synthetic *in, uint64_t seed) {
    ftact_options o;
    ftact_options_init(&o);
    o.plan_threads = 1;
    ftact_engine *e = NULL;
    REQUIRE_OK(ftact_open(model, &o, &e));
    synthetic_inputs(e, in, 4096, seed);
    K6 = in->k6;
    HA = in->ha;
    return e;
}

static int run_calls(const char *model) {
    static synthetic in;
    ftact_engine *e = open_synthetic(model, &in, 5);
    size_t w = in.info.image_width, h = in.info.image_height, ni = in.info.n_images, ad = in.info.action_dim;
    ftact_image *imgs = in.images;
    float *state = in.state, bad[64];
    ftact_observation obs = in.obs;
    int64_t ids[3] = {20, 21, 22};
    REQUIRE_OK(ftact_set_instruction_ids(e, ids, 3));
    outs good;
    prep(&good, K6, HA);
    REQUIRE_OK(ftact_step(e, &obs, &good.out));

    ftact_observation b;
    ftact_image im[8];
    /* non-finite state, at each position */
    const float nonfinite[3] = {NAN, INFINITY, -INFINITY};
    for (size_t k = 0; k < 3; k++)
        for (size_t i = 0; i < ad; i += ad > 1 ? ad - 1 : 1) {
            memcpy(bad, state, sizeof bad);
            bad[i] = nonfinite[k];
            b = obs;
            b.state = bad;
            char what[64], needle[64];
            snprintf(what, sizeof what, "state[%zu] = %f", i, (double)nonfinite[k]);
            snprintf(needle, sizeof needle, "state[%zu] is", i);
            hostile(e, STEP | ACT, &b, FTACT_E_INVALID_ARGUMENT, needle, what);
        }
    /* huge counts with small (or no) buffers: never read */
    const size_t huge[] = {SIZE_MAX, SIZE_MAX / 2, SIZE_MAX / 4 + 1, (size_t)1 << 40, 1000000};
    for (size_t k = 0; k < sizeof huge / sizeof huge[0]; k++) {
        char what[96];
        b = obs;
        b.n_images = huge[k];
        snprintf(what, sizeof what, "n_images %zu", huge[k]);
        hostile(e, STEP | PLAN, &b, FTACT_E_INVALID_ARGUMENT, "n_images", what);
        b = obs;
        b.n_state = huge[k];
        snprintf(what, sizeof what, "n_state %zu", huge[k]);
        hostile(e, STEP | ACT, &b, FTACT_E_INVALID_ARGUMENT, "state", what);
        b = obs;
        b.action_mask = state;
        b.n_action_mask = huge[k];
        snprintf(what, sizeof what, "n_action_mask %zu", huge[k]);
        hostile(e, STEP | ACT, &b, FTACT_E_INVALID_ARGUMENT, "action_mask", what);
        b = obs;
        b.noise = state;
        b.n_noise = huge[k];
        snprintf(what, sizeof what, "n_noise %zu", huge[k]);
        hostile(e, STEP | ACT, &b, FTACT_E_INVALID_ARGUMENT, "noise", what);
        n_checks++;
        int32_t st = ftact_set_instruction_ids(e, ids, huge[k]);
        snprintf(what, sizeof what, "set_instruction_ids n %zu", huge[k]);
        failures += !judge(what, st, FTACT_E_INVALID_ARGUMENT, 0, "instruction ids", 1);
    }
    /* frames: stride smaller than a row, sizes beyond the max (with a small buffer), sizes whose
       byte length overflows, NULL data, unknown formats */
    const uint32_t strides[] = {1, (uint32_t)(w * 3 - 1), (uint32_t)w};
    for (size_t k = 0; k < 3; k++) {
        memcpy(im, imgs, sizeof im);
        im[0].stride_bytes = strides[k];
        b = obs;
        b.images = im;
        char what[64];
        snprintf(what, sizeof what, "stride %u < row %zu", strides[k], w * 3);
        hostile(e, STEP | PLAN, &b, FTACT_E_INVALID_ARGUMENT, "stride", what);
    }
    const uint32_t sides[][3] = {{UINT32_MAX, UINT32_MAX, 0}, {UINT32_MAX, 64, 0}, {64, UINT32_MAX, 0},
                                 {1921, 1080, 0}, {1920, 1081, 0}, {16384, 16384, 0},
                                 {100000, 100000, 0}, {UINT32_MAX, UINT32_MAX, UINT32_MAX}, {1921, 64, UINT32_MAX}};
    /* (a stride within the limits over a buffer shorter than stride x height is the caller's lie,
       which no C ABI without a buffer length can see: not a case here) */
    for (size_t k = 0; k < sizeof sides / sizeof sides[0]; k++) {
        memcpy(im, imgs, sizeof im);
        im[0].width = sides[k][0];
        im[0].height = sides[k][1];
        im[0].stride_bytes = sides[k][2];
        b = obs;
        b.images = im;
        char what[96];
        snprintf(what, sizeof what, "frame %ux%u stride %u over a %zux%zu buffer", sides[k][0], sides[k][1], sides[k][2], w, h);
        hostile(e, STEP | PLAN, &b, FTACT_E_INVALID_ARGUMENT, "frame 0", what);
    }
    memcpy(im, imgs, sizeof im);
    im[ni - 1].data = NULL;
    b = obs;
    b.images = im;
    hostile(e, STEP | PLAN, &b, FTACT_E_INVALID_ARGUMENT, "data is NULL", "NULL frame data");
    const uint32_t formats[] = {4, 99, UINT32_MAX};
    for (size_t k = 0; k < 3; k++) {
        memcpy(im, imgs, sizeof im);
        im[0].format = formats[k];
        b = obs;
        b.images = im;
        char what[64];
        snprintf(what, sizeof what, "pixel format %u", formats[k]);
        hostile(e, STEP | PLAN, &b, FTACT_E_INVALID_ARGUMENT, "unknown pixel format", what);
    }
    /* NULL arrays with counts, struct sizes 0 and too small */
    b = obs;
    b.images = NULL;
    hostile(e, STEP | PLAN, &b, FTACT_E_INVALID_ARGUMENT, "obs->images is NULL", "NULL images");
    b = obs;
    b.state = NULL;
    hostile(e, STEP | ACT, &b, FTACT_E_INVALID_ARGUMENT, "obs->state is NULL", "NULL state");
    const uint32_t small[] = {0, 1, 8, (uint32_t)sizeof(ftact_observation) - 1};
    for (size_t k = 0; k < 4; k++) {
        b = obs;
        b.struct_size = small[k];
        char what[64];
        snprintf(what, sizeof what, "obs struct_size %u", small[k]);
        hostile(e, STEP | ACT | PLAN, &b, FTACT_E_INVALID_ARGUMENT, "ftact_observation.struct_size", what);
        outs r;
        prep(&r, K6, HA);
        r.out.struct_size = small[k] < sizeof(ftact_step_output) ? small[k] : 0;
        n_checks++;
        snprintf(what, sizeof what, "out struct_size %u", r.out.struct_size);
        failures += !judge(what, ftact_act(e, &obs, &r.out), FTACT_E_INVALID_ARGUMENT, 0, "ftact_step_output.struct_size",
                           untouched(&r));
        ftact_model_info mi;
        memset(&mi, 0x5a, sizeof mi);
        mi.struct_size = small[k] < sizeof(ftact_model_info) ? small[k] : 0;
        n_checks++;
        snprintf(what, sizeof what, "info struct_size %u", mi.struct_size);
        failures += !judge(what, ftact_info(e, &mi), FTACT_E_INVALID_ARGUMENT, 0, "ftact_model_info.struct_size",
                           mi.image_height == 0x5a5a5a5au);
    }
    /* misaligned struct pointers: refused before a field is read */
    {
        static unsigned char raw[sizeof(ftact_observation) + sizeof(ftact_step_output) + 64] __attribute__((aligned(16)));
        ftact_observation *mo = (ftact_observation *)(void *)(raw + 4);
        memcpy(mo, &obs, sizeof obs);
        hostile(e, STEP | ACT | PLAN, mo, FTACT_E_INVALID_ARGUMENT, "obs is not aligned", "misaligned obs");
        outs r;
        prep(&r, K6, HA);
        ftact_step_output *mout = (ftact_step_output *)(void *)(raw + sizeof(ftact_observation) + 12);
        memcpy(mout, &r.out, sizeof r.out);
        n_checks++;
        failures += !judge("misaligned out", ftact_act(e, &obs, mout), FTACT_E_INVALID_ARGUMENT, 0, "out is not aligned",
                           untouched(&r) && memcmp(mout, &r.out, sizeof r.out) == 0);
    }
    /* huge capacities over small buffers are fine (only what is needed is written) and NaN
       ctrl_freq is refused */
    b = obs;
    b.ctrl_freq = NAN;
    hostile(e, STEP | ACT, &b, FTACT_E_INVALID_ARGUMENT, "ctrl_freq", "ctrl_freq NaN");
    b.ctrl_freq = -1.0f;
    hostile(e, STEP | ACT, &b, FTACT_E_INVALID_ARGUMENT, "ctrl_freq", "ctrl_freq -1");

    /* the engine survived: act gives the good result again, bit for bit */
    outs r;
    prep(&r, K6, HA);
    REQUIRE_OK(ftact_act(e, &obs, &r.out));
    n_checks++;
    if (memcmp(r.wp, good.wp, K6 * 4) != 0 || memcmp(r.ac, good.ac, HA * 4) != 0) {
        printf("FAIL act after the hostile calls differs from the first step\n");
        failures++;
    }
    ftact_close(e);
    free(in.pixels);
    printf("test_hostile calls: %d cases, %d failed\n", n_checks, failures);
    return failures;
}

/* ---- ftact_set_instruction ------------------------------------------------------------------ */

/* `n` bytes at the very end of a readable page, the next page inaccessible: a library reading
 * past `len` (or looking for a NUL) crashes here. */
static char *text_at_page_end(const void *bytes, size_t n) {
    size_t page = (size_t)sysconf(_SC_PAGESIZE);
    size_t pages = (n + page - 1) / page + 1;
    char *m = (char *)mmap(NULL, (pages + 1) * page, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
    if (m == MAP_FAILED || mprotect(m + pages * page, page, PROT_NONE) != 0) {
        perror("mmap");
        exit(2);
    }
    char *p = m + pages * page - n;
    memcpy(p, bytes, n);
    return p;
}

typedef struct in_force {
    int64_t ids[64];
    size_t n_ids;
    outs act; /* what act gave on the plan of this instruction */
} in_force;

static ftact_observation text_obs;

/* The instruction in force: its ids (test hook) and act on its plan. */
static int same_in_force(ftact_engine *e, const in_force *f) {
    int64_t ids[64];
    size_t n = 0;
    if (ftact_test_instruction_ids(e, ids, 64, &n) != FTACT_OK || n != f->n_ids || memcmp(ids, f->ids, n * 8) != 0)
        return 0;
    outs r;
    prep(&r, K6, HA);
    if (ftact_act(e, &text_obs, &r.out) != FTACT_OK) return 0;
    return memcmp(r.wp, f->act.wp, K6 * 4) == 0 && memcmp(r.ac, f->act.ac, HA * 4) == 0;
}

/* One refused ftact_set_instruction: status, message, and the previous instruction in force. */
static void refused_text(ftact_engine *e, const in_force *f, const char *text, size_t len, int32_t want,
                         const char *needle, const char *what) {
    int32_t st = ftact_set_instruction(e, text, len);
    char msg[1024];
    snprintf(msg, sizeof msg, "%s", ftact_last_error(NULL));
    n_checks++;
    /* judge reads ftact_last_error: check the instruction after it */
    int ok = judge(what, st, want, 0, needle, 1);
    if (!same_in_force(e, f)) {
        printf("FAIL %s: the previous instruction is no longer in force (message was: %s)\n", what, msg);
        ok = 0;
    }
    failures += !ok;
}

static void accepted_text(ftact_engine *e, const char *text, size_t len, size_t min_ids, const char *what) {
    int32_t st = ftact_set_instruction(e, text, len);
    size_t n = 0;
    n_checks++;
    if (st != FTACT_OK) {
        printf("FAIL %s: status %d (%s): %s\n", what, st, ftact_status_string(st), ftact_last_error(NULL));
        failures++;
    } else if (ftact_test_instruction_ids(e, NULL, 0, &n) != FTACT_OK || n < min_ids) {
        printf("FAIL %s: %zu ids in force, want at least %zu\n", what, n, min_ids);
        failures++;
    } else {
        printf("ok   %s: accepted, %zu ids\n", what, n);
    }
}

/* Sets `text` and plans on it: the instruction in force afterwards. */
static void set_in_force(ftact_engine *e, const char *text, in_force *f) {
    REQUIRE_OK(ftact_set_instruction(e, text, strlen(text)));
    REQUIRE_OK(ftact_plan(e, &text_obs));
    REQUIRE_OK(ftact_test_instruction_ids(e, f->ids, 64, &f->n_ids));
    prep(&f->act, K6, HA);
    REQUIRE_OK(ftact_act(e, &text_obs, &f->act.out));
}

static int run_text(const char *model, const char *no_tokenizer, size_t bound) {
    static synthetic in;
    ftact_engine *e = open_synthetic(model, &in, 3);
    text_obs = in.obs;
    in_force f;
    set_in_force(e, "pick up the red block", &f);
    char what[160], needle[160];

    /* invalid UTF-8: every kind of bad byte sequence, at the start, inside and at the end; the
       message names the byte offset of the first bad byte */
    static const struct { const char *name, *bytes; size_t len, at; } bad[] = {
        {"lone continuation byte 0x80", "ab\x80" "cd", 5, 2},
        {"lone continuation byte 0xBF at the start", "\xbf" "abc", 4, 0},
        {"two continuation bytes", "a\x80\x80", 3, 1},
        {"0xFF", "\xff", 1, 0},
        {"0xFE inside", "pick\xfeup", 7, 4},
        {"0xF5 (past U+10FFFF)", "x\xf5\x80\x80\x80", 5, 1},
        {"U+110000 as F4 90 80 80", "x\xf4\x90\x80\x80", 5, 1},
        {"overlong '/' C0 AF", "a\xc0\xaf", 3, 1},
        {"overlong C1 BF", "\xc1\xbf", 2, 0},
        {"overlong 3-byte E0 80 AF", "ab\xe0\x80\xaf", 5, 2},
        {"overlong 4-byte F0 80 80 AF", "abc\xf0\x80\x80\xaf", 7, 3},
        {"surrogate U+D800 as ED A0 80", "x\xed\xa0\x80y", 5, 1},
        {"surrogate U+DFFF as ED BF BF", "\xed\xbf\xbf", 3, 0},
        {"truncated 2-byte sequence at the end", "go\xc3", 3, 2},
        {"truncated 3-byte sequence at the end", "go\xe6\x8b", 4, 2},
        {"truncated 4-byte sequence at the end", "go \xf0\x9f\x98", 6, 3},
        {"truncated 4-byte sequence inside", "go \xf0\x9f\x98 now", 10, 3},
        {"a start byte where a continuation belongs", "\xe6\x8b\xe6\x8b\xbf", 5, 0},
        {"bad byte after multi-byte text", "\xe6\x8b\xbf\xe8\xb5\xb7\x80", 7, 6},
    };
    for (size_t k = 0; k < sizeof bad / sizeof bad[0]; k++) {
        snprintf(what, sizeof what, "invalid UTF-8: %s", bad[k].name);
        snprintf(needle, sizeof needle, "not valid UTF-8");
        refused_text(e, &f, bad[k].bytes, bad[k].len, FTACT_E_INVALID_ARGUMENT, needle, what);
        snprintf(needle, sizeof needle, "at byte offset %zu", bad[k].at);
        refused_text(e, &f, text_at_page_end(bad[k].bytes, bad[k].len), bad[k].len, FTACT_E_INVALID_ARGUMENT, needle, what);
    }
    /* lengths past the bound over 8 bytes at the end of a page: refused from len alone */
    const size_t lens[] = {bound + 1, bound * 2, (size_t)1 << 40, SIZE_MAX / 2, SIZE_MAX - 1, SIZE_MAX};
    char *eight = text_at_page_end("pick up ", 8);
    for (size_t k = 0; k < sizeof lens / sizeof lens[0]; k++) {
        snprintf(what, sizeof what, "len %zu over 8 readable bytes", lens[k]);
        snprintf(needle, sizeof needle, "len is %zu", lens[k]);
        refused_text(e, &f, eight, lens[k], FTACT_E_INVALID_ARGUMENT, needle, what);
    }
    /* len exactly the bound, all of it readable up to the page end: read, and too many tokens */
    char *full = (char *)malloc(bound);
    memset(full, 'a', bound);
    for (size_t i = 1; i < bound; i += 2) full[i] = ' ';
    refused_text(e, &f, text_at_page_end(full, bound), bound, FTACT_E_INVALID_ARGUMENT, "tokens, more than", "len = the bound, too many tokens");
    free(full);
    /* empty, NULL */
    refused_text(e, &f, eight, 0, FTACT_E_INVALID_ARGUMENT, "empty", "len 0");
    refused_text(e, &f, NULL, 0, FTACT_E_INVALID_ARGUMENT, "empty", "NULL, len 0");
    refused_text(e, &f, NULL, 1, FTACT_E_INVALID_ARGUMENT, "utf8 is NULL but len is 1", "NULL, len 1");
    refused_text(e, &f, NULL, SIZE_MAX, FTACT_E_INVALID_ARGUMENT, "utf8 is NULL", "NULL, len SIZE_MAX");
    n_checks++;
    failures += !judge("NULL engine", ftact_set_instruction(NULL, "pick", 4), FTACT_E_INVALID_ARGUMENT, 0, "engine is NULL", 1);
    /* the text of every special and added token, alone and inside text */
    static const char *specials[] = {"<|vision_start|>", "<|vision_end|>", "<|vision_pad|>", "<|image_pad|>", "<|video_pad|>",
                                     "<|im_start|>", "<|im_end|>", "<|endoftext|>", "<tool_call>", "</tool_call>"};
    for (size_t k = 0; k < sizeof specials / sizeof specials[0]; k++) {
        char t[128];
        snprintf(what, sizeof what, "special token %s", specials[k]);
        refused_text(e, &f, specials[k], strlen(specials[k]), FTACT_E_INVALID_ARGUMENT, specials[k], what);
        snprintf(t, sizeof t, "go %s now", specials[k]);
        snprintf(what, sizeof what, "special token inside \"%s\"", t);
        refused_text(e, &f, t, strlen(t), FTACT_E_INVALID_ARGUMENT, "at byte 3", what);
    }
    /* too many tokens */
    const char *long_text = "pick up the red block and put it in the green bowl on the left side of the table";
    refused_text(e, &f, long_text, strlen(long_text), FTACT_E_INVALID_ARGUMENT, "more than prompt.max_instruction_tokens",
                 "too many tokens");
    /* a failure never published a plan: act is still ready on the old one (checked by each
       refusal); now the accepted texts, each at the end of a page (no NUL after it) */
    accepted_text(e, text_at_page_end("pick up", 7), 7, 1, "text at the end of a page, no NUL after it");
    accepted_text(e, "pick\0up", 7, 3, "an embedded NUL is text (U+0000)");
    accepted_text(e, "pick up\0", 8, 2, "sizeof instead of strlen: the NUL is tokenized too");
    accepted_text(e, "<|im_start", 10, 1, "an incomplete special token is text");
    accepted_text(e, "\xe6\x8b\xbf\xe8\xb5\xb7", 6, 1, "CJK");
    n_checks++;
    outs r;
    prep(&r, K6, HA);
    int32_t st = ftact_act(e, &text_obs, &r.out);
    failures += !judge("act after a new instruction, before its plan", st, FTACT_E_NOT_READY, 0, "not ready", untouched(&r));
    ftact_close(e);

    /* no tokenizer.json: unsupported, whatever the text */
    REQUIRE_OK(ftact_open(no_tokenizer, NULL, &e));
    const char *texts[] = {"pick up", "", "\xff", "<|im_start|>"};
    for (size_t k = 0; k < 4; k++) {
        n_checks++;
        snprintf(what, sizeof what, "no tokenizer.json, text %zu", k);
        failures += !judge(what, ftact_set_instruction(e, texts[k], strlen(texts[k])), FTACT_E_UNSUPPORTED, 0, "has no tokenizer.json", 1);
    }
    n_checks++;
    failures += !judge("no tokenizer.json, len SIZE_MAX", ftact_set_instruction(e, eight, SIZE_MAX), FTACT_E_UNSUPPORTED, 0,
                       "ftact_set_instruction_ids", 1);
    ftact_close(e);
    free(in.pixels);
    printf("test_hostile text: %d cases, %d failed\n", n_checks, failures);
    return failures;
}

int main(int argc, char **argv) {
    if (argc != 3 && !(argc == 5 && strcmp(argv[1], "text") == 0)) {
        fprintf(stderr, "usage: %s dirs CASES_FILE | options MODEL_DIR | calls MODEL_DIR | text MODEL_DIR NO_TOKENIZER_DIR BOUND\n",
                argv[0]);
        return 2;
    }
    setvbuf(stdout, NULL, _IOLBF, 0);
    /* a safety net for a shared test machine: no case may take more than 8 GiB of address space
       (the forked children get 4 GiB) */
    struct rlimit lim = {(rlim_t)8 << 30, (rlim_t)8 << 30};
    setrlimit(RLIMIT_AS, &lim);
    int failed;
    if (strcmp(argv[1], "dirs") == 0)
        failed = run_dirs(argv[2]);
    else if (strcmp(argv[1], "options") == 0)
        failed = run_options(argv[2]);
    else if (strcmp(argv[1], "calls") == 0)
        failed = run_calls(argv[2]);
    else if (strcmp(argv[1], "text") == 0)
        failed = run_text(argv[2], argv[3], (size_t)strtoull(argv[4], NULL, 10));
    else {
        fprintf(stderr, "unknown mode %s\n", argv[1]);
        return 2;
    }
    return failed ? 1 : 0;
}
