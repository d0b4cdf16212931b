//! What one attention launch computes over: the mask by token blocks ([`AttentionShape`]) and
//! which suffix keys a query may see ([`SuffixKeys`]), shared by the launcher, the closed-form key
//! ranges both WGSL paths compute, and the CPU twin.

/// Which suffix keys a query may see, on top of the block rule.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SuffixKeys {
    /// Every valid suffix key whose block is at most the query's: bidirectional, token-causal or
    /// chunk-wise causal, by [`AttentionShape::block_len`].
    UpToOwnBlock,
    /// Only the suffix keys of the query's own block: block-diagonal attention, FlashVLA's
    /// causal-mask ablation (each chunk sees the prefix and itself).
    OwnBlock,
    /// No suffix key: SmolVLA's cross-attention layers; suffix K/V are not read.
    None,
}

/// Shape and mask of one attention launch, shared by the launcher and the CPU twin.
///
/// Prefix token `j` is valid iff `j < prefix_valid` and has block 0, except the last one
/// (`j == prefix_len - 1`) which has block 1 when `prefix_tail_block1` is set (SmolVLA's state
/// token). Suffix token `i` is valid iff `i < suffix_valid` and has block
/// `suffix_block_base + i / block_len`: `block_len` = chunk size is chunk-wise causal, 1 is
/// token-causal, ≥ `suffix_len` is bidirectional. With `suffix_head = h > 0` the first `h` suffix
/// tokens are one block of their own ahead of the rest (LingBot-VLA's state token, first in the
/// suffix): token `i < h` has block `suffix_block_base`, token `i ≥ h` block
/// `suffix_block_base + 1 + (i − h) / block_len`.
#[derive(Clone, Copy, Debug)]
pub struct AttentionShape {
    pub n_heads: usize,
    /// Must divide `n_heads`; query head `h` uses kv head `h / (n_heads / n_kv_heads)`.
    pub n_kv_heads: usize,
    pub head_dim: usize,
    pub prefix_len: usize,
    pub prefix_valid: usize,
    pub suffix_len: usize,
    pub suffix_valid: usize,
    pub block_len: usize,
    pub suffix_block_base: usize,
    /// Suffix tokens ahead of the blocks, in a block of their own (0: none).
    pub suffix_head: usize,
    pub prefix_tail_block1: bool,
    /// Which suffix keys a query sees ([`SuffixKeys`]).
    pub suffix_keys: SuffixKeys,
    /// Query row `r` is prefix token `r` (`prefix_len` queries); otherwise suffix token `r`
    /// (`suffix_len` queries).
    pub queries_are_prefix: bool,
    /// Softmax scale, usually `1 / sqrt(head_dim)`.
    pub scale: f32,
}

impl AttentionShape {
    pub fn n_queries(&self) -> usize {
        if self.queries_are_prefix {
            self.prefix_len
        } else {
            self.suffix_len
        }
    }
    /// Length of the global key sequence `[prefix ; suffix]`.
    pub fn n_keys(&self) -> usize {
        self.prefix_len + self.suffix_len
    }
    /// Position of query row `r` in the global sequence.
    pub fn query_token(&self, r: usize) -> usize {
        if self.queries_are_prefix {
            r
        } else {
            self.prefix_len + r
        }
    }
    /// Block of global token `g`, or `None` when it is not valid.
    pub fn block(&self, g: usize) -> Option<usize> {
        if g < self.prefix_len {
            let tail = self.prefix_tail_block1 && g + 1 == self.prefix_len;
            (g < self.prefix_valid).then_some(tail as usize)
        } else {
            let i = g - self.prefix_len;
            let h = self.suffix_head;
            let b = if i < h {
                0
            } else {
                (h > 0) as usize + (i - h) / self.block_len
            };
            (i < self.suffix_valid).then(|| self.suffix_block_base + b)
        }
    }
    /// Whether query row `r` may attend global key `k`: the whole mask, by definition.
    pub fn allowed(&self, r: usize, k: usize) -> bool {
        let suffix_key = k >= self.prefix_len;
        match (
            self.block(self.query_token(r)),
            self.block(k),
            self.suffix_keys,
        ) {
            (_, _, SuffixKeys::None) if suffix_key => false,
            (Some(bq), Some(bk), SuffixKeys::OwnBlock) if suffix_key => bk == bq,
            (Some(bq), Some(bk), _) => bk <= bq,
            _ => false,
        }
    }
    /// Suffix tokens in the first `blocks` suffix blocks (the head block first, if any).
    fn suffix_tokens_in(&self, blocks: usize) -> usize {
        match (self.suffix_head, blocks) {
            (_, 0) => 0,
            (0, b) => b.saturating_mul(self.block_len),
            (h, b) => h.saturating_add((b - 1).saturating_mul(self.block_len)),
        }
    }
    /// The keys query row `r` sees as two ranges, prefix `0..a` and suffix `b.start..b.end`: the
    /// closed form the shader uses instead of testing [`allowed`](Self::allowed) per key.
    pub(super) fn visible(&self, r: usize) -> (usize, std::ops::Range<usize>) {
        let Some(bq) = self.block(self.query_token(r)) else {
            return (0, 0..0);
        };
        let mut n_prefix = self.prefix_valid;
        if self.prefix_tail_block1 && bq == 0 {
            n_prefix = n_prefix.min(self.prefix_len.saturating_sub(1));
        }
        if self.suffix_keys == SuffixKeys::None || bq < self.suffix_block_base {
            return (n_prefix, 0..0);
        }
        let seen = bq - self.suffix_block_base + 1; // suffix blocks up to the query's own
        let end = self.suffix_tokens_in(seen).min(self.suffix_valid);
        let start = match self.suffix_keys {
            SuffixKeys::OwnBlock => self.suffix_tokens_in(seen - 1).min(end),
            _ => 0,
        };
        (n_prefix, start..end)
    }
}
