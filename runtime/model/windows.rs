//! Qwen2.5-VL's patch layout (LingBot-VLA's vision tower): the order in which one image's patches
//! pass through the tower, their (h, w) RoPE ids, and the windows its window-attention blocks
//! attend within. HF's `get_window_index` and `rot_pos_emb` define it;
//! tests/fixtures/lingbot/qwen_windows.json holds their output.
//!
//! An `h × w` patch grid is first taken in *merge order*: the merged units (`merge × merge`
//! patches, the patch merger's input) row-major over the `h/merge × w/merge` unit grid, each
//! unit's patches row-major inside it. The tower then reorders the units by *window*: the unit
//! grid is cut into `window × window`-unit windows, row-major, those at the right and bottom edges
//! smaller when a side is not a multiple of the window, and the units of each window row-major.
//! The merger's output, one token per unit, is put back in merge order afterwards.

use crate::error::{Error, Result};

/// One image's patch layout in window order.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct WindowLayout {
    /// Merge-order unit index of each unit, in window order (HF's `window_index`).
    pub units: Vec<u32>,
    /// Each patch's (h, w) grid position, in window order: its RoPE ids.
    pub positions: Vec<[u32; 2]>,
    /// Patch offsets where each window starts, and the total (HF's `cu_window_seqlens`, empty
    /// windows dropped).
    pub window_starts: Vec<u32>,
}

impl WindowLayout {
    /// The layout of an `h × w` patch grid merged `merge × merge` into units and cut into windows
    /// of `window × window` units (Qwen2.5-VL: merge 2, window 112 px / 14 px / 2 = 4).
    pub fn new(h: usize, w: usize, merge: usize, window: usize) -> Result<WindowLayout> {
        if merge == 0 || window == 0 || h == 0 || w == 0 {
            return Err(Error::Input(format!(
                "patch grid {h} × {w}, merge {merge}, window {window}: every size must be positive"
            )));
        }
        if !h.is_multiple_of(merge) || !w.is_multiple_of(merge) {
            return Err(Error::Input(format!(
                "patch grid {h} × {w} is not a multiple of the {merge} × {merge} merge"
            )));
        }
        let (uh, uw) = (h / merge, w / merge);
        let mut units = Vec::with_capacity(uh * uw);
        let mut window_starts = vec![0u32];
        let per_unit = (merge * merge) as u32;
        for wy in (0..uh).step_by(window) {
            for wx in (0..uw).step_by(window) {
                for uy in wy..(wy + window).min(uh) {
                    for ux in wx..(wx + window).min(uw) {
                        units.push((uy * uw + ux) as u32);
                    }
                }
                window_starts.push(units.len() as u32 * per_unit);
            }
        }
        let positions = units
            .iter()
            .flat_map(|&u| {
                let (uy, ux) = (u as usize / uw, u as usize % uw);
                (0..merge * merge).map(move |p| {
                    [
                        (uy * merge + p / merge) as u32,
                        (ux * merge + p % merge) as u32,
                    ]
                })
            })
            .collect();
        Ok(WindowLayout {
            units,
            positions,
            window_starts,
        })
    }

    /// Each window's patch count, in order.
    pub fn window_lens(&self) -> Vec<usize> {
        self.window_starts
            .windows(2)
            .map(|p| (p[1] - p[0]) as usize)
            .collect()
    }

    /// For each merge-order unit, where its token sits in window order: the gather that puts the
    /// merger's output back in merge order (HF's `argsort(window_index)`).
    pub fn restore(&self) -> Vec<u32> {
        let mut back = vec![0u32; self.units.len()];
        for (i, &u) in self.units.iter().enumerate() {
            back[u as usize] = i as u32;
        }
        back
    }
}
