//! The kernel library. One module per kernel family, each with one WGSL file in `shaders/`, one
//! launcher that validates its arguments and builds a [`Dispatch`], and one CPU twin in f32.
//! The pipeline and dispatch machinery they share lives in [`crate::gpu`].

pub mod attention;
pub mod embed;
pub mod flow;
pub mod linear;
pub mod norm;
pub mod roofline;
pub mod rope;

use crate::error::{Error, Result};
use crate::gpu::{DType, Tensor};
pub use crate::gpu::{Dispatch, ShaderSpec};

/// Shape checks shared by launchers: `t` must be f32 and have exactly `shape`.
pub(crate) fn expect_f32(
    kernel: &'static str,
    what: &str,
    t: &Tensor,
    shape: &[usize],
) -> Result<()> {
    if t.dtype != DType::F32 {
        return Err(Error::launch(
            kernel,
            format!("{what} must be f32, got {}", t.dtype.name()),
        ));
    }
    if t.shape != shape {
        return Err(Error::launch(
            kernel,
            format!("{what} has shape {:?}, expected {shape:?}", t.shape),
        ));
    }
    if t.row_stride != t.cols() {
        return Err(Error::launch(kernel, format!("{what} must be unpadded")));
    }
    Ok(())
}

pub(crate) fn expect_u32(kernel: &'static str, what: &str, t: &Tensor, len: usize) -> Result<()> {
    if t.dtype != DType::U32 || t.numel() != len {
        return Err(Error::launch(
            kernel,
            format!(
                "{what} must be u32 with {len} elements, got {} {:?}",
                t.dtype.name(),
                t.shape
            ),
        ));
    }
    Ok(())
}

/// A per-token lookup into a table of per-level rows: token `m` reads
/// `table[levels[m] * row_stride + col_offset + n]`. This is how FiLM/adaRMS scale/shift/gate reach
/// the norms and the gated residual: the table is computed once per noise level at load time, and
/// the per-token level index is the only thing that changes between ticks.
#[derive(Clone, Copy)]
pub struct LevelTable<'a> {
    pub table: &'a Tensor,
    pub levels: &'a Tensor,
    pub row_stride: usize,
    pub col_offset: usize,
}

impl LevelTable<'_> {
    /// Checks that every level index < `n_levels` fits the table for rows of width `width`.
    pub(crate) fn check(&self, kernel: &'static str, rows: usize, width: usize) -> Result<()> {
        if self.table.dtype != DType::F32 {
            return Err(Error::launch(kernel, "level table must be f32"));
        }
        expect_u32(kernel, "levels", self.levels, rows)?;
        if self.col_offset + width > self.row_stride
            || !self.table.numel().is_multiple_of(self.row_stride)
        {
            return Err(Error::launch(
                kernel,
                format!(
                    "level table row stride {} cannot hold columns {}..{}",
                    self.row_stride,
                    self.col_offset,
                    self.col_offset + width
                ),
            ));
        }
        Ok(())
    }
    pub(crate) fn n_levels(&self) -> usize {
        self.table.numel() / self.row_stride
    }
}

/// CPU form of a [`LevelTable`].
#[derive(Clone, Copy)]
pub struct LevelTableCpu<'a> {
    pub table: &'a [f32],
    pub levels: &'a [u32],
    pub row_stride: usize,
    pub col_offset: usize,
}

impl LevelTableCpu<'_> {
    pub fn at(&self, m: usize, n: usize) -> f32 {
        let n_levels = self.table.len() / self.row_stride;
        let l = (self.levels[m] as usize).min(n_levels - 1);
        self.table[l * self.row_stride + self.col_offset + n]
    }
}

/// Every WGSL variant the launchers can produce, for validation.
pub fn all_variants() -> Vec<ShaderSpec> {
    let mut specs = Vec::new();
    specs.extend(linear::variants());
    specs.extend(norm::variants());
    specs.extend(attention::variants());
    specs.extend(rope::variants());
    specs.extend(embed::variants());
    specs.extend(flow::variants());
    specs.extend(roofline::variants());
    specs
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::{validate_wgsl, wgsl_struct_layout};

    /// Every shader variant the launchers can build must parse and validate, so a broken shader
    /// fails here rather than on a user's GPU.
    #[test]
    fn every_shader_variant_validates() {
        let mut n = 0;
        for spec in all_variants() {
            let src = spec.source().unwrap_or_else(|e| panic!("{e}"));
            validate_wgsl(&spec.name(), &src).unwrap_or_else(|e| panic!("{e}"));
            n += 1;
        }
        assert!(n >= 20, "only {n} variants enumerated");
    }

    /// Each kernel's Rust parameter block against naga's layout of the WGSL struct it binds:
    /// same member names, offsets and size.
    #[test]
    fn parameter_structs_match_the_shaders() {
        let checks: Vec<ParamCheck> = [
            linear::param_checks(),
            norm::param_checks(),
            attention::param_checks(),
            rope::param_checks(),
            embed::param_checks(),
            flow::param_checks(),
            roofline::param_checks(),
        ]
        .concat();
        assert!(checks.len() >= 12, "{} parameter structs", checks.len());
        for c in checks {
            let src = c.spec.source().unwrap();
            let (members, size) = wgsl_struct_layout(&src, c.binding)
                .unwrap_or_else(|| panic!("{}: no struct at binding {}", c.spec.name(), c.binding));
            let rust: Vec<(String, usize)> =
                c.fields.iter().map(|&(n, o)| (n.to_string(), o)).collect();
            let what = format!("{} binding {}", c.spec.name(), c.binding);
            // The Rust block may pad itself past the WGSL struct, in `_` fields only.
            assert!(
                rust.len() >= members.len(),
                "{what}: {rust:?} vs {members:?}"
            );
            assert_eq!(rust[..members.len()], members[..], "{what}");
            assert!(
                rust[members.len()..]
                    .iter()
                    .all(|(n, _)| n.starts_with('_')),
                "{what}"
            );
            assert!(
                c.size >= size,
                "{what}: {} bytes for a {size}-byte struct",
                c.size
            );
        }
    }
}

/// One Rust parameter struct and the spec and binding whose WGSL struct it must match.
#[cfg(test)]
#[derive(Clone)]
pub(crate) struct ParamCheck {
    spec: ShaderSpec,
    binding: u32,
    fields: &'static [(&'static str, usize)],
    size: usize,
}

#[cfg(test)]
impl ParamCheck {
    pub(crate) fn of<P: crate::gpu::ShaderParams>(spec: ShaderSpec, binding: u32) -> ParamCheck {
        ParamCheck {
            spec,
            binding,
            fields: P::FIELDS,
            size: std::mem::size_of::<P>(),
        }
    }
}
