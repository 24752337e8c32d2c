//! What the steps of a gather share: its configuration, the per-receiver
//! micro-buffer state ([`Pixels`]) and its result ([`GatherOut`]).
//!
//! A gather is four steps (`gather.rs` drives them): the cosine weights of the
//! pixels (`integrate::weights`), the octree traversal (`traverse.rs`), which
//! hands clusters, discs and strand pieces to the splats (`splat.rs`), which
//! composite each fragment into its pixel as it arrives (`composite.rs`), and
//! the integration of the pixels against the weights (`integrate.rs`).

use super::microbuffer::CubeLayout;
use super::Falloff;
use glam::Vec3;

/// Everything a gather needs besides the tree and the receiver.
pub struct GatherCfg<'a> {
    pub layout: &'a CubeLayout,
    /// No clusters: every surfel is rasterised on its own.
    pub exact: bool,
    pub max_solid_angle: f32,
    pub bias: f32,
    /// `f32::INFINITY` when unlimited.
    pub max_distance: f32,
    pub falloff: Falloff,
    pub falloff_power: f32,
    /// Cosine of the cone half-angle about the receiver normal.
    pub cos_cone: f32,
    pub clamp: bool,
    pub sort_bleeding: bool,
    /// Radiance per micro-buffer pixel of the dome lights, if any.
    pub env: Option<&'a [Vec3]>,
    pub want_color: bool,
    pub want_bent: bool,
    /// The near field of hair receivers, if any.
    pub near: Option<Near<'a>>,
    /// How a receiver's far field (per shared direction) maps onto the
    /// pixels, when the far hair is a volume.
    pub far: Option<&'a super::sweep::FarTaps>,
    /// The meshes are the traversal's within this distance of the receiver
    /// (by a disc's centre) and the maps' beyond it (`MeshSample`);
    /// `f32::INFINITY`: all the traversal's.
    pub mesh_reach: f32,
}

/// One receiver's far field: per shared direction the far hair's
/// transmittance and radiance (`l` empty without colour).
#[derive(Clone, Copy)]
pub struct FarSample<'a> {
    pub t: &'a [f32],
    pub l: &'a [Vec3],
    /// The opacity along the colour directions when they are a set of their
    /// own (`FarField::a`), else empty.
    pub a: &'a [f32],
    /// The meshes beyond the near radius, from the maps (`gi.far_meshes`).
    pub mesh: Option<MeshSample<'a>>,
}

/// One receiver's meshes beyond the near radius, per shared direction: the
/// uncovered fraction `t`, the radiosity of what covers `l` (premultiplied
/// by the coverage, per colour direction; empty without colour) and, with
/// colour directions of their own, the coverage along them `a`.
#[derive(Clone, Copy)]
pub struct MeshSample<'a> {
    pub t: &'a [f32],
    pub l: &'a [Vec3],
    pub a: &'a [f32],
}

/// The near field as a gather reads it.
#[derive(Clone, Copy)]
pub struct Near<'a> {
    pub hair: &'a super::NearHair,
    /// Over the pieces' centres.
    pub index: &'a crate::spatial::PointIndex,
    /// Each piece's outgoing radiance and lit side (colour bleeding,
    /// `Surfels::side`); empty: the receiver's own (`Own::radiosity`).
    pub radiance: &'a [(Vec3, super::Side)],
    /// Where `hair` is a reordering of the pieces as the pipeline wrote them
    /// (each strand's pieces consecutive, in order): those, and the index
    /// there of each piece of `hair`, for the joints of a strand's pieces.
    /// `None`: `hair` is in that order.
    pub joints_from: Option<(&'a super::NearHair, &'a [u32])>,
}

/// Who a receiver is, for its near field.
#[derive(Clone, Copy, Debug)]
pub struct Own {
    /// Its strand (`NearHair::strand`), left out of its near field;
    /// `u64::MAX`: not on a strand (a mesh vertex).
    pub strand: u64,
    /// Its strand's outgoing radiance: what the near pieces show.
    pub radiosity: Vec3,
}

impl GatherCfg<'_> {
    /// Radius of the near field; 0: none.
    #[inline]
    pub fn near_radius(&self) -> f32 {
        self.near.as_ref().map_or(0.0, |n| n.hair.radius)
    }
    /// Whether the traversal culls nodes behind full pixels (so pixels'
    /// fullness is tracked from a receiver's first fragment on).
    #[inline]
    pub fn culls(&self) -> bool {
        self.clamp && !self.exact
    }
    /// Occluder weight at distance `d` (`falloff`).
    #[inline]
    pub fn falloff_weight(&self, d: f32) -> f32 {
        match self.falloff {
            Falloff::None => 1.0,
            Falloff::Exponential => (-self.falloff_power * d).exp(),
            Falloff::Polynomial => {
                if self.max_distance.is_finite() {
                    (1.0 - d / self.max_distance).max(0.0).powf(self.falloff_power)
                } else {
                    1.0
                }
            }
        }
    }
}

/// What one gather returns.
#[derive(Clone, Copy, Debug, Default)]
pub struct GatherOut {
    pub ao: f32,
    /// Surfel radiosity through the micro-buffer (colour bleeding), / π.
    pub indirect: Vec3,
    /// Dome radiance through the unoccluded directions, / π.
    pub environment: Vec3,
    pub bent: Vec3,
    pub n_clusters: u32,
    pub n_discs_raster: u32,
    pub n_discs_splat: u32,
    /// Strand pieces splatted one by one (each in one or more sub-pieces).
    pub n_strands: u32,
    /// Of those, near-field pieces.
    pub n_near: u32,
    /// Of the near pieces, those wide enough to be ray-cast as capsules.
    pub n_strands_raster: u32,
    /// Nodes skipped by occlusion culling.
    pub n_culled: u32,
}

/// How a fragment's amount covers its pixel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// A fraction of an opaque surface (mesh discs): fractions add up, to at
    /// most 1 (a surface tiled by discs covers its pixels exactly once).
    Coverage,
    /// Optical depth of hair (a cluster of strands): strands overlap at
    /// random, so the pixel's transmittance through them is `exp(−τ)`.
    Depth,
    /// The fraction of the pixel one strand piece covers: placed at random
    /// with respect to the others, it lets `1 − x` of what shows through
    /// pass (for many small pieces, `exp(−Σ x)` again).
    Piece,
}

/// A pixel counts as full (for occlusion culling) once its open fraction is
/// at most this: what shows through it changes the AO by no more.
pub const OPEN_EPS: f32 = 1e-3;

/// The micro-buffer state of one receiver, one entry per pixel, and the list
/// of pixels touched (everything is reset through it, not over all pixels).
pub struct Pixels {
    /// Cosine weight of the pixel for this receiver (0 outside the cone).
    pub w: Vec<f32>,
    /// Summed opaque coverage.
    pub cover: Vec<f32>,
    /// Transmittance through hair.
    pub trans: Vec<f32>,
    /// Colour: composited in arrival order (`sort_bleeding`), else Σ weight ·
    /// colour (averaged at integration), or with `clamp` off Σ amount · colour.
    pub col: Vec<Vec3>,
    /// Σ weight of the averaged colour (`sort_bleeding` off).
    pub col_w: Vec<f32>,
    /// With `sort_bleeding`, the colour and the closed fraction of the
    /// surfaces (coverage) farther than `behind_from`, kept out of `col`:
    /// the far hair (a volume, composited after the micro-buffer) lies in
    /// front of them, not behind.
    pub behind: Vec<Vec3>,
    pub closed_behind: Vec<f32>,
    /// Depth beyond which a surface is behind the far hair (infinite: none
    /// is; the near radius where the far hair is a volume).
    pub behind_from: f32,
    /// Σ amount with `clamp` off.
    pub sum: Vec<f32>,
    /// Largest depth of the fragments so far (culling).
    pub max_depth: Vec<f32>,
    /// Depth behind which nothing shows (infinite: not full).
    pub full: Vec<f32>,
    pub mark: Vec<bool>,
    pub touched: Vec<u32>,
    /// Per pixel, the last strand piece that looked at it
    /// (`splat::raster_strand`, which numbers its pieces by `stamp_now`):
    /// a pixel in the cones of two of a piece's stretches is composited once.
    pub stamp: Vec<u32>,
    pub stamp_now: u32,
    /// Pixels that are full.
    pub n_full: u32,
    /// Track fullness for occlusion culling.
    pub track: bool,
    pub clamp: bool,
    pub sort: bool,
}

impl Pixels {
    pub fn new(layout: &CubeLayout) -> Pixels {
        let n = layout.n_pixels();
        Pixels {
            w: vec![0.0; n],
            cover: vec![0.0; n],
            trans: vec![1.0; n],
            col: vec![Vec3::ZERO; n],
            col_w: vec![0.0; n],
            behind: vec![Vec3::ZERO; n],
            closed_behind: vec![0.0; n],
            behind_from: f32::INFINITY,
            sum: vec![0.0; n],
            max_depth: vec![0.0; n],
            full: vec![f32::INFINITY; n],
            mark: vec![false; n],
            stamp: vec![0; n],
            stamp_now: 0,
            touched: Vec::new(),
            n_full: 0,
            track: false,
            clamp: true,
            sort: true,
        }
    }

    /// The fraction of pixel `p` through which nothing shows yet.
    #[inline]
    pub fn open(&self, p: usize) -> f32 {
        (1.0 - self.cover[p].min(1.0)) * self.trans[p]
    }

    /// Clears every touched pixel (weights stay: they are rewritten per receiver).
    pub fn reset(&mut self) {
        for &p in &self.touched {
            let p = p as usize;
            self.cover[p] = 0.0;
            self.trans[p] = 1.0;
            self.col[p] = Vec3::ZERO;
            self.col_w[p] = 0.0;
            self.behind[p] = Vec3::ZERO;
            self.closed_behind[p] = 0.0;
            self.sum[p] = 0.0;
            self.max_depth[p] = 0.0;
            self.full[p] = f32::INFINITY;
            self.mark[p] = false;
        }
        self.touched.clear();
        self.n_full = 0;
    }
}
