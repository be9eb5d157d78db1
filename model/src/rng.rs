//! The seeded generator of DESIGN §1.4: SplitMix64(seed) fills a xoshiro256** state; uniforms are
//! `(next() >> 11) · 2⁻⁵³`; normals come in Box–Muller pairs from u1 = 1 − u (first draw) and u2,
//! computed in f64 and rounded to f32. Identical bits on every platform and thread count.

pub struct SplitMix64(pub u64);

// `next` is the generators' own name for a draw (DESIGN §1.4); they are not iterators.
#[allow(clippy::should_implement_trait)]
impl SplitMix64 {
    pub fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
}

pub struct Xoshiro256 {
    s: [u64; 4],
}

#[allow(clippy::should_implement_trait)]
impl Xoshiro256 {
    pub fn seeded(seed: u64) -> Xoshiro256 {
        let mut sm = SplitMix64(seed);
        Xoshiro256 { s: [sm.next(), sm.next(), sm.next(), sm.next()] }
    }

    /// xoshiro256**
    pub fn next(&mut self) -> u64 {
        let s = &mut self.s;
        let result = s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Fills `out` with standard normals, z0 then z1 of each pair; an odd count drops the last z1.
    pub fn normals(&mut self, out: &mut [f32]) {
        let mut i = 0;
        while i < out.len() {
            let u1 = 1.0 - self.uniform();
            let u2 = self.uniform();
            let r = (-2.0 * u1.ln()).sqrt();
            let a = 2.0 * std::f64::consts::PI * u2;
            out[i] = (r * a.cos()) as f32;
            if i + 1 < out.len() {
                out[i + 1] = (r * a.sin()) as f32;
            }
            i += 2;
        }
    }
}
