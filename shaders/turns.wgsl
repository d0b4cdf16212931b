
// Shared by the embed and flow families (appended to their source): sin and cos of an angle given
// in turns, to f32 rounding on any device. WGSL only promises an absolute error of 2^-11 for the
// built-in sin/cos, and the browsers' CPU adapter (SwiftShader) is that loose: ~5e-4 at the
// actions. The quarter turns come off exactly (turns·4 is exact, and so is the subtraction, by
// Sterbenz), and the rest, within ±π/4, goes through a Taylor series (truncation < 2e-9).
fn sincos_turns(turns: f32) -> vec2<f32> {
    let q = round(turns * 4.0);
    let x = 6.283185307179586 * (turns - 0.25 * q);
    let x2 = x * x;
    let s = x * (1.0 + x2 * (-1.0 / 6.0 + x2 * (1.0 / 120.0 + x2 * (-1.0 / 5040.0 + x2 * (1.0 / 362880.0)))));
    let c = 1.0 + x2 * (-0.5 + x2 * (1.0 / 24.0 + x2 * (-1.0 / 720.0 + x2 * (1.0 / 40320.0))));
    // sin/cos of x + q·π/2; q = −1 and −2 wrap to 3 and 2.
    switch (i32(q) & 3) {
        case 0: { return vec2<f32>(s, c); }
        case 1: { return vec2<f32>(c, -s); }
        case 2: { return vec2<f32>(-s, -c); }
        default: { return vec2<f32>(-c, s); }
    }
}
