//! Attention vs its CPU twin, on both of its paths (the fused flash-style kernel and the
//! GEMM-shaped passes, each forced whatever the adapter would pick): head dims 8..256, GQA/MQA,
//! every mask mode (chunk-causal, token-causal, bidirectional, tail block, cross-attention,
//! padding), prefix queries, and Q/K/V read out of packed QKV rows at offsets. Property tests
//! check the mask on the GPU outputs themselves: later blocks and masked tokens change nothing,
//! and rows with no visible key are exactly zero.

mod common;
use common::{gpu, gpu_with, F32_TOL};
use flashvla::kernels::attention::{
    attention, attention_ref, Attention, AttentionCpu, AttentionShape, SuffixKeys, View, ViewCpu,
    HEAD_DIMS,
};
use flashvla::util::{assert_close, SplitMix};
use flashvla::{Gpu, Tensor};
use std::sync::Arc;

fn shape(
    (n_heads, n_kv_heads, head_dim): (usize, usize, usize),
    (prefix_len, prefix_valid): (usize, usize),
    (suffix_len, suffix_valid): (usize, usize),
    (block_len, suffix_block_base): (usize, usize),
) -> AttentionShape {
    AttentionShape {
        n_heads,
        n_kv_heads,
        head_dim,
        prefix_len,
        prefix_valid,
        suffix_len,
        suffix_valid,
        block_len,
        suffix_block_base,
        prefix_tail_block1: false,
        suffix_head: 0,
        suffix_keys: SuffixKeys::UpToOwnBlock,
        queries_are_prefix: false,
        scale: 1.0 / (head_dim as f32).sqrt(),
    }
}

/// Token rows as a QKV projection writes them, `[PAD junk | Q | K | V]`, so every view has a
/// non-zero offset. The prefix rows' K/V are also given as separate cache tensors.
#[derive(Clone)]
struct Inputs {
    s: AttentionShape,
    /// Prefix K/V from the packed `prefix` rows (otherwise from `prefix_k`/`prefix_v`).
    packed_prefix: bool,
    prefix: Vec<f32>,
    suffix: Vec<f32>,
    prefix_k: Vec<f32>,
    prefix_v: Vec<f32>,
}

const PAD: usize = 4;

impl Inputs {
    fn new(s: AttentionShape, packed_prefix: bool, rng: &mut SplitMix) -> Inputs {
        let (w, kv) = (Self::width(&s), s.n_kv_heads * s.head_dim);
        Inputs {
            s,
            packed_prefix,
            prefix: rng.vec(s.prefix_len * w, 1.0),
            suffix: rng.vec(s.suffix_len * w, 1.0),
            prefix_k: rng.vec(s.prefix_len * kv, 1.0),
            prefix_v: rng.vec(s.prefix_len * kv, 1.0),
        }
    }
    fn width(s: &AttentionShape) -> usize {
        PAD + (s.n_heads + 2 * s.n_kv_heads) * s.head_dim
    }
    /// (offset, stride) of Q, K and V within a packed row, and of a separate K/V cache row.
    fn layout(&self) -> [(usize, usize); 4] {
        let (w, d) = (Self::width(&self.s), self.s.head_dim);
        let k = PAD + self.s.n_heads * d;
        let kv = self.s.n_kv_heads * d;
        [(PAD, w), (k, w), (k + kv, w), (0, kv)]
    }
    fn suffix_keys(&self) -> bool {
        self.s.suffix_len > 0 && self.s.suffix_keys != SuffixKeys::None
    }

    fn gpu_on(&self, g: &Gpu) -> Vec<f32> {
        let s = &self.s;
        let w = Self::width(s);
        let kv = s.n_kv_heads * s.head_dim;
        let up = |data: &[f32], cols: usize| -> Option<Tensor> {
            (!data.is_empty()).then(|| g.upload(data, &[data.len() / cols, cols]).unwrap())
        };
        let (pre, suf) = (up(&self.prefix, w), up(&self.suffix, w));
        let (pk, pv) = (up(&self.prefix_k, kv), up(&self.prefix_v, kv));
        let [(qo, qs), (ko, ks), (vo, vs), (co, cs)] = self.layout();
        fn at(t: &Option<Tensor>, offset: usize, stride: usize) -> Option<View<'_>> {
            t.as_ref().map(|tensor| View {
                tensor,
                offset,
                stride,
            })
        }
        let (prefix_k, prefix_v) = if self.packed_prefix {
            (at(&pre, ko, ks), at(&pre, vo, vs))
        } else {
            (at(&pk, co, cs), at(&pv, co, cs))
        };
        let (suffix_k, suffix_v) = if self.suffix_keys() {
            (at(&suf, ko, ks), at(&suf, vo, vs))
        } else {
            (None, None)
        };
        let q_rows = if s.queries_are_prefix { &pre } else { &suf };
        let cols = s.n_heads * s.head_dim;
        // Garbage in `out` first: every element must be written, masked rows included.
        let out = g.upload(
            &vec![f32::NAN; s.n_queries() * cols],
            &[s.n_queries(), cols],
        );
        let out = out.unwrap();
        let d = attention(
            g,
            &Attention {
                q: at(q_rows, qo, qs).unwrap(),
                prefix_k,
                prefix_v,
                suffix_k,
                suffix_v,
                out: &out,
                shape: *s,
            },
        )
        .unwrap();
        g.run(&[&d]).unwrap();
        g.read(&out).unwrap()
    }

    fn cpu(&self) -> Vec<f32> {
        let s = &self.s;
        let [(qo, qs), (ko, ks), (vo, vs), (co, cs)] = self.layout();
        fn at(data: &[f32], offset: usize, stride: usize) -> ViewCpu<'_> {
            ViewCpu {
                data,
                offset,
                stride,
            }
        }
        let (prefix_k, prefix_v) = if self.packed_prefix {
            (at(&self.prefix, ko, ks), at(&self.prefix, vo, vs))
        } else {
            (at(&self.prefix_k, co, cs), at(&self.prefix_v, co, cs))
        };
        let q_rows = if s.queries_are_prefix {
            &self.prefix
        } else {
            &self.suffix
        };
        let mut out = vec![f32::NAN; s.n_queries() * s.n_heads * s.head_dim];
        attention_ref(
            &AttentionCpu {
                q: at(q_rows, qo, qs),
                prefix_k: (s.prefix_len > 0).then_some(prefix_k),
                prefix_v: (s.prefix_len > 0).then_some(prefix_v),
                suffix_k: self.suffix_keys().then(|| at(&self.suffix, ko, ks)),
                suffix_v: self.suffix_keys().then(|| at(&self.suffix, vo, vs)),
                shape: *s,
            },
            &mut out,
        );
        out
    }

    /// Runs both paths, checks each against the twin and returns their outputs.
    fn check(&self) -> Vec<Vec<f32>> {
        paths().iter().map(|g| self.check_on(g)).collect()
    }

    /// [`Inputs::check`] on device `g`.
    fn check_on(&self, g: &Gpu) -> Vec<f32> {
        let got = self.gpu_on(g);
        let want = self.cpu();
        assert_close(&format!("{:?}", self.s), &got, &want, F32_TOL, F32_TOL);
        got
    }

    /// Overwrites token `g` of the global sequence (its whole packed row and its cache K/V row)
    /// with values from `value`.
    fn perturb(&mut self, g: usize, mut value: impl FnMut() -> f32) {
        let w = Self::width(&self.s);
        let kv = self.s.n_kv_heads * self.s.head_dim;
        let p = self.s.prefix_len;
        let mut fill = |v: &mut [f32]| v.iter_mut().for_each(|x| *x = value());
        if g < p {
            fill(&mut self.prefix[g * w..(g + 1) * w]);
            fill(&mut self.prefix_k[g * kv..(g + 1) * kv]);
            fill(&mut self.prefix_v[g * kv..(g + 1) * kv]);
        } else {
            let i = g - p;
            fill(&mut self.suffix[i * w..(i + 1) * w]);
        }
    }
}

/// Devices that force each attention path: the fused kernel, the GEMM-shaped passes.
fn paths() -> [Arc<Gpu>; 2] {
    [
        gpu_with("attention fused", |k| k.attention_gemm = Some(false)),
        gpu_with("attention gemm", |k| k.attention_gemm = Some(true)),
    ]
}

/// Output rows of `out` (one per query) for which `keep(row)` holds.
fn rows(s: &AttentionShape, out: &[f32], keep: impl Fn(usize) -> bool) -> Vec<f32> {
    let cols = s.n_heads * s.head_dim;
    out.chunks(cols)
        .enumerate()
        .filter(|(r, _)| keep(*r))
        .flat_map(|(_, row)| row.iter().copied())
        .collect()
}

#[test]
fn head_dims_gqa_and_mask_modes_match_the_twin() {
    let mut rng = SplitMix::new(11);
    let mut cases = Vec::new();
    // Chunk-wise causal (L = chunk), GQA 6/2, head_dim 8.
    cases.push((shape((6, 2, 8), (5, 5), (9, 9), (3, 1)), false));
    // Token-causal, MQA 8/1, head_dim 12, padding on both sides, state token in block 1.
    let mut s = shape((8, 1, 12), (9, 6), (10, 8), (1, 2));
    s.prefix_tail_block1 = true;
    cases.push((s, true));
    // Bidirectional suffix (L = S), 15/5 heads at SmolVLA's head_dim 64, tail block 1.
    let mut s = shape((15, 5, 64), (20, 20), (10, 10), (10, 1));
    s.prefix_tail_block1 = true;
    cases.push((s, false));
    // Cross-attention layer: suffix keys dropped, head_dim 72, suffix padding.
    let mut s = shape((4, 2, 72), (13, 11), (6, 4), (2, 1));
    s.suffix_keys = SuffixKeys::None;
    cases.push((s, false));
    // FlashVLA's causal-mask ablation: block-diagonal chunks (own block only), with the state
    // token, suffix padding, and a ragged last block.
    let mut s = shape((4, 2, 32), (9, 9), (14, 11), (4, 2));
    s.prefix_tail_block1 = true;
    s.suffix_keys = SuffixKeys::OwnBlock;
    cases.push((s, false));
    // π0.5 head_dim 256, chunk-causal, suffix block 0 shares the prefix's block.
    cases.push((shape((2, 1, 256), (6, 6), (5, 5), (5, 0)), true));
    // No prefix at all; more than one workgroup of queries.
    cases.push((shape((2, 2, 16), (0, 0), (70, 67), (8, 1)), false));
    // Vision / VLM towers: prefix self-attention over more than 64 queries with padding, then
    // with the state token in block 1.
    let mut s = shape((6, 3, 16), (70, 66), (0, 0), (1, 1));
    s.queries_are_prefix = true;
    cases.push((s, true));
    let mut s = shape((4, 4, 32), (12, 12), (0, 0), (1, 1));
    s.queries_are_prefix = true;
    s.prefix_tail_block1 = true;
    cases.push((s, true));
    // Prefix queries that also see suffix keys of block ≤ 1 (the tail query only).
    let mut s = shape((3, 1, 8), (7, 7), (6, 5), (2, 1));
    s.queries_are_prefix = true;
    s.prefix_tail_block1 = true;
    cases.push((s, true));
    // Model-sized: a SmolVLA expert tick (chunks of 10, state token) and a SigLIP tower.
    let mut s = shape((15, 5, 64), (120, 120), (50, 50), (10, 2));
    s.prefix_tail_block1 = true;
    cases.push((s, false));
    let mut s = shape((16, 16, 72), (80, 80), (0, 0), (1, 1));
    s.queries_are_prefix = true;
    cases.push((s, true));
    for (s, packed) in cases {
        Inputs::new(s, packed, &mut rng).check();
    }
}

/// Every head dim: key ranges over 64 long and not a multiple of it, queries over several
/// workgroups with a partial last one, GQA ratios 1, 3 and 8, every suffix-key mode, padding on
/// both sides, and prefix queries that also see suffix keys.
#[test]
fn every_head_dim_matches_the_twin() {
    let mut rng = SplitMix::new(17);
    let modes = [
        SuffixKeys::UpToOwnBlock,
        SuffixKeys::OwnBlock,
        SuffixKeys::None,
    ];
    for (n, &d) in HEAD_DIMS.iter().enumerate() {
        let (hq, hkv) = [(3, 1), (8, 1), (2, 2), (6, 2)][n % 4];
        // Prefix keys: past 64 and ragged, some padded.
        let p = 65 + n % 7;
        let sl = 9 + 2 * (n % 5);
        let mut s = shape(
            (hq, hkv, d),
            (p, p - n % 3),
            (sl, sl - n % 2),
            ([1, 4, sl][n % 3], n % 3),
        );
        s.prefix_tail_block1 = n % 2 == 0;
        s.suffix_keys = modes[n % 3];
        Inputs::new(s, n % 2 == 1, &mut rng).check();
        // Prefix queries past 64 (two workgroups), tail query seeing suffix block 1.
        let q = 67 + n % 5;
        let mut s = shape((hq, hkv, d), (q, q - 1 - n % 2), (5, 4), (2, 1));
        s.queries_are_prefix = true;
        s.prefix_tail_block1 = n % 2 == 1;
        s.prefix_valid = if s.prefix_tail_block1 {
            q
        } else {
            s.prefix_valid
        };
        s.suffix_keys = modes[(n + 1) % 3];
        Inputs::new(s, true, &mut rng).check();
    }
}

/// The workgroup-memory tiles (what GPUs and the browser run; lavapipe, with its fixed subgroup
/// size, runs the subgroup-shared variant by default), on this device against the twin at every
/// head dim: with the device's workgroup memory, and with the tiling a WebGPU device with only the
/// guaranteed 16 KiB gets (smaller K/V tiles: more of them per key range).
#[test]
fn the_workgroup_memory_tilings_match_the_twin() {
    for (key, bytes) in [("tiles", None), ("tiles 16 KiB", Some(16 * 1024))] {
        let tiled = gpu_with(key, |k| {
            k.attention_workgroup_bytes = bytes;
            k.attention_sg = Some(false);
            k.attention_gemm = Some(false);
        });
        let mut rng = SplitMix::new(23);
        for (n, &d) in HEAD_DIMS.iter().enumerate() {
            let (hq, hkv) = [(3, 1), (8, 1), (2, 2)][n % 3];
            let p = 41 + n % 5;
            let mut s = shape((hq, hkv, d), (p, p - n % 2), (10, 9), (5, 1));
            s.prefix_tail_block1 = n % 2 == 0;
            s.suffix_keys = [SuffixKeys::UpToOwnBlock, SuffixKeys::OwnBlock][n % 2];
            Inputs::new(s, n % 2 == 0, &mut rng).check_on(&tiled);
        }
    }
}

/// The GEMM-shaped passes where their score texture would be wider than the device allows
/// (heads × keys / 4 texels): the launch falls back to the fused kernel, one dispatch, and still
/// matches the twin; a narrower launch on the same device takes the passes.
#[test]
fn a_score_matrix_too_wide_for_a_texture_falls_back_to_the_fused_kernel() {
    let g = gpu_with("attention gemm", |k| k.attention_gemm = Some(true));
    let (hq, hkv, d) = (8, 1, 8);
    // Keys past the texture's width: hq · 2·ceil(keys / 8) > max_texture_dim.
    let p = 4 * g.caps().max_texture_dim as usize / hq + 8;
    let mut rng = SplitMix::new(31);
    for (p, want_steps_over_one) in [(p, false), (40, true)] {
        let s = shape((hq, hkv, d), (p, p - 3), (4, 4), (4, 1));
        let inp = Inputs::new(s, false, &mut rng);
        inp.check_on(&g);
        let kv = g.zeros(&[p, hkv * d]).unwrap();
        let qkv = g.zeros(&[4, (hq + 2 * hkv) * d]).unwrap();
        let out = g.zeros(&[4, hq * d]).unwrap();
        let view = |tensor, offset, stride| View {
            tensor,
            offset,
            stride,
        };
        let w = (hq + 2 * hkv) * d;
        let disp = attention(
            &g,
            &Attention {
                q: view(&qkv, 0, w),
                prefix_k: Some(view(&kv, 0, hkv * d)),
                prefix_v: Some(view(&kv, 0, hkv * d)),
                suffix_k: Some(view(&qkv, hq * d, w)),
                suffix_v: Some(view(&qkv, (hq + hkv) * d, w)),
                out: &out,
                shape: s,
            },
        )
        .unwrap();
        assert_eq!(
            disp.count() > 1,
            want_steps_over_one,
            "{p} keys: {}",
            disp.label
        );
    }
}

/// Every query-slot count per lane (the launcher picks one per launch from the slot count), on
/// both K/V sharing variants, against the twin: short prefixes, GQA groups, several workgroups.
#[test]
fn every_slot_count_matches_the_twin() {
    let mut rng = SplitMix::new(29);
    for slots in flashvla::kernels::attention::SLOTS {
        for sg in [true, false] {
            let key = format!("fused, {slots} slots, subgroup-shared {sg}");
            let g = gpu_with(Box::leak(key.into_boxed_str()), |k| {
                k.attention_slots = Some(slots);
                k.attention_sg = Some(sg);
                k.attention_gemm = Some(false);
            });
            for (n, (heads, d)) in [((5, 5), 64), ((15, 5), 64), ((8, 1), 32), ((4, 2), 16)]
                .into_iter()
                .enumerate()
            {
                let p = [16, 41, 23, 12][n];
                let mut s = shape((heads.0, heads.1, d), (p, p - n % 2), (50, 47), (10, 1));
                s.queries_are_prefix = n == 0;
                s.suffix_keys = [SuffixKeys::None, SuffixKeys::UpToOwnBlock][n % 2];
                Inputs::new(s, n % 2 == 0, &mut rng).check_on(&g);
            }
        }
    }
}

#[test]
fn random_shapes_match_the_twin() {
    let mut rng = SplitMix::new(12);
    for _ in 0..16 {
        let d = HEAD_DIMS[rng.below(HEAD_DIMS.len())];
        let hkv = 1 + rng.below(3);
        let hq = hkv * [1, 2, 3, 8][rng.below(4)];
        let p = rng.below(100);
        let s_len = if p == 0 {
            1 + rng.below(60)
        } else {
            rng.below(60)
        };
        let mut s = shape(
            (hq, hkv, d),
            (p, p - rng.below(p / 3 + 1)),
            (s_len, s_len - rng.below(s_len / 3 + 1)),
            (1 + rng.below(s_len.max(1)), rng.below(3)),
        );
        s.prefix_tail_block1 = rng.below(2) == 0;
        s.suffix_head = [0, 0, 1, 2][rng.below(4)].min(s_len);
        s.suffix_keys = [
            SuffixKeys::UpToOwnBlock,
            SuffixKeys::UpToOwnBlock,
            SuffixKeys::OwnBlock,
            SuffixKeys::None,
        ][rng.below(4)];
        s.queries_are_prefix = p > 0 && (s_len == 0 || rng.below(4) == 0);
        Inputs::new(s, s.queries_are_prefix || rng.below(2) == 0, &mut rng).check();
    }
}

#[test]
fn later_blocks_change_nothing_in_earlier_ones() {
    let mut rng = SplitMix::new(13);
    for (l, base, tail) in [(4, 1, false), (1, 1, true), (3, 0, true)] {
        let mut s = shape((4, 2, 8), (6, 6), (12, 12), (l, base));
        s.prefix_tail_block1 = tail;
        let mut inp = Inputs::new(s, false, &mut rng);
        let before = inp.check();
        // Rewrite every suffix token from position `first` on: queries in earlier blocks keep
        // bit-identical outputs, later ones change.
        let first = 2 * l.max(2);
        for i in first..s.suffix_len {
            inp.perturb(s.prefix_len + i, || rng.uniform(-3.0, 3.0));
        }
        let after = inp.check();
        let early = |r: usize| r / l < first / l;
        for (before, after) in before.iter().zip(&after) {
            assert_eq!(rows(&s, before, early), rows(&s, after, early), "{s:?}");
            assert_ne!(
                rows(&s, before, |r| !early(r)),
                rows(&s, after, |r| !early(r))
            );
        }
    }
}

/// Block-diagonal (the ablation): rewriting one chunk changes that chunk's outputs only; its
/// neighbours on both sides keep bit-identical rows.
#[test]
fn own_block_chunks_do_not_see_each_other() {
    let mut rng = SplitMix::new(16);
    let l = 3;
    let mut s = shape((4, 2, 8), (5, 5), (12, 12), (l, 1));
    s.suffix_keys = SuffixKeys::OwnBlock;
    let mut inp = Inputs::new(s, false, &mut rng);
    let before = inp.check();
    for i in l..2 * l {
        inp.perturb(s.prefix_len + i, || rng.uniform(-3.0, 3.0));
    }
    let after = inp.check();
    let block1 = |r: usize| r / l == 1;
    for (before, after) in before.iter().zip(&after) {
        assert_eq!(
            rows(&s, before, |r| !block1(r)),
            rows(&s, after, |r| !block1(r))
        );
        assert_ne!(rows(&s, before, block1), rows(&s, after, block1));
    }
}

#[test]
fn masked_tokens_change_nothing() {
    let mut rng = SplitMix::new(14);
    // Cross-attention (no suffix keys) too: its padded prefix tail is the last key line a
    // GEMM-shaped pass could clamp to.
    for (queries_are_prefix, suffix_keys) in [
        (false, SuffixKeys::UpToOwnBlock),
        (true, SuffixKeys::UpToOwnBlock),
        (false, SuffixKeys::None),
    ] {
        let mut s = shape((3, 1, 12), (9, 6), (8, 5), (2, 1));
        s.prefix_tail_block1 = true;
        s.queries_are_prefix = queries_are_prefix;
        s.suffix_keys = suffix_keys;
        let mut inp = Inputs::new(s, queries_are_prefix, &mut rng);
        let before = inp.check();
        // Invalid prefix tokens (the tail among them) and invalid suffix tokens, K, V and Q
        // alike, become NaN: padding may hold anything.
        for g in (s.prefix_valid..s.prefix_len).chain(s.prefix_len + s.suffix_valid..s.n_keys()) {
            inp.perturb(g, || f32::NAN);
        }
        let after = inp.check();
        assert_eq!(before, after, "{s:?}");
        let invalid = |r: usize| s.block(s.query_token(r)).is_none();
        for after in &after {
            assert!(rows(&s, after, invalid).iter().all(|&x| x == 0.0));
        }
    }
}

#[test]
fn rows_without_visible_keys_are_exactly_zero() {
    let mut rng = SplitMix::new(15);
    // No valid prefix key and suffix keys dropped: every row is masked.
    let mut s = shape((4, 2, 16), (5, 0), (7, 7), (7, 1));
    s.suffix_keys = SuffixKeys::None;
    for out in Inputs::new(s, false, &mut rng).check() {
        assert!(out.iter().all(|&x| x == 0.0 && x.is_sign_positive()));
    }
    // Only the state token (block 1) as prefix, suffix keys dropped, suffix blocks 0 and 1:
    // block-0 queries see nothing, block-1 queries see the state token.
    let mut s = shape((2, 1, 8), (1, 1), (6, 6), (3, 0));
    s.prefix_tail_block1 = true;
    s.suffix_keys = SuffixKeys::None;
    for out in Inputs::new(s, false, &mut rng).check() {
        assert!(rows(&s, &out, |r| r < 3).iter().all(|&x| x == 0.0));
        assert!(rows(&s, &out, |r| r >= 3).iter().all(|&x| x != 0.0));
    }
    // Padded (invalid) suffix queries.
    let s = shape((2, 2, 8), (0, 0), (6, 4), (2, 0));
    for out in Inputs::new(s, false, &mut rng).check() {
        assert!(rows(&s, &out, |r| r >= 4).iter().all(|&x| x == 0.0));
    }
}

#[test]
fn bad_launches_are_errors_naming_the_kernel() {
    let g = gpu();
    let (hq, hkv, d, p, n) = (4, 2, 8, 3, 5);
    let w = (hq + 2 * hkv) * d;
    let qkv = g.zeros(&[n, w]).unwrap();
    let cache = g.zeros(&[p, hkv * d]).unwrap();
    let out = g.zeros(&[n, hq * d]).unwrap();
    let good = shape((hq, hkv, d), (p, p), (n, n), (1, 1));
    let view = |tensor, offset, stride| View {
        tensor,
        offset,
        stride,
    };
    let launch = |s: AttentionShape, q: View, out: &Tensor| {
        attention(
            g,
            &Attention {
                q,
                prefix_k: Some(view(&cache, 0, hkv * d)),
                prefix_v: Some(view(&cache, 0, hkv * d)),
                suffix_k: Some(view(&qkv, hq * d, w)),
                suffix_v: Some(view(&qkv, (hq + hkv) * d, w)),
                out,
                shape: s,
            },
        )
    };
    let q = view(&qkv, 0, w);
    let err = |s: AttentionShape, q: View, out: &Tensor| {
        let msg = launch(s, q, out)
            .err()
            .expect("launch must fail")
            .to_string();
        assert!(msg.contains("attention"), "{msg}");
        msg
    };

    let msg = err(
        AttentionShape {
            n_kv_heads: 3,
            ..good
        },
        q,
        &out,
    );
    assert!(
        msg.contains("3 kv heads") && msg.contains("4 query heads"),
        "{msg}"
    );
    let msg = err(
        AttentionShape {
            head_dim: 10,
            ..good
        },
        q,
        &out,
    );
    assert!(msg.contains("head_dim 10"), "{msg}");
    let msg = err(
        AttentionShape {
            block_len: 0,
            ..good
        },
        q,
        &out,
    );
    assert!(msg.contains("block_len"), "{msg}");
    let msg = err(
        AttentionShape {
            suffix_len: 0,
            suffix_valid: 0,
            ..good
        },
        q,
        &out,
    );
    assert!(msg.contains("no queries"), "{msg}");
    let msg = err(
        AttentionShape {
            prefix_valid: 4,
            ..good
        },
        q,
        &out,
    );
    assert!(msg.contains("prefix 4/3"), "{msg}");
    let msg = err(good, view(&qkv, 4 * d + 4, w), &out);
    assert!(
        msg.contains("q columns 36..68") && msg.contains(&format!("stride {w}")),
        "{msg}"
    );
    let msg = err(good, view(&qkv, 2, w), &out);
    assert!(msg.contains("multiples of 4"), "{msg}");
    let msg = err(
        AttentionShape {
            suffix_len: 6,
            suffix_valid: 6,
            ..good
        },
        q,
        &out,
    );
    assert!(msg.contains("too small for 6 rows"), "{msg}");
    let wrong_out = g.zeros(&[n, hq * d + 4]).unwrap();
    let msg = err(good, q, &wrong_out);
    assert!(msg.contains("out") && msg.contains("[5, 36]"), "{msg}");
    let alias = Tensor {
        shape: vec![n, hq * d],
        row_stride: hq * d,
        ..qkv.clone()
    };
    let msg = err(good, q, &alias);
    assert!(msg.contains("share a buffer"), "{msg}");
    let msg = attention(
        g,
        &Attention {
            q,
            prefix_k: None,
            prefix_v: None,
            suffix_k: None,
            suffix_v: None,
            out: &out,
            shape: good,
        },
    )
    .err()
    .unwrap()
    .to_string();
    assert!(
        msg.contains("attention") && msg.contains("prefix_k is required"),
        "{msg}"
    );

    // The runtime stays usable after errors.
    let ok = launch(good, q, &out).unwrap();
    g.run(&[&ok]).unwrap();
    assert!(g.read(&out).unwrap().iter().all(|x| x.is_finite()));
}

/// LingBot-VLA's suffix: the state token first, in a block of its own, then the action chunk (one
/// bidirectional block, or FlashVLA's chunk-causal buffer). The state sees the prefix and itself;
/// every action sees the prefix, the state and its chunk; on the GPU as on the twin.
#[test]
fn a_suffix_head_block_holds_the_state_token() {
    let mut rng = SplitMix::new(31);
    // (suffix tokens, block_len): one chunk of 6 bidirectional actions; a buffer of 3 chunks of 4.
    for (s_len, l) in [(7, 6), (13, 4)] {
        let mut s = shape((4, 2, 16), (9, 8), (s_len, s_len), (l, 1));
        s.suffix_head = 1;
        for r in 0..s_len {
            let sees = |k: usize| s.allowed(r, k);
            let p = s.prefix_len;
            assert!(
                (0..8).all(sees) && !sees(8),
                "row {r}: the valid prefix only"
            );
            assert!(sees(p), "row {r} sees the state");
            for k in 1..s_len {
                let want = r > 0 && (k - 1) / l <= (r - 1) / l;
                assert_eq!(sees(p + k), want, "row {r} key {k} (block_len {l})");
            }
        }
        Inputs::new(s, true, &mut rng).check();
        s.suffix_keys = SuffixKeys::OwnBlock;
        Inputs::new(s, true, &mut rng).check();
    }
}
