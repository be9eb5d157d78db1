//! The scene generator (offline/src/scene.rs) against what its header promises, checked by
//! program on many seeds: the drawn frame has the named block where the ground truth says, the
//! instruction names it and reads back as the same task, the waypoints and the action chunk
//! follow the path, and the same seed draws the same bytes.

use ftact_offline::scene::{json_line, Kind, Scene, COLORS, WAYPOINTS};

const SEEDS: u64 = 250;

/// The palette colour nearest to pixel (x, y) of an RGB8 frame, after dividing out the scene's
/// light at that point (gain and gradient; the noise stays).
fn color_at(sc: &Scene, rgb: &[u8], w: usize, h: usize, p: [f32; 2]) -> &'static str {
    let (px, py) = (((p[0] * w as f32) as usize).min(w - 1), ((p[1] * h as f32) as usize).min(h - 1));
    let (x, y) = ((px as f32 + 0.5) / w as f32, (py as f32 + 0.5) / h as f32);
    let v = &sc.view;
    let light = v.gain * (1.0 + v.grad[0] * (x - 0.5) + v.grad[1] * (y - 0.5));
    let o = (py * w + px) * 3;
    let c: Vec<f32> = rgb[o..o + 3].iter().map(|&q| q as f32 / light).collect();
    let d = |k: &[u8; 3]| k.iter().zip(&c).map(|(&a, &b)| (a as f32 - b).powi(2)).sum::<f32>();
    COLORS.iter().min_by(|a, b| d(&a.1).total_cmp(&d(&b.1))).map(|c| c.0).unwrap()
}

#[test]
fn scenes_are_what_their_ground_truth_says() {
    let mut kinds = [0usize; 5];
    for seed in 0..SEEDS {
        let sc = Scene::generate(seed);
        assert!((2..=5).contains(&sc.blocks.len()), "seed {seed}: {} blocks", sc.blocks.len());
        let mut cols: Vec<usize> = sc.blocks.iter().map(|b| b.color).collect();
        cols.sort();
        cols.dedup();
        assert_eq!(cols.len(), sc.blocks.len(), "seed {seed}: colours repeat");
        let task = sc.task(seed).expect("a scene with blocks has a task");
        kinds[task.kind as usize] += 1;
        let target = sc.color_name(task.target);
        assert!(task.instruction.contains(target), "seed {seed}: {:?} does not name {target}", task.instruction);
        if let Some(o) = task.other {
            assert!(task.instruction.contains(sc.color_name(o)), "seed {seed}: {:?}", task.instruction);
        }
        // the instruction reads back as the same task
        let back = sc.parse(&task.instruction).unwrap_or_else(|| panic!("seed {seed}: {:?} does not parse", task.instruction));
        assert_eq!((back.kind, back.target, back.other), (task.kind, task.target, task.other), "seed {seed}: {:?}", task.instruction);

        let wp = sc.waypoints(&task).unwrap();
        assert!(wp.iter().flatten().all(|v| (0.0..=1.0).contains(v)), "seed {seed}: {wp:?}");
        let centre = sc.project([sc.blocks[task.target].u, sc.blocks[task.target].v]);
        let near = |a: [f32; 2], b: [f32; 2]| (a[0] - b[0]).abs() < 1e-5 && (a[1] - b[1]).abs() < 1e-5;
        match task.kind {
            Kind::Pick | Kind::MoveTo => assert!(near(wp[WAYPOINTS - 1], centre), "seed {seed}: ends at {:?}, block at {centre:?}", wp[4]),
            Kind::PushLeft => assert!(wp[2][0] > centre[0] && wp[4][0] < centre[0], "seed {seed}: push left {wp:?} block {centre:?}"),
            Kind::PushRight => assert!(wp[2][0] < centre[0] && wp[4][0] > centre[0], "seed {seed}: push right {wp:?} block {centre:?}"),
            Kind::NextTo => {
                assert!(near(wp[1], centre), "seed {seed}: picks at {:?}, block at {centre:?}", wp[1]);
                let o = &sc.blocks[task.other.unwrap()];
                let oc = sc.project([o.u, o.v]);
                assert!((wp[4][1] - oc[1]).abs() < 1e-5 && (wp[4][0] - oc[0]).abs() > 0.03, "seed {seed}: places at {:?}, other at {oc:?}", wp[4]);
            }
        }

        // the frame shows the named block at its centre, at the demo's size and the model's
        for (w, h) in [(640, 480), (224, 224)] {
            let rgb = sc.render(w, h).unwrap();
            assert_eq!(rgb.len(), w * h * 3);
            for (b, blk) in sc.blocks.iter().enumerate() {
                let got = color_at(&sc, &rgb, w, h, sc.project([blk.u, blk.v]));
                assert_eq!(got, sc.color_name(b), "seed {seed} {w}x{h}: block {b} centre");
            }
        }

        // the action chunk walks the path: its displacements sum to it, the gripper ends as the
        // task leaves it, extra channels stay 0
        let (hz, ad) = (16, 14);
        let act = sc.actions(&task, hz, ad).unwrap();
        assert_eq!(act.len(), hz * ad);
        let g = sc.project(sc.gripper);
        // velocities in frame units per chunk: their mean over the chunk is the path's extent
        let sum = |c: usize| (0..hz).map(|s| act[s * ad + c]).sum::<f32>() / hz as f32;
        assert!((sum(0) - (wp[4][0] - g[0])).abs() < 1e-4 && (sum(1) - (wp[4][1] - g[1])).abs() < 1e-4, "seed {seed}: {} {}", sum(0), sum(1));
        // the height: unchanged for a move, down by 0.1 at the end of the others (a grasp, a
        // push along the table, a place)
        let dz = if task.kind == Kind::MoveTo { 0.0 } else { -0.1 };
        assert!((sum(2) - dz).abs() < 1e-5, "seed {seed}: {:?} height {}", task.kind, sum(2));
        let last_grip = act[(hz - 1) * ad + 3];
        let want = match task.kind {
            Kind::Pick | Kind::PushLeft | Kind::PushRight => 0.0,
            Kind::MoveTo | Kind::NextTo => 1.0,
        };
        assert_eq!(last_grip, want, "seed {seed}: {:?} ends with gripper {last_grip}", task.kind);
        assert!((0..hz).all(|s| act[s * ad + 4..(s + 1) * ad].iter().all(|&v| v == 0.0)));
        // fewer channels keep the first ones
        let short = sc.actions(&task, hz, 2).unwrap();
        assert!((0..hz).all(|s| short[s * 2..s * 2 + 2] == act[s * ad..s * ad + 2]));

        // the JSON line is JSON with the shapes it says
        let line = json_line(&sc, &task, "f.png", hz, ad).unwrap();
        let v: serde_json::Value = serde_json::from_str(&line).unwrap_or_else(|e| panic!("seed {seed}: {e}: {line}"));
        assert_eq!(v["instruction"], task.instruction.as_str());
        assert_eq!(v["waypoints"].as_array().unwrap().len(), WAYPOINTS);
        assert_eq!(v["actions"].as_array().unwrap().len(), hz);
        assert_eq!(v["actions"][0].as_array().unwrap().len(), ad);
        assert_eq!(v["blocks"].as_array().unwrap().len(), sc.blocks.len());
        for (j, b) in v["blocks"].as_array().unwrap().iter().zip(&sc.blocks) {
            assert_eq!(j["size"].as_f64().unwrap() as f32, b.size, "seed {seed}");
            assert_eq!(j["color"], COLORS[b.color].0, "seed {seed}");
        }
    }
    // every kind is drawn, none rarely
    assert!(kinds.iter().all(|&k| k as u64 > SEEDS / 20), "task kinds over {SEEDS} seeds: {kinds:?}");
}

#[test]
fn the_same_seed_draws_the_same_frame() {
    for seed in [0u64, 1, 77, u64::MAX] {
        let (a, b) = (Scene::generate(seed), Scene::generate(seed));
        assert_eq!(a, b);
        assert_eq!(a.task(seed), b.task(seed));
        assert_eq!(a.render(320, 240), b.render(320, 240));
        assert_ne!(a.render(320, 240), Scene::generate(seed ^ 1).render(320, 240), "seed {seed}");
    }
    let sc = Scene::generate(3);
    assert!(sc.render(0, 10).is_none() && sc.render(10, 0).is_none() && sc.render(4097, 10).is_none());
    assert!(sc.render(1, 1).is_some());
}

#[test]
fn instructions_name_blocks_of_the_scene_or_nothing() {
    let sc = Scene::generate(5);
    let absent = COLORS.iter().map(|c| c.0).find(|n| sc.blocks.iter().all(|b| COLORS[b.color].0 != *n)).unwrap();
    assert!(sc.parse(&format!("pick up the {absent} block")).is_none());
    assert!(sc.parse("do something").is_none());
    let c = sc.color_name(0);
    let t = sc.parse(&format!("Please PICK UP the {} block", c.to_uppercase())).unwrap();
    assert_eq!((t.kind, t.target), (Kind::Pick, 0));
    // a colour inside another word is not a colour ("reddish", "bluest")
    assert!(sc.parse(&format!("pick up the {c}dish one")).is_none(), "{c}dish");
}

#[test]
fn on_target_is_the_block_footprint_where_the_task_ends() {
    for seed in 0..SEEDS {
        let sc = Scene::generate(seed);
        let task = sc.task(seed).unwrap();
        let end = sc.waypoints(&task).unwrap()[WAYPOINTS - 1];
        let b = &sc.blocks[task.target];
        // the end itself, and a point a third of the block's side from it, are on it
        assert_eq!(sc.on_target(&task, end), Some(true), "seed {seed}");
        let inside = [end[0] + b.size * 0.15 * (1.0 - sc.view.tilt), end[1]];
        assert_eq!(sc.on_target(&task, inside), Some(true), "seed {seed}: {inside:?} beside {end:?}");
        // a block's side away (in the frame's width units) is off it, in every direction
        for (dx, dy) in [(1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)] {
            let far = [end[0] + dx * b.size * 1.2, end[1] + dy * b.size * 1.2];
            assert_eq!(sc.on_target(&task, far), Some(false), "seed {seed}: {far:?} is {} from {end:?}", b.size * 1.2);
        }
        // above the table's far edge: off
        assert_eq!(sc.on_target(&task, [0.5, -0.1]), Some(false));
    }
}
