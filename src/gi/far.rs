//! The far layer of a gather: surface (mesh) clusters wider than two micro-buffer pixels are
//! splatted bilinearly into a pyramid of coarser cubes (each level half the
//! resolution of the one below), where they cover about one pixel, instead of
//! into the many fine pixels of their footprint: four pixel updates whatever
//! their size. The layer is additive (coverage, optical depth, colour ×
//! opacity), so the order of the clusters does not matter; it is pushed down
//! to the micro-buffer's resolution once per receiver ([`FarLayer::resolve`]),
//! and lies behind the near layer (the fine buffer: leaves, near field,
//! clusters of at most a pixel), which hides it.

use super::microbuffer::CubeLayout;
use super::splat::{bilinear_taps, Blob};
use glam::Vec3;

/// At most this many coarse levels.
pub const MAX_LEVELS: usize = 3;

/// Additive amounts per pixel of one cube.
#[derive(Clone, Debug)]
pub struct Layer {
    pub res: usize,
    /// Opaque coverage, summed.
    pub cover: Vec<f32>,
    /// Optical depth of hair, summed.
    pub depth: Vec<f32>,
    /// Σ opacity · colour and Σ opacity: the layer's colour is their ratio.
    pub col: Vec<Vec3>,
    pub opacity: Vec<f32>,
    /// The part of `col` and `opacity` from surfaces behind the far hair
    /// (`Pixels::behind_from`).
    pub col_behind: Vec<Vec3>,
    pub opacity_behind: Vec<f32>,
}

impl Layer {
    fn new(res: usize) -> Layer {
        let n = 6 * res * res;
        Layer { res, cover: vec![0.0; n], depth: vec![0.0; n], col: vec![Vec3::ZERO; n], opacity: vec![0.0; n], col_behind: vec![Vec3::ZERO; n], opacity_behind: vec![0.0; n] }
    }

    fn clear(&mut self) {
        self.cover.iter_mut().for_each(|x| *x = 0.0);
        self.depth.iter_mut().for_each(|x| *x = 0.0);
        self.col.iter_mut().for_each(|x| *x = Vec3::ZERO);
        self.opacity.iter_mut().for_each(|x| *x = 0.0);
        self.col_behind.iter_mut().for_each(|x| *x = Vec3::ZERO);
        self.opacity_behind.iter_mut().for_each(|x| *x = 0.0);
    }

    #[inline]
    fn add(&mut self, p: usize, k: f32, blob: &Blob, behind: bool) {
        if blob.omega_cover > 0.0 {
            let c = blob.omega_cover * k;
            self.cover[p] += c;
            self.col[p] += blob.col_cover * c;
            self.opacity[p] += c;
            if behind {
                self.col_behind[p] += blob.col_cover * c;
                self.opacity_behind[p] += c;
            }
        }
        if blob.omega_depth > 0.0 {
            let t = blob.omega_depth * k;
            self.depth[p] += t;
            self.col[p] += blob.col_depth * t;
            self.opacity[p] += t;
        }
    }

    /// Adds this layer, interpolated bilinearly within each face, to `finer`
    /// (twice the resolution), through `down` (see [`Down`]).
    fn push_down(&self, finer: &mut Layer, down: &Down) {
        for (f, q) in down.taps.iter().enumerate() {
            for &(c, w) in q {
                let c = c as usize;
                if w > 0.0 && self.opacity[c] > 0.0 {
                    finer.cover[f] += self.cover[c] * w;
                    finer.depth[f] += self.depth[c] * w;
                    finer.col[f] += self.col[c] * w;
                    finer.opacity[f] += self.opacity[c] * w;
                    finer.col_behind[f] += self.col_behind[c] * w;
                    finer.opacity_behind[f] += self.opacity_behind[c] * w;
                }
            }
        }
    }
}

/// How a coarse cube's amounts (per pixel solid angle) reach the pixels of
/// one twice as fine: per fine pixel, four coarse pixels with their bilinear
/// weight (within the face; an index off it clamped to its edge), each scaled
/// so that the solid-angle-weighted sum of a coarse pixel is kept exactly
/// (pixels shrink towards a face's edges, so plain bilinear weights would
/// lose a few percent).
struct Down {
    taps: Vec<[(u32, f32); 4]>,
}

impl Down {
    fn new(r: usize, domega_coarse: &[f32], domega_fine: &[f32]) -> Down {
        let rf = 2 * r;
        let axis: Vec<(usize, usize, f32)> = (0..rf)
            .map(|i| {
                let x = (i as f32 + 0.5) * 0.5 - 0.5;
                let x0 = x.floor();
                let w = x - x0;
                let clampi = |v: f32| (v.max(0.0) as usize).min(r - 1);
                (clampi(x0), clampi(x0 + 1.0), w)
            })
            .collect();
        let mut taps = vec![[(0u32, 0.0f32); 4]; 6 * rf * rf];
        let mut norm = vec![0.0f64; 6 * r * r];
        for face in 0..6 {
            let (b, bf) = (face * r * r, face * rf * rf);
            for (j, &(j0, j1, wy)) in axis.iter().enumerate() {
                for (i, &(i0, i1, wx)) in axis.iter().enumerate() {
                    let f = bf + j * rf + i;
                    let q = [(b + j0 * r + i0, (1.0 - wx) * (1.0 - wy)), (b + j0 * r + i1, wx * (1.0 - wy)), (b + j1 * r + i0, (1.0 - wx) * wy), (b + j1 * r + i1, wx * wy)];
                    for (k, (c, w)) in q.into_iter().enumerate() {
                        taps[f][k] = (c as u32, w);
                        norm[c] += w as f64 * domega_fine[f] as f64;
                    }
                }
            }
        }
        for t in taps.iter_mut() {
            for (c, w) in t.iter_mut() {
                let n = norm[*c as usize];
                if n > 0.0 {
                    *w *= (domega_coarse[*c as usize] as f64 / n) as f32;
                }
            }
        }
        Down { taps }
    }
}

/// The pyramid and, after [`FarLayer::resolve`], its amounts at the
/// micro-buffer's resolution.
pub struct FarLayer {
    /// `levels[k]` has resolution `res >> (k + 1)`.
    levels: Vec<Layer>,
    domega: Vec<Vec<f32>>,
    /// `down[k]`: from `levels[k]` to the level below it (the micro-buffer for k = 0).
    down: Vec<Down>,
    /// The far amounts at full resolution.
    pub fine: Layer,
    /// Something was splatted since the last clear.
    pub used: bool,
}

impl FarLayer {
    pub fn new(layout: &CubeLayout) -> FarLayer {
        let mut levels = Vec::new();
        let mut domega: Vec<Vec<f32>> = Vec::new();
        let mut down = Vec::new();
        let mut r = layout.res;
        while levels.len() < MAX_LEVELS && r.is_multiple_of(2) && r / 2 >= 2 {
            r /= 2;
            levels.push(Layer::new(r));
            let d = CubeLayout::new(r).domega;
            let finer: &[f32] = domega.last().map_or(&layout.domega[..], |v: &Vec<f32>| &v[..]);
            down.push(Down::new(r, &d, finer));
            domega.push(d);
        }
        FarLayer { levels, domega, down, fine: Layer::new(layout.res), used: false }
    }

    #[cfg(test)]
    pub fn n_levels(&self) -> usize {
        self.levels.len()
    }

    /// The coarsest level (0-based into the pyramid) whose pixels are no
    /// wider than a blob of angular radius `alpha` (its bilinear tent, two
    /// pixels across, then about the blob's diameter), or `None` when that is
    /// the micro-buffer itself (`pixel_angle`: its pixel at the blob).
    #[inline]
    pub fn level_for(&self, alpha: f32, pixel_angle: f32) -> Option<usize> {
        if self.levels.is_empty() || alpha < 2.0 * pixel_angle {
            return None;
        }
        let k = (alpha / pixel_angle).log2().floor() as usize;
        Some(k.clamp(1, self.levels.len()) - 1)
    }

    /// Splats `blob` bilinearly at face coordinates (`u`, `v`) of `face` into
    /// pyramid level `level`, weighted by `fall`.
    /// `behind`: a surface behind the far hair (its colour also counted
    /// apart, in `col_behind`).
    #[allow(clippy::too_many_arguments)]
    pub fn splat(
        &mut self,
        level: usize,
        face: usize,
        u: f32,
        v: f32,
        blob: &Blob,
        fall: f32,
        behind: bool,
    ) {
        self.used = true;
        let layer = &mut self.levels[level];
        let domega = &self.domega[level];
        for (p, w) in bilinear_taps(layer.res, face, u, v) {
            if w > 0.0 {
                layer.add(p, fall * w / domega[p], blob, behind);
            }
        }
    }

    /// Pushes every level down to the micro-buffer's resolution (`fine`).
    pub fn resolve(&mut self) {
        if !self.used {
            return;
        }
        for k in (0..self.levels.len()).rev() {
            let (lo, hi) = self.levels.split_at_mut(k);
            let finer: &mut Layer = if k == 0 { &mut self.fine } else { &mut lo[k - 1] };
            hi[0].push_down(finer, &self.down[k]);
        }
    }

    pub fn clear(&mut self) {
        if self.used {
            for l in &mut self.levels {
                l.clear();
            }
            self.fine.clear();
            self.used = false;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_blob_keeps_its_solid_angle_down_the_pyramid() {
        let layout = CubeLayout::new(16);
        let mut far = FarLayer::new(&layout);
        assert_eq!(far.n_levels(), 3);
        let blob = Blob { omega_depth: 0.05, ..Default::default() };
        // The pushed-down optical depth × pixel solid angle sums to the
        // blob's solid angle (to rounding), at every level.
        for level in 0..3 {
            far.clear();
            far.splat(level, 4, 0.1, -0.05, &blob, 1.0, false);
            far.resolve();
            let total: f32 = (0..layout.n_pixels()).map(|p| far.fine.depth[p] * layout.domega[p]).sum();
            assert!((total - 0.05).abs() < 1e-4 * 0.05, "level {level}: {total}");
            assert!(far.fine.cover.iter().all(|&c| c == 0.0));
        }
        far.clear();
        assert!(far.fine.depth.iter().all(|&c| c == 0.0));
    }

    #[test]
    fn levels_follow_the_blob_size() {
        let layout = CubeLayout::new(16);
        let far = FarLayer::new(&layout);
        let pa = 2.0 / 16.0;
        assert_eq!(far.level_for(0.9 * pa, pa), None);
        assert_eq!(far.level_for(1.9 * pa, pa), None);
        assert_eq!(far.level_for(2.5 * pa, pa), Some(0));
        assert_eq!(far.level_for(4.5 * pa, pa), Some(1));
        assert_eq!(far.level_for(100.0 * pa, pa), Some(2));
    }
}
