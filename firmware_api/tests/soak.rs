//! The soak (issue 11), through the C ABI as a controller drives it: on a random `tiny` model
//! (the `ftact synth` code path), a planner thread calls `ftact_plan` continuously (alternating
//! two frames) beside a control thread calling `ftact_act` at a fixed rate (500 Hz, sleeping to
//! absolute deadlines t0 + i·period, so a late step never shifts the later ones). After a
//! warm-up it runs N act steps and prints the resident set size at the start and the end (from
//! /proc/self/smaps_rollup), the heap allocations in the whole process during the steps (a
//! counting global allocator), the act latency distribution (p50, p99, max), the deadline misses
//! (an act that ends after its period; the loop then skips to the next period boundary, as a
//! controller does) and the number of plans. Asserted: RSS flat within 1 MiB
//! and 0 allocations on the act and plan paths. Timings are printed, never asserted.
//!
//! Short by default (1000 steps, 2 s); `FTACT_SOAK_PLANNER=0` acts without the planner (for
//! comparison), `FTACT_SOAK_HZ` sets the control rate; the long run:
//! `FTACT_SOAK_STEPS=10000 cargo test --release -p firmware_api --test soak -- --nocapture`.

mod common;
use common::*;

use std::ffi::CString;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use ftact::*;

/// The workspace's counting allocator (alloc, realloc and, through the default alloc_zeroed,
/// zeroed allocations), shared with the root crate's allocation tests.
#[path = "../../tests/common/counting.rs"]
mod counting;
use counting::{Counting, ALLOCS, COUNTING};

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Resident set size in bytes (smaps_rollup's Rss, else statm's resident pages x 4 KiB).
fn rss_bytes() -> u64 {
    if let Ok(s) = std::fs::read_to_string("/proc/self/smaps_rollup") {
        if let Some(kb) = s.lines().find_map(|l| l.strip_prefix("Rss:")).and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok()) {
            return kb * 1024;
        }
    }
    let s = std::fs::read_to_string("/proc/self/statm").unwrap();
    s.split_whitespace().nth(1).unwrap().parse::<u64>().unwrap() * 4096
}

/// CPU time (user + system) of the calling thread, from /proc/thread-self/stat (clock ticks of
/// 10 ms: meaningful over many steps only).
fn thread_cpu_s() -> f64 {
    let s = std::fs::read_to_string("/proc/thread-self/stat").unwrap_or_default();
    // fields after the command name in parentheses; utime and stime are fields 14 and 15
    let rest = s.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<&str> = rest.split_whitespace().collect();
    let tick = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (tick(11) + tick(12)) / 100.0
}

fn cpu_name() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| s.lines().find_map(|l| l.strip_prefix("model name").map(|v| v.trim_start_matches([' ', '\t', ':']).to_string())))
        .unwrap_or_else(|| "unknown CPU".into())
}

struct Engine(*mut ftact_engine);
// SAFETY: DESIGN §4: one ftact_plan and one ftact_act may run at the same time on one engine.
unsafe impl Sync for Engine {}
unsafe impl Send for Engine {}

/// The planner's observations (raw pointers into buffers that outlive the scope).
struct PlanObs([ftact_observation; 2]);
// SAFETY: read-only pointers to buffers that live until after the planner thread is joined
unsafe impl Send for PlanObs {}

fn last_error() -> String {
    unsafe { std::ffi::CStr::from_ptr(ftact_last_error(std::ptr::null())) }.to_string_lossy().into_owned()
}

#[test]
fn soak_plan_beside_act_at_500_hz() {
    let steps: usize = std::env::var("FTACT_SOAK_STEPS").ok().and_then(|s| s.parse().ok()).unwrap_or(1000);
    let hz: f64 = std::env::var("FTACT_SOAK_HZ").ok().and_then(|s| s.parse().ok()).filter(|h: &f64| *h > 0.0 && *h <= 10_000.0).unwrap_or(500.0);
    let with_planner = std::env::var("FTACT_SOAK_PLANNER").as_deref() != Ok("0");
    let period = Duration::from_secs_f64(1.0 / hz);
    let d = scratch("soak");
    let model = tiny_model(&d.join("tiny"));
    let dir = CString::new(model.as_os_str().as_encoded_bytes()).unwrap();

    let mut o = ftact_options { struct_size: 0, ..Default::default() };
    unsafe { ftact_options_init(&mut o) };
    o.plan_threads = 1;
    o.act_threads = 0; // act on the control thread itself
    let mut e: *mut ftact_engine = std::ptr::null_mut();
    assert_eq!(unsafe { ftact_open(dir.as_ptr(), &o, &mut e) }, FTACT_OK, "{}", last_error());
    let mut info = ftact_model_info { struct_size: std::mem::size_of::<ftact_model_info>() as u32, ..Default::default() };
    assert_eq!(unsafe { ftact_info(e, &mut info) }, FTACT_OK);
    let (w, h, n_img) = (info.image_width as usize, info.image_height as usize, info.n_images as usize);
    let (k6, ha) = (info.spatial_tokens as usize * 6, (info.horizon * info.action_dim) as usize);
    // two camera frames, larger than the model's input (each plan resizes)
    let (fw, fh) = (w * 3, h * 2);
    let px_a: Vec<u8> = (0..fw * fh * 3).map(|i| (i * 37 % 251) as u8).collect();
    let px_b: Vec<u8> = px_a.iter().map(|v| v ^ 0x5a).collect();
    let img = |p: &[u8]| ftact_image { data: p.as_ptr(), width: fw as u32, height: fh as u32, stride_bytes: 0, format: FTACT_PIXEL_RGB8 };
    let imgs_a = vec![img(&px_a); n_img];
    let imgs_b = vec![img(&px_b); n_img];
    let state: Vec<f32> = (0..info.action_dim).map(|i| 0.05 * i as f32).collect();
    let obs = |imgs: &[ftact_image], seed: u64| observation(imgs, &state, seed);
    let ids = [20i64, 21, 22];
    assert_eq!(unsafe { ftact_set_instruction_ids(e, ids.as_ptr(), ids.len()) }, FTACT_OK);
    let mut wp = vec![0f32; k6];
    let mut ac = vec![0f32; ha];
    let mut out = step_output(&mut wp, &mut ac);
    assert_eq!(unsafe { ftact_step(e, &obs(&imgs_a, 1), &mut out) }, FTACT_OK, "{}", last_error());

    // per-step records, allocated (and touched) before anything is measured
    let mut lat_us = vec![0f32; steps];
    let mut seqs = vec![0u64; steps];
    let eng = Engine(e);
    let stop = AtomicBool::new(false);
    let plans = AtomicU64::new(0);
    let plan_fail = AtomicU64::new(0);
    let warm = 200usize;
    let (mut rss0, mut rss1, mut allocs, mut misses, mut late_max_us) = (0u64, 0u64, 0usize, 0usize, 0f64);
    let mut elapsed = Duration::ZERO;
    let plan_obs = PlanObs([obs(&imgs_a, 2), obs(&imgs_b, 3)]);
    std::thread::scope(|s| {
        let planner = s.spawn(|| {
            let eng = &eng;
            let po = plan_obs;
            let mut i = 0u64;
            if !with_planner {
                // FTACT_SOAK_PLANNER=0: act alone, for comparison (one plan so that act has one)
                while !stop.load(Ordering::Acquire) {
                    if plans.load(Ordering::Relaxed) < 4 {
                        plans.fetch_add(1, Ordering::Relaxed);
                    }
                    std::thread::sleep(Duration::from_millis(5));
                }
            }
            while !stop.load(Ordering::Acquire) {
                let o = &po.0[(i % 2) as usize];
                if unsafe { ftact_plan(eng.0, o) } != FTACT_OK {
                    plan_fail.fetch_add(1, Ordering::Relaxed);
                }
                plans.fetch_add(1, Ordering::Relaxed);
                i += 1;
            }
        });
        // control thread: warm-up (the planner's first plans on its thread, this thread's stack),
        // then the measured steps
        let act_obs = obs(&[], 0);
        let one = |seed: u64, out: &mut ftact_step_output| {
            let a = ftact_observation { seed, ..act_obs };
            let st = unsafe { ftact_act(eng.0, &a, out) };
            assert_eq!(st, FTACT_OK);
        };
        let t_warm = Instant::now();
        for i in 0..warm {
            let deadline = t_warm + period * i as u32;
            if let Some(d) = deadline.checked_duration_since(Instant::now()) {
                std::thread::sleep(d);
            }
            one(i as u64, &mut out);
        }
        while plans.load(Ordering::Relaxed) < 4 {
            std::thread::sleep(period);
        }
        rss0 = rss_bytes();
        let cpu0 = thread_cpu_s();
        ALLOCS.store(0, Ordering::SeqCst);
        COUNTING.store(true, Ordering::SeqCst);
        let plans0 = plans.load(Ordering::Relaxed);
        let t0 = Instant::now();
        let period_ns = period.as_nanos() as u64;
        let mut next = t0;
        for i in 0..steps {
            let now = Instant::now();
            match next.checked_duration_since(now) {
                Some(d) => std::thread::sleep(d),
                None => late_max_us = late_max_us.max(now.duration_since(next).as_secs_f64() * 1e6),
            }
            let a0 = Instant::now();
            one(1000 + i as u64, &mut out);
            let a1 = Instant::now();
            lat_us[i] = a1.duration_since(a0).as_secs_f32() * 1e6;
            seqs[i] = out.plan_seq;
            if a1 > next + period {
                // a miss: the controller skips to the next period boundary still ahead
                misses += 1;
                let behind = a1.duration_since(t0).as_nanos() as u64 / period_ns;
                next = t0 + Duration::from_nanos(period_ns * (behind + 1));
            } else {
                next += period;
            }
        }
        elapsed = t0.elapsed();
        COUNTING.store(false, Ordering::SeqCst);
        allocs = ALLOCS.load(Ordering::SeqCst);
        let act_cpu_us = (thread_cpu_s() - cpu0) * 1e6 / steps as f64;
        let plans_run = plans.load(Ordering::Relaxed) - plans0;
        stop.store(true, Ordering::Release);
        planner.join().unwrap();
        rss1 = rss_bytes();
        let mut sorted = lat_us.clone();
        sorted.sort_by(|a, b| a.total_cmp(b));
        let q = |p: f64| sorted[((sorted.len() - 1) as f64 * p).round() as usize];
        let distinct = seqs.windows(2).filter(|w| w[1] != w[0]).count() + 1;
        println!(
            "soak on {} ({} steps at {hz} Hz, {:.2} s; tiny preset, CPU backend, plan_threads 1, act on the control thread)",
            cpu_name(),
            steps,
            elapsed.as_secs_f64()
        );
        println!(
            "  RSS at start {:.2} MiB, at end {:.2} MiB (delta {:+} KiB)",
            rss0 as f64 / 1048576.0,
            rss1 as f64 / 1048576.0,
            (rss1 as i64 - rss0 as i64) / 1024
        );
        println!("  heap allocations during the steps (whole process, planner included): {allocs}");
        println!("  act latency: p50 {:.1} us, p99 {:.1} us, max {:.1} us; the control thread's CPU time per step {act_cpu_us:.1} us", q(0.5), q(0.99), q(1.0));
        println!("  deadline misses: {misses} of {steps} (an act ending after its {:.2} ms period; the next step then waits for the next boundary); worst start lateness {late_max_us:.1} us", 1e3 / hz);
        println!("  plans beside the acts: {plans_run} ({:.1} Hz), {} distinct plans used by the acts", plans_run as f64 / elapsed.as_secs_f64(), distinct);
    });
    assert_eq!(plan_fail.load(Ordering::Relaxed), 0, "a plan failed: {}", last_error());
    assert!(seqs.windows(2).all(|w| w[1] >= w[0]), "plan_seq went backwards");
    assert!(!with_planner || seqs[steps - 1] > seqs[0], "the acts never saw a new plan");
    assert_eq!(allocs, 0, "heap allocations on the act / plan paths after warm-up");
    let delta = rss1.abs_diff(rss0);
    assert!(delta <= 1 << 20, "RSS grew by {delta} bytes during the soak ({rss0} -> {rss1})");
    unsafe { ftact_close(eng.0) };
}
