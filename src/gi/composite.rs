//! Compositing: one fragment into its pixel, as it arrives.
//!
//! Opaque coverage (meshes) adds up to at most 1; hair multiplies the
//! transmittance, by `exp(−τ)` for a cluster of strands and by `1 − x` for a
//! single piece covering `x` of the pixel. The pixel's open fraction is
//! `(1 − min(1, cover)) · trans`, so the AO does not depend on the order in
//! which fragments arrive. Colour does: with `sort_bleeding` a fragment takes
//! the part of the pixel it closes (open before − open after), and the
//! traversal delivers near before far (nearest child first), so nearer
//! occluders hide farther ones' colour; without it, the colours of a pixel's
//! fragments are averaged by their opacity.

use super::buffer::{Kind, Pixels, OPEN_EPS};
use glam::Vec3;

impl Pixels {
    /// Composites a fragment of `amount` (coverage fraction or optical depth,
    /// per `kind`) and colour `col` at `depth` into pixel `p`.
    #[inline]
    pub fn add(&mut self, p: usize, depth: f32, amount: f32, kind: Kind, col: Vec3) {
        if !(amount > 0.0) {
            return;
        }
        if !self.mark[p] {
            self.mark[p] = true;
            self.touched.push(p as u32);
        }
        if !self.clamp {
            // ptfilter's -clamp 0: everything adds up.
            self.sum[p] += amount;
            self.col[p] += col * amount;
            return;
        }
        let before = self.open(p);
        if before <= 0.0 && self.sort {
            return; // nothing of it shows
        }
        let opacity = match kind {
            Kind::Coverage => {
                self.cover[p] += amount;
                amount.min(1.0)
            }
            Kind::Depth => {
                let t = (-amount).exp();
                self.trans[p] *= t;
                1.0 - t
            }
            Kind::Piece => {
                let x = amount.min(1.0);
                self.trans[p] *= 1.0 - x;
                x
            }
        };
        let after = self.open(p);
        if self.sort {
            let closed = before - after;
            if kind == Kind::Coverage && depth > self.behind_from {
                self.behind[p] += col * closed;
                self.closed_behind[p] += closed;
            } else {
                self.col[p] += col * closed;
            }
        } else {
            self.col[p] += col * opacity;
            self.col_w[p] += opacity;
        }
        if self.track {
            self.max_depth[p] = self.max_depth[p].max(depth);
            if after <= OPEN_EPS && self.full[p] == f32::INFINITY {
                self.full[p] = self.max_depth[p];
                self.n_full += 1;
            }
        }
    }

    /// Occluded fraction and colour of pixel `p` after compositing.
    #[inline]
    pub fn resolve(&self, p: usize) -> (f32, Vec3) {
        if !self.clamp {
            return (self.sum[p], self.col[p]);
        }
        let occ = 1.0 - self.open(p);
        let col = if self.sort {
            self.col[p]
        } else if self.col_w[p] > 0.0 {
            self.col[p] * (occ / self.col_w[p])
        } else {
            Vec3::ZERO
        };
        (occ, col)
    }
}

#[cfg(test)]
mod tests {
    use super::super::microbuffer::CubeLayout;
    use super::*;

    fn pixels(clamp: bool, sort: bool) -> Pixels {
        let mut px = Pixels::new(&CubeLayout::new(2));
        px.clamp = clamp;
        px.sort = sort;
        px.track = true;
        px
    }

    #[test]
    fn coverage_adds_to_one_and_depth_multiplies() {
        let mut px = pixels(true, true);
        for _ in 0..4 {
            px.add(0, 1.0, 0.25, Kind::Coverage, Vec3::X);
        }
        assert!((px.resolve(0).0 - 1.0).abs() < 1e-6);
        px.add(1, 1.0, 0.5, Kind::Depth, Vec3::Y);
        px.add(1, 2.0, 0.5, Kind::Depth, Vec3::Y);
        assert!((px.resolve(1).0 - (1.0 - (-1.0f32).exp())).abs() < 1e-6);
        // Hair then a half-covering surface: independent, 1 − (1 − 0.5)·e^−1.
        px.add(2, 1.0, 1.0, Kind::Depth, Vec3::ZERO);
        px.add(2, 2.0, 0.5, Kind::Coverage, Vec3::ZERO);
        let a = px.resolve(2).0;
        px.add(3, 2.0, 0.5, Kind::Coverage, Vec3::ZERO);
        px.add(3, 1.0, 1.0, Kind::Depth, Vec3::ZERO);
        assert!((a - px.resolve(3).0).abs() < 1e-6, "order changed the occlusion");
        assert!((a - (1.0 - 0.5 * (-1.0f32).exp())).abs() < 1e-6);
    }

    #[test]
    fn sorted_colour_goes_to_the_first_and_unsorted_is_averaged() {
        let mut px = pixels(true, true);
        px.add(0, 1.0, 1.0, Kind::Coverage, Vec3::X);
        px.add(0, 2.0, 1.0, Kind::Coverage, Vec3::Y);
        assert_eq!(px.resolve(0), (1.0, Vec3::X));
        let mut px = pixels(true, false);
        px.add(0, 1.0, 1.0, Kind::Coverage, Vec3::X);
        px.add(0, 2.0, 1.0, Kind::Coverage, Vec3::Y);
        let (occ, col) = px.resolve(0);
        assert_eq!(occ, 1.0);
        assert!((col - Vec3::new(0.5, 0.5, 0.0)).length() < 1e-6);
    }

    #[test]
    fn full_pixels_know_their_depth_and_reset_clears() {
        let mut px = pixels(true, true);
        px.add(5, 3.0, 0.6, Kind::Coverage, Vec3::ONE);
        assert_eq!(px.n_full, 0);
        px.add(5, 2.0, 0.6, Kind::Coverage, Vec3::ONE);
        assert_eq!((px.n_full, px.full[5]), (1, 3.0));
        px.add(6, 1.0, 20.0, Kind::Depth, Vec3::ONE);
        assert_eq!((px.n_full, px.full[6]), (2, 1.0));
        px.reset();
        assert_eq!(px.n_full, 0);
        assert!(px.full.iter().all(|f| *f == f32::INFINITY) && px.touched.is_empty());
        assert!((0..px.w.len()).all(|p| px.open(p) == 1.0));
    }

    #[test]
    fn unclamped_sums() {
        let mut px = pixels(false, true);
        px.add(0, 1.0, 0.7, Kind::Coverage, Vec3::X);
        px.add(0, 1.0, 0.7, Kind::Depth, Vec3::X);
        let (occ, col) = px.resolve(0);
        assert!((occ - 1.4).abs() < 1e-6 && (col.x - 1.4).abs() < 1e-6);
    }
}
