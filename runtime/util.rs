//! Small helpers shared by tests, `flashvla check` and the benches: a deterministic RNG for inputs,
//! and error metrics for comparing a kernel against its CPU twin.

/// SplitMix64: a tiny deterministic generator for test and bench inputs (not for the model's noise,
/// which comes from the Philox kernel and its twin).
#[derive(Clone, Debug)]
pub struct SplitMix(u64);

impl SplitMix {
    pub fn new(seed: u64) -> Self {
        SplitMix(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        let u = (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        lo + (hi - lo) * u
    }
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
    pub fn vec(&mut self, n: usize, scale: f32) -> Vec<f32> {
        (0..n).map(|_| self.uniform(-scale, scale)).collect()
    }
}

/// Max absolute error, max relative error (|a−b| / max(|b|, atol)) and whether every element is
/// within `atol + rtol·|b|`. `b` is the reference.
#[derive(Clone, Copy, Debug, Default)]
pub struct Compare {
    pub max_abs: f32,
    pub max_rel: f32,
    pub pass: bool,
    pub worst_index: usize,
}

pub fn compare(got: &[f32], want: &[f32], atol: f32, rtol: f32) -> Compare {
    let mut c = Compare {
        pass: got.len() == want.len(),
        ..Default::default()
    };
    for (i, (&a, &b)) in got.iter().zip(want).enumerate() {
        let d = (a - b).abs();
        let ok = d <= atol + rtol * b.abs();
        if !ok || d.is_nan() {
            if c.pass {
                c.worst_index = i;
            }
            c.pass = false;
        }
        if d > c.max_abs || d.is_nan() {
            c.max_abs = if d.is_nan() { f32::INFINITY } else { d };
        }
        // Relative to the reference, floored at atol so near-zero elements do not dominate.
        let r = d / b.abs().max(atol).max(f32::MIN_POSITIVE);
        if r > c.max_rel {
            c.max_rel = r;
        }
    }
    c
}

/// Panics with a readable report when `got` and `want` differ beyond `atol + rtol·|want|`.
#[track_caller]
pub fn assert_close(what: &str, got: &[f32], want: &[f32], atol: f32, rtol: f32) {
    assert_eq!(got.len(), want.len(), "{what}: length mismatch");
    let c = compare(got, want, atol, rtol);
    if !c.pass {
        let i = c.worst_index;
        panic!(
            "{what}: mismatch (atol {atol:e}, rtol {rtol:e}): first failure at index {i}: got {} want {}; max abs err {:e}, max rel err {:e}",
            got[i], want[i], c.max_abs, c.max_rel
        );
    }
}
