//! Tabletop scenes with a checkable answer (issue 15): the demo's frame and the training data
//! of the small trained policy come from this one generator (`ftact scene` writes it to disk for
//! `tools/train/`; `ftact demo` draws one).
//!
//! A scene is drawn from a seed: a textured table seen from above or at an angle, 2–5 blocks of
//! distinct colours (from [`COLORS`]) and sizes at random, non-overlapping positions, a gripper
//! marker at a random start, and lighting and noise variations. A task names one block (and, for
//! "next to", a second one); its instruction comes from templates with paraphrases, and its
//! ground truth is what the policy should output:
//!
//! - 5 waypoints, the single-arm columns of DESIGN §1 (x = column, y = row, normalised to the
//!   frame, origin top-left): a path from the gripper to the target, evenly spaced along it;
//!   `pick` / `move to`: to the block's centre; `push left` / `push right`: to the block's side
//!   (3 waypoints), then 2 on past where the block should go; `next to`: to the block (2), then to
//!   beside the other block (3);
//! - an action chunk [horizon, action_dim] that follows the same path at constant speed:
//!   channels 0, 1 the end effector's velocity in frame units per chunk (its displacement per
//!   control step times the horizon, so values are O(1) whatever the horizon, as a diffusion model
//!   wants them, and the mean of a channel over the chunk is the path's extent), channel 2 the
//!   height's velocity in the same units (down 0.1 before a grasp or a place, up after), channel 3
//!   the gripper (1 open, 0 closed); any further channels are 0, and a chunk with fewer channels
//!   keeps the first ones.
//!
//! Coordinates: everything is placed on the table plane, (u, v) in [0, 1]², u to the right and v
//! towards the camera. The view maps it to the frame: row y = top + (1 − top)·v, column
//! x = 0.5 + (u − 0.5)·(1 − tilt·(1 − v)) (the far edge narrower: the table seen at an angle;
//! tilt = 0 and top = 0 is the view from above). The waypoints are that map of the table-plane
//! path, so they are where the drawn objects are, at any frame size (the frame is drawn by
//! inverting the map per pixel). Floats: the same seed draws the same frame on one platform;
//! `sin`/`cos` of the libm may differ by an ulp elsewhere.

use std::fmt::Write as _;

/// The named block colours (sRGB): at least 6, as the issue asks; a scene uses distinct ones.
pub const COLORS: [(&str, [u8; 3]); 8] = [
    ("red", [205, 35, 35]),
    ("green", [40, 165, 65]),
    ("blue", [40, 75, 215]),
    ("yellow", [235, 205, 40]),
    ("orange", [240, 130, 25]),
    ("purple", [130, 55, 175]),
    ("white", [240, 240, 235]),
    ("black", [30, 30, 35]),
];

/// Waypoints per task (DESIGN's K = `plan.spatial_tokens` of the trained model).
pub const WAYPOINTS: usize = 5;

/// The largest frame side [`render`] draws (the engine's own frame limit is 1920×1080).
pub const MAX_SIDE: usize = 4096;

/// One block on the table: a square of side `size` (in units of the table's width), turned by
/// `angle` radians about its centre.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Block {
    pub color: usize, // index into COLORS
    pub u: f32,
    pub v: f32,
    pub size: f32,
    pub angle: f32,
}

/// How the table is seen and lit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct View {
    /// 0: from above; up to 0.35: the far edge that much narrower.
    pub tilt: f32,
    /// the frame row (normalised) of the table's far edge; above it the wall.
    pub top: f32,
    /// light: brightness gain and its gradient across the frame (x, y)
    pub gain: f32,
    pub grad: [f32; 2],
    /// per-pixel noise amplitude (0..=255 units)
    pub noise: f32,
    /// table and wall base colours
    pub table: [f32; 3],
    pub wall: [f32; 3],
    /// table texture: grain frequency and contrast
    pub grain: f32,
    pub contrast: f32,
}

/// A drawn scene.
#[derive(Clone, Debug, PartialEq)]
pub struct Scene {
    pub seed: u64,
    pub view: View,
    pub blocks: Vec<Block>,
    /// the gripper marker's start, table plane
    pub gripper: [f32; 2],
}

/// What the instruction asks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    Pick,
    MoveTo,
    PushLeft,
    PushRight,
    /// put `target` next to `other`
    NextTo,
}

impl Kind {
    /// Every kind, in the order `Scene::task` draws them.
    pub const ALL: [Kind; 5] = [Kind::Pick, Kind::MoveTo, Kind::PushLeft, Kind::PushRight, Kind::NextTo];

    /// Its name in `scenes.jsonl` and `ftact eval`'s report.
    pub fn name(self) -> &'static str {
        match self {
            Kind::Pick => "pick",
            Kind::MoveTo => "move_to",
            Kind::PushLeft => "push_left",
            Kind::PushRight => "push_right",
            Kind::NextTo => "next_to",
        }
    }
}

/// A task on a scene: the kind, the block it names (index into `Scene::blocks`), the second
/// block of `NextTo`, and its instruction text.
#[derive(Clone, Debug, PartialEq)]
pub struct Task {
    pub kind: Kind,
    pub target: usize,
    pub other: Option<usize>,
    pub instruction: String,
}

/// splitmix64: small, fast, and the same sequence everywhere.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// uniform in [lo, hi)
    fn f(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * ((self.next() >> 40) as f32 / (1u64 << 24) as f32)
    }
    /// uniform in 0..n (n >= 1)
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

/// The table's aspect: one unit of v is this many units of u on the table (a 4:3 table), so
/// squares look square from above in a 4:3 frame whatever size it is drawn at.
const ASPECT: f32 = 4.0 / 3.0;

impl Scene {
    /// The scene of `seed`.
    pub fn generate(seed: u64) -> Scene {
        let mut r = Rng(seed ^ 0x5CE4_E000_0000_0001);
        let above = r.below(3) == 0;
        let view = View {
            tilt: if above { 0.0 } else { r.f(0.1, 0.35) },
            top: if above { 0.0 } else { r.f(0.08, 0.3) },
            gain: r.f(0.75, 1.2),
            grad: [r.f(-0.25, 0.25), r.f(-0.25, 0.25)],
            noise: r.f(0.0, 10.0),
            table: [r.f(120.0, 185.0), r.f(85.0, 140.0), r.f(50.0, 100.0)],
            wall: [r.f(150.0, 220.0), r.f(150.0, 220.0), r.f(150.0, 225.0)],
            grain: r.f(6.0, 30.0),
            contrast: r.f(0.03, 0.12),
        };
        let n = 2 + r.below(4);
        // distinct colours: a partial Fisher-Yates shuffle of the palette
        let mut pal: Vec<usize> = (0..COLORS.len()).collect();
        for i in 0..n {
            let j = i + r.below(pal.len() - i);
            pal.swap(i, j);
        }
        let mut blocks: Vec<Block> = Vec::with_capacity(n);
        let gripper = [r.f(0.1, 0.9), r.f(0.15, 0.9)];
        let mut tries = 0;
        while blocks.len() < n && tries < 10_000 {
            tries += 1;
            let size = r.f(0.07, 0.13);
            let b = Block { color: pal[blocks.len()], u: r.f(0.12, 0.88), v: r.f(0.15, 0.85), size, angle: r.f(-0.6, 0.6) };
            // apart from every other block and from the gripper by the sum of their radii + a gap
            let far = |u: f32, v: f32, rad: f32| {
                let (du, dv) = (b.u - u, (b.v - v) / ASPECT);
                (du * du + dv * dv).sqrt() > b.size * 0.75 + rad + 0.04
            };
            if blocks.iter().all(|o| far(o.u, o.v, o.size * 0.75)) && far(gripper[0], gripper[1], 0.05) {
                blocks.push(b);
            }
        }
        Scene { seed, view, blocks, gripper }
    }

    /// The frame position (normalised x, y) of the table point (u, v).
    pub fn project(&self, p: [f32; 2]) -> [f32; 2] {
        let t = &self.view;
        [0.5 + (p[0] - 0.5) * (1.0 - t.tilt * (1.0 - p[1])), t.top + (1.0 - t.top) * p[1]]
    }

    /// The table point under the frame position (x, y); None above the table's far edge.
    fn unproject(&self, x: f32, y: f32) -> Option<[f32; 2]> {
        let t = &self.view;
        if y < t.top {
            return None;
        }
        let v = (y - t.top) / (1.0 - t.top);
        Some([0.5 + (x - 0.5) / (1.0 - t.tilt * (1.0 - v)), v])
    }

    /// The block names as the instructions say them ("the red block").
    pub fn color_name(&self, block: usize) -> &'static str {
        COLORS[self.blocks[block].color].0
    }

    /// A task drawn from `seed` (independent of the scene's own draws): a kind the scene allows
    /// (a push keeps the block on the table, "next to" needs two blocks and room beside the
    /// second), a block, and one of the kind's paraphrases. None only for a scene without blocks.
    pub fn task(&self, seed: u64) -> Option<Task> {
        let mut r = Rng(seed ^ 0x7A5C_0000_0000_0002);
        if self.blocks.is_empty() {
            return None;
        }
        loop {
            let kind = Kind::ALL[r.below(Kind::ALL.len())];
            if kind == Kind::NextTo && self.blocks.len() < 2 {
                continue;
            }
            let target = r.below(self.blocks.len());
            let other = (kind == Kind::NextTo).then(|| (target + 1 + r.below(self.blocks.len() - 1)) % self.blocks.len());
            let task = Task { kind, target, other, instruction: String::new() };
            if self.path(&task).is_none() {
                continue;
            }
            let c = self.color_name(target);
            let instruction = match kind {
                Kind::Pick => ["pick up the {c} block", "grab the {c} block", "pick the {c} cube up", "lift the {c} block"][r.below(4)],
                Kind::MoveTo => ["move to the {c} cube", "go to the {c} block", "reach for the {c} block", "move the gripper to the {c} cube"][r.below(4)],
                Kind::PushLeft => ["push the {c} block to the left", "slide the {c} cube left", "push the {c} cube leftwards"][r.below(3)],
                Kind::PushRight => ["push the {c} block to the right", "slide the {c} cube right", "push the {c} cube rightwards"][r.below(3)],
                Kind::NextTo => {
                    ["put the {c} block next to the {o} one", "place the {c} cube beside the {o} block", "move the {c} block next to the {o} block"][r.below(3)]
                }
            };
            let o = other.map_or("", |o| self.color_name(o));
            return Some(Task { instruction: instruction.replace("{c}", c).replace("{o}", o), ..task });
        }
    }

    /// The task an instruction text names on this scene, if it names a block of it: the kind from
    /// its words ("push" with "left"/"right", "next to"/"beside", "pick"/"grab"/"lift", else a
    /// move), the blocks from the colour names in the order they appear.
    pub fn parse(&self, text: &str) -> Option<Task> {
        let t = text.to_lowercase();
        let mut named: Vec<(usize, usize)> = Vec::new(); // (position in text, block)
        for (b, blk) in self.blocks.iter().enumerate() {
            if let Some(p) = find_word(&t, COLORS[blk.color].0) {
                named.push((p, b));
            }
        }
        named.sort();
        let (&(_, target), other) = (named.first()?, named.get(1).map(|x| x.1));
        let has = |w: &str| find_word(&t, w).is_some();
        let kind = if has("push") || has("slide") {
            if has("left") || has("leftwards") {
                Kind::PushLeft
            } else {
                Kind::PushRight
            }
        } else if (t.contains("next to") || has("beside")) && other.is_some() {
            Kind::NextTo
        } else if has("pick") || has("grab") || has("lift") {
            Kind::Pick
        } else {
            Kind::MoveTo
        };
        let task = Task { kind, target, other: if kind == Kind::NextTo { other } else { None }, instruction: text.to_string() };
        self.path(&task).map(|_| task)
    }

    /// The task's path on the table plane: the 5 waypoints and, per waypoint, the gripper
    /// channel and whether the gripper is lowered there. None if the task does not fit the scene
    /// (a push or a place that would leave the table).
    fn path(&self, task: &Task) -> Option<[([f32; 2], f32, bool); WAYPOINTS]> {
        let b = self.blocks.get(task.target)?;
        let g = self.gripper;
        let lerp = |a: [f32; 2], c: [f32; 2], f: f32| [a[0] + (c[0] - a[0]) * f, a[1] + (c[1] - a[1]) * f];
        let inside = |p: [f32; 2]| (0.03..=0.97).contains(&p[0]) && (0.03..=0.97).contains(&p[1]);
        let c = [b.u, b.v];
        let out = match task.kind {
            Kind::Pick => core::array::from_fn(|i| (lerp(g, c, (i + 1) as f32 / 5.0), if i == 4 { 0.0 } else { 1.0 }, i == 4)),
            Kind::MoveTo => core::array::from_fn(|i| (lerp(g, c, (i + 1) as f32 / 5.0), 1.0, false)),
            Kind::PushLeft | Kind::PushRight => {
                let s = if task.kind == Kind::PushLeft { 1.0 } else { -1.0 };
                // behind the block's far side from the push, then on by twice its size
                let start = [b.u + s * (b.size * 0.75 + 0.03), b.v];
                let end = [start[0] - s * (2.0 * b.size + 0.1), b.v];
                let block_end = [b.u - s * (2.0 * b.size + 0.1), b.v];
                if !inside(start) || !inside(block_end) {
                    return None;
                }
                core::array::from_fn(|i| {
                    if i < 3 {
                        (lerp(g, start, (i + 1) as f32 / 3.0), 0.0, i == 2)
                    } else {
                        (lerp(start, end, (i - 2) as f32 / 2.0), 0.0, true)
                    }
                })
            }
            Kind::NextTo => {
                let o = self.blocks.get(task.other?)?;
                // beside the other block, on the side nearer the target, else the other side
                let gap = (o.size + b.size) * 0.75 + 0.03;
                let side = if b.u < o.u { -1.0 } else { 1.0 };
                let spot = [[o.u + side * gap, o.v], [o.u - side * gap, o.v]].into_iter().find(|p| inside(*p))?;
                core::array::from_fn(|i| {
                    if i < 2 {
                        (lerp(g, c, (i + 1) as f32 / 2.0), if i == 1 { 0.0 } else { 1.0 }, i == 1)
                    } else {
                        (lerp(c, spot, (i - 1) as f32 / 3.0), if i == 4 { 1.0 } else { 0.0 }, i == 4)
                    }
                })
            }
        };
        Some(out)
    }

    /// The ground-truth waypoints of `task`: f32 [5, 2] (x, y normalised, origin top-left).
    /// None if the task does not fit the scene.
    pub fn waypoints(&self, task: &Task) -> Option<[[f32; 2]; WAYPOINTS]> {
        let p = self.path(task)?;
        Some(core::array::from_fn(|i| self.project(p[i].0)))
    }

    /// Whether the frame point `p` (x, y normalised) lies on the target block's footprint placed
    /// where `task` ends: the block's square (its side and angle) centred on the table point of
    /// the last ground-truth waypoint (the block itself for pick and move, its new place for
    /// "next to", the pushing gripper's end for a push). `ftact eval`'s success. None if the task
    /// does not fit the scene.
    pub fn on_target(&self, task: &Task, p: [f32; 2]) -> Option<bool> {
        let end = self.path(task)?[WAYPOINTS - 1].0;
        let b = self.blocks.get(task.target)?;
        let placed = Block { u: end[0], v: end[1], ..*b };
        let Some([u, v]) = self.unproject(p[0], p[1]) else { return Some(false) };
        let (si, co) = b.angle.sin_cos();
        Some(in_square(&placed, co, si, u, v, 1.0))
    }

    /// The ground-truth action chunk of `task`: f32 [horizon, action_dim] (module header): the
    /// frame path gripper → waypoints walked at constant speed over the horizon.
    pub fn actions(&self, task: &Task, horizon: usize, action_dim: usize) -> Option<Vec<f32>> {
        let p = self.path(task)?;
        let pts: Vec<[f32; 2]> = std::iter::once(self.project(self.gripper)).chain(p.iter().map(|w| self.project(w.0))).collect();
        let len: Vec<f32> = pts.windows(2).map(|s| ((s[1][0] - s[0][0]).powi(2) + (s[1][1] - s[0][1]).powi(2)).sqrt()).collect();
        let total: f32 = len.iter().sum::<f32>().max(1e-9);
        // position, gripper and height after walking the fraction f of the path
        let end = (pts[pts.len() - 1], p[WAYPOINTS - 1].1, if p[WAYPOINTS - 1].2 { -0.1 } else { 0.0 });
        let at = |f: f32| -> ([f32; 2], f32, f32) {
            // the end exactly (the walk below may stop an ulp short of it)
            if f >= 1.0 {
                return end;
            }
            let mut d = f * total;
            for (i, &l) in len.iter().enumerate() {
                if d <= l || i == len.len() - 1 {
                    let q = if l > 0.0 { (d / l).clamp(0.0, 1.0) } else { 1.0 };
                    let (a, b) = (pts[i], pts[i + 1]);
                    // the gripper state of the segment's end applies once it is reached; the
                    // height is down near a waypoint marked lowered
                    let grip = if q >= 1.0 {
                        p[i].1
                    } else if i == 0 {
                        1.0
                    } else {
                        p[i - 1].1
                    };
                    let low = match (i > 0 && p[i - 1].2, p[i].2) {
                        (true, true) => 1.0,
                        (false, true) => q,
                        (true, false) => 1.0 - q,
                        (false, false) => 0.0,
                    };
                    return ([a[0] + (b[0] - a[0]) * q, a[1] + (b[1] - a[1]) * q], grip, -0.1 * low);
                }
                d -= l;
            }
            end
        };
        let mut out = vec![0f32; horizon.checked_mul(action_dim)?];
        let mut prev = at(0.0);
        for s in 0..horizon {
            let cur = at((s + 1) as f32 / horizon as f32);
            let row = &mut out[s * action_dim..(s + 1) * action_dim];
            let hz = horizon as f32;
            let vals = [(cur.0[0] - prev.0[0]) * hz, (cur.0[1] - prev.0[1]) * hz, (cur.2 - prev.2) * hz, cur.1];
            for (o, v) in row.iter_mut().zip(vals) {
                *o = v;
            }
            prev = cur;
        }
        Some(out)
    }

    /// The scene as an RGB8 frame of `width` × `height` (each 1..=[`MAX_SIDE`]), rows packed.
    pub fn render(&self, width: usize, height: usize) -> Option<Vec<u8>> {
        if !(1..=MAX_SIDE).contains(&width) || !(1..=MAX_SIDE).contains(&height) {
            return None;
        }
        let v = &self.view;
        let mut data = vec![0u8; width * height * 3];
        // the blocks' corners' frames: (cos, sin) per block
        let rot: Vec<(f32, f32)> = self.blocks.iter().map(|b| (b.angle.cos(), b.angle.sin())).collect();
        let (gu, gv) = (self.gripper[0], self.gripper[1]);
        for py in 0..height {
            for px in 0..width {
                let (x, y) = ((px as f32 + 0.5) / width as f32, (py as f32 + 0.5) / height as f32);
                let light = v.gain * (1.0 + v.grad[0] * (x - 0.5) + v.grad[1] * (y - 0.5));
                let mut c = match self.unproject(x, y) {
                    None => [v.wall[0], v.wall[1], v.wall[2]].map(|w| w * (0.85 + 0.15 * y / v.top.max(1e-3))),
                    // beside the table's narrowed far part: the floor
                    Some([u, _]) if !(0.0..=1.0).contains(&u) => v.wall.map(|w| w * 0.7),
                    Some([u, tv]) => {
                        // wood-like grain: stripes along u bent by low-frequency noise
                        let bend = value_noise(self.seed, u * 3.0, tv * 3.0) * 2.0;
                        let stripe = ((tv * v.grain + bend) * std::f32::consts::TAU).sin();
                        let fine = value_noise(self.seed ^ 1, u * 40.0, tv * 40.0) - 0.5;
                        let k = 1.0 + v.contrast * (stripe + fine);
                        let mut c = v.table.map(|t| t * k);
                        // shadows first (offset away from the light), then the blocks
                        for (b, &(co, si)) in self.blocks.iter().zip(&rot) {
                            if in_square(b, co, si, u - 0.012, tv - 0.016, 1.05) {
                                c = c.map(|t| t * 0.55);
                            }
                        }
                        for (b, &(co, si)) in self.blocks.iter().zip(&rot) {
                            if in_square(b, co, si, u, tv, 1.0) {
                                let col = COLORS[b.color].1.map(|q| q as f32);
                                let edge = !in_square(b, co, si, u, tv, 0.86);
                                c = col.map(|q| if edge { q * 0.72 } else { q });
                            }
                        }
                        // the gripper marker: a dark ring with a light centre, over everything
                        let (du, dv) = (u - gu, (tv - gv) / ASPECT);
                        let d = (du * du + dv * dv).sqrt();
                        if d < 0.032 {
                            c = if d > 0.022 {
                                [40.0, 40.0, 45.0]
                            } else if d > 0.01 {
                                [215.0, 215.0, 220.0]
                            } else {
                                [40.0, 40.0, 45.0]
                            };
                        }
                        c
                    }
                };
                let n = (hash(self.seed ^ 2, px as u32, py as u32) as f32 / u32::MAX as f32 - 0.5) * 2.0 * v.noise;
                c = c.map(|q| q * light + n);
                let o = (py * width + px) * 3;
                for (d, q) in data[o..o + 3].iter_mut().zip(c) {
                    *d = q.round().clamp(0.0, 255.0) as u8;
                }
            }
        }
        Some(data)
    }
}

/// Is the table point (u, v) inside block `b` scaled by `s` about its centre? (cos, sin) of its
/// angle; v is scaled by the table's aspect so the square is square on the table.
fn in_square(b: &Block, co: f32, si: f32, u: f32, v: f32, s: f32) -> bool {
    let (du, dv) = (u - b.u, (v - b.v) / ASPECT);
    let (a, c) = (co * du + si * dv, -si * du + co * dv);
    let h = b.size * 0.5 * s;
    a.abs() <= h && c.abs() <= h
}

/// An integer hash of (x, y) under `seed` (the noise of the frame and the texture).
fn hash(seed: u64, x: u32, y: u32) -> u32 {
    let mut h = seed ^ ((x as u64) << 32 | y as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    h ^= h >> 33;
    h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    h ^= h >> 33;
    h = h.wrapping_mul(0xC4CE_B9FE_1A85_EC53);
    (h ^ (h >> 33)) as u32
}

/// Smooth value noise in [0, 1]: the hash on the integer lattice, bilinear with a smoothstep.
fn value_noise(seed: u64, x: f32, y: f32) -> f32 {
    let (xi, yi) = (x.floor(), y.floor());
    let (fx, fy) = (x - xi, y - yi);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let g = |dx: i32, dy: i32| hash(seed, (xi as i32 + dx) as u32, (yi as i32 + dy) as u32) as f32 / u32::MAX as f32;
    let top = g(0, 0) + (g(1, 0) - g(0, 0)) * sx;
    let bot = g(0, 1) + (g(1, 1) - g(0, 1)) * sx;
    top + (bot - top) * sy
}

/// The byte position of `w` in `t` as a whole word (letters on neither side), if there.
fn find_word(t: &str, w: &str) -> Option<usize> {
    let b = t.as_bytes();
    let mut from = 0;
    while let Some(p) = t[from..].find(w) {
        let (s, e) = (from + p, from + p + w.len());
        let before = s == 0 || !b[s - 1].is_ascii_alphabetic();
        let after = e == b.len() || !b[e].is_ascii_alphabetic();
        if before && after {
            return Some(s);
        }
        from = e;
    }
    None
}

/// One scene and task as a JSON object (one line of `ftact scene`'s `scenes.jsonl`): seed,
/// frame file, instruction, kind, target and other colour, waypoints [5][2], the blocks' frame
/// positions and sizes (the side in units of the table's width, [`Block::size`]), and the
/// actions [horizon][action_dim].
pub fn json_line(scene: &Scene, task: &Task, frame: &str, horizon: usize, action_dim: usize) -> Option<String> {
    let wp = scene.waypoints(task)?;
    let act = scene.actions(task, horizon, action_dim)?;
    let kind = task.kind.name();
    let mut s = String::new();
    let f = |v: f32| if v.is_finite() { format!("{v}") } else { "0".into() };
    let _ = write!(
        s,
        "{{\"seed\":{},\"frame\":{},\"instruction\":{},\"kind\":\"{kind}\",\"target\":\"{}\",",
        scene.seed,
        json_str(frame),
        json_str(&task.instruction),
        scene.color_name(task.target)
    );
    let _ = write!(s, "\"other\":{},", task.other.map_or("null".to_string(), |o| format!("\"{}\"", scene.color_name(o))));
    let pts = |v: &[[f32; 2]]| v.iter().map(|p| format!("[{},{}]", f(p[0]), f(p[1]))).collect::<Vec<_>>().join(",");
    let _ = write!(s, "\"waypoints\":[{}],", pts(&wp));
    let blocks: Vec<String> = scene
        .blocks
        .iter()
        .map(|b| {
            let p = scene.project([b.u, b.v]);
            format!("{{\"color\":\"{}\",\"xy\":[{},{}],\"size\":{}}}", COLORS[b.color].0, f(p[0]), f(p[1]), f(b.size))
        })
        .collect();
    let g = scene.project(scene.gripper);
    let _ = write!(s, "\"gripper\":[{},{}],\"blocks\":[{}],", f(g[0]), f(g[1]), blocks.join(","));
    let rows: Vec<String> = act.chunks(action_dim.max(1)).map(|r| format!("[{}]", r.iter().map(|&v| f(v)).collect::<Vec<_>>().join(","))).collect();
    let _ = write!(s, "\"actions\":[{}]}}", rows.join(","));
    Some(s)
}

fn json_str(s: &str) -> String {
    let mut o = String::from("\"");
    for ch in s.chars() {
        match ch {
            '"' => o.push_str("\\\""),
            '\\' => o.push_str("\\\\"),
            c if (c as u32) < 0x20 => {
                let _ = write!(o, "\\u{:04x}", c as u32);
            }
            c => o.push(c),
        }
    }
    o.push('"');
    o
}
