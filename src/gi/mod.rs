//! Point-based ambient occlusion and colour bleeding over hair and mesh
//! surfels, after Christensen, "Point-Based Approximate Color Bleeding"
//! (Pixar Technical Memo 08-01, 2008): the role RenderMan's `ptfilter` played
//! on *Tangled*.
//!
//! 1. [`mesh_surfels`] turns triangle meshes into discs; the pipeline adds the
//!    hair points as two-sided discs.
//! 2. [`direct_lighting`] fills each surfel's `radiosity` from the lights, with
//!    shadow rays through the octree against all discs.
//! 3. [`gi`] builds an octree over all surfels (area, centroid, order-2
//!    spherical harmonics of projected area and power per node) and, per
//!    receiver, rasterises clusters (solid angle below
//!    [`GiParams::max_solid_angle`]) or single discs into a micro-buffer, a
//!    world-aligned cube of `resolution²` pixels per face. Nearer occluders
//!    hide farther ones; occlusion and colour are integrated against the
//!    cosine to the receiver normal.
//!
//! Units: lengths in scene units, angles in degrees in [`GiParams`], colours
//! linear RGB. See `docs/gi.md` for the design, the benchmark and where we
//! differ from Christensen 2008.
//!
//! ```
//! use glam::Vec3;
//! use hairgi::gi::{gi, GiParams, Receivers, Surfels};
//! use hairgi::types::NoProgress;
//! // One (two-sided, hair-like) disc of radius 1 at height 1 above a
//! // receiver looking up.
//! let mut s = Surfels::default();
//! s.push(Vec3::Z, -Vec3::Z, std::f32::consts::PI, Vec3::ONE, true);
//! let r = Receivers { p: vec![Vec3::ZERO], n: vec![Vec3::Z], ..Default::default() };
//! let out = gi(&s, &r, &[], &GiParams::default(), &NoProgress);
//! assert!((out.ao[0] - 0.5).abs() < 0.05); // a²/(a²+h²)
//! assert!(out.indirect.is_none()); // no lights
//! ```
// `!(x > y)` comparisons are deliberate: they also reject NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

mod buffer;
mod composite;
mod direct;
mod env;
mod far;
mod gather;
mod integrate;
mod meshmap;
mod microbuffer;
mod octree;
mod sh;
mod shadow;
mod splat;
mod surfels;
mod sweep;
#[cfg(test)]
mod tests;

mod traverse;
mod volume;
use crate::types::{Light, Progress, TriMesh};
use gather::{gather, FarSample, GatherCfg, GatherOut, MeshSample, Near, Own, Scratch};
use glam::Vec3;
use microbuffer::CubeLayout;
use octree::Octree;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::time::Instant;

pub use direct::{irradiance_at, Side};
pub use surfels::{bundle_radius_from_spacing, derived_spacing, other_strand_spacing, self_bundle_depth, DEFAULT_ALBEDO};

/// The discs that occlude and bleed colour: hair points and mesh pieces.
/// All columns have the same length.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Surfels {
    /// Disc centres, local space.
    pub p: Vec<Vec3>,
    /// Unit disc normals. For hair, the filter normal.
    pub n: Vec<Vec3>,
    /// Disc area, scene units squared (radius `sqrt(area / π)`). Surfels with a
    /// non-positive area are ignored.
    pub area: Vec<f32>,
    /// Diffuse albedo, linear RGB.
    pub albedo: Vec<Vec3>,
    /// Outgoing diffuse radiance from direct light (set by
    /// [`direct_lighting`]), linear RGB; the same on both sides of a
    /// two-sided surfel.
    pub radiosity: Vec<Vec3>,
    /// Which way a strand is lit about its axis (set by [`direct_lighting`];
    /// zero for a disc, or when empty or short: the same all round): a
    /// round strand seen from across it in unit direction `v` sends
    /// `radiosity · side.share(v)` ([`Side`]).
    pub side: Vec<Side>,
    /// Two-sided surfels occlude (and emit) on both sides: hair. One-sided
    /// surfels (meshes, from [`mesh_surfels`]) occlude only receivers in
    /// front of them, so that a closed mesh's cluster has the projected area
    /// of its silhouette, not twice it. One-sided surfels are taken to tile a
    /// surface: where intersected exactly (near discs, shadow rays) their
    /// radius is √(π/2) times `sqrt(area / π)` so that the tiling has no gaps.
    pub two_sided: Vec<bool>,
    /// Strand direction of a hair surfel (unit), zero for a disc. A strand
    /// surfel stands for `area / width` of strand length spread over pieces of
    /// `length`: it occludes with the projected area of strands,
    /// `area · √(1 − (d·tangent)²)` seen from direction d (zero along the
    /// strand; π/4 · area on average, Cauchy), and its coverage composites as
    /// an optical depth (random overlapping strands, transmittance
    /// `exp(−τ)`), not as an opaque patch. Always two-sided.
    pub tangent: Vec<Vec3>,
    /// Length of the strand piece of a strand surfel, scene units (its
    /// extent along `tangent`); 0 for a disc.
    pub length: Vec<f32>,
    /// Radius of the bundle of strands a (decimated) strand surfel stands
    /// for, scene units: near receivers see its projected area spread over
    /// this radius about it, not concentrated on the one strand (see
    /// [`bundle_radius_from_spacing`]). 0: no spread (discs, lone strands).
    pub spread: Vec<f32>,
}

impl Surfels {
    pub fn len(&self) -> usize {
        self.p.len()
    }

    pub fn is_empty(&self) -> bool {
        self.p.is_empty()
    }

    /// Appends one disc with zero radiosity.
    pub fn push(&mut self, p: Vec3, n: Vec3, area: f32, albedo: Vec3, two_sided: bool) {
        self.p.push(p);
        self.n.push(n);
        self.area.push(area);
        self.albedo.push(albedo);
        self.radiosity.push(Vec3::ZERO);
        self.side.push(Side::default());
        self.two_sided.push(two_sided);
        self.tangent.push(Vec3::ZERO);
        self.length.push(0.0);
        self.spread.push(0.0);
    }

    /// Appends one strand piece (hair) with zero radiosity: centre `p`, filter
    /// normal `n` (the side it is lit from), unit `tangent`, piece `length`
    /// and the strand `area` it stands for (width × length × strands
    /// represented). A zero tangent or length appends a two-sided disc.
    #[allow(clippy::too_many_arguments)]
    pub fn push_strand(&mut self, p: Vec3, n: Vec3, tangent: Vec3, length: f32, area: f32, albedo: Vec3, spread: f32) {
        let t = tangent.normalize_or_zero();
        let ok = t != Vec3::ZERO && length > 0.0 && length.is_finite();
        self.push(p, n, area, albedo, true);
        if ok {
            *self.tangent.last_mut().expect("just pushed") = t;
            *self.length.last_mut().expect("just pushed") = length;
            *self.spread.last_mut().expect("just pushed") = if spread.is_finite() { spread.max(0.0) } else { 0.0 };
        }
    }

    /// Surfel `i`'s [`Surfels::side`] (zero where the column is short).
    pub fn side_of(&self, i: usize) -> Side { self.side.get(i).copied().unwrap_or_default() }

    /// A copy of the surfels `keep` says yes to, in order.
    pub fn select(&self, keep: impl Fn(usize) -> bool) -> Surfels {
        let rows: Vec<usize> = (0..self.len()).filter(|&i| keep(i)).collect();
        fn pick<T: Copy>(v: &[T], rows: &[usize]) -> Vec<T> {
            rows.iter().map(|&i| v[i]).collect()
        }
        Surfels {
            p: pick(&self.p, &rows),
            n: pick(&self.n, &rows),
            area: pick(&self.area, &rows),
            albedo: pick(&self.albedo, &rows),
            radiosity: pick(&self.radiosity, &rows),
            side: rows.iter().map(|&i| self.side_of(i)).collect(),
            two_sided: pick(&self.two_sided, &rows),
            tangent: pick(&self.tangent, &rows),
            length: pick(&self.length, &rows),
            spread: pick(&self.spread, &rows),
        }
    }

    /// Appends all of `other`.
    pub fn extend(&mut self, other: &Surfels) {
        self.p.extend_from_slice(&other.p);
        self.n.extend_from_slice(&other.n);
        self.area.extend_from_slice(&other.area);
        self.albedo.extend_from_slice(&other.albedo);
        self.side.resize(self.radiosity.len(), Side::default());
        self.radiosity.extend_from_slice(&other.radiosity);
        self.side.extend((0..other.len()).map(|i| other.side_of(i)));
        self.two_sided.extend_from_slice(&other.two_sided);
        self.tangent.extend_from_slice(&other.tangent);
        self.length.extend_from_slice(&other.length);
        self.spread.extend_from_slice(&other.spread);
    }
}

/// Splits each triangle into k² similar sub-triangles, k = ⌈√area / spacing⌉,
/// and places a one-sided surfel at each sub-triangle's centroid: face normal,
/// area of the sub-triangle, albedo interpolated from `vertex_albedo`
/// ([`DEFAULT_ALBEDO`] where missing). Returns the surfels and, per surfel,
/// (mesh index, triangle index). `spacing <= 0` gives one surfel per triangle.
///
/// See also [`GiParams::mesh_spacing`] and [`derived_spacing`].
pub fn mesh_surfels(meshes: &[TriMesh], spacing: f32) -> (Surfels, Vec<(u32 /*mesh*/, u32 /*triangle*/)>) {
    surfels::mesh_surfels(meshes, spacing)
}

/// The points where occlusion and colour are gathered: hair points (normal =
/// the hair filter normal) and mesh vertices. A zero normal gathers over the
/// whole sphere with uniform weight.
#[derive(Clone, Debug, Default)]
pub struct Receivers {
    pub p: Vec<Vec3>,
    pub n: Vec<Vec3>,
    /// Per receiver (or empty: none), the optical depth of the bundle its own
    /// hair point stands for: a decimated point stands for k strands, and the
    /// k − 1 that are not the receiver's own surround it (see
    /// [`self_bundle_depth`]). It hides everything else by `exp(−τ)` in every
    /// direction.
    pub self_depth: Vec<f32>,
    /// Per receiver with `self_depth` or a near field, the outgoing radiance
    /// of its own strand (colour bleeding from its neighbours); empty: black.
    pub self_radiosity: Vec<Vec3>,
    /// Per receiver (or empty: none), the strand it lies on, as
    /// `NearHair::strand`: its own strand is not in its near field
    /// (`u64::MAX`: on no strand).
    pub strand: Vec<u64>,
}

/// Every strand of the hair cut into short pieces, for the receivers' near
/// field: within `radius` of a hair receiver the decimated surfels give way
/// to these (the strands that are really there, each of its own width), so
/// that a receiver's nearest neighbours are the real ones, not a bundle
/// standing in for them.
///
/// Only what the near field reads is held, one column per quantity (all of
/// the same length): a piece has no normal, albedo or spread, and no
/// radiosity of its own (a near piece shows the receiver's own,
/// `Receivers::self_radiosity`).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct NearHair {
    /// Piece centres, local space.
    pub p: Vec<Vec3>,
    /// Unit strand direction; zero (with `length` 0) for a piece that
    /// has none, which the near field skips.
    pub tangent: Vec<Vec3>,
    /// Piece length, scene units.
    pub length: Vec<f32>,
    /// Strand area of the piece (width × length), scene units squared.
    pub area: Vec<f32>,
    /// The strand each piece belongs to (compared with `Receivers::strand`).
    pub strand: Vec<u64>,
    /// Near-field radius, scene units.
    pub radius: f32,
}

impl NearHair {
    pub fn len(&self) -> usize {
        self.p.len()
    }

    pub fn is_empty(&self) -> bool {
        self.p.is_empty()
    }

    /// Appends one piece of `strand`, as [`Surfels::push_strand`] would set
    /// its columns: the tangent normalised, and a zero tangent or a
    /// non-positive or non-finite length giving tangent and length 0.
    pub fn push(&mut self, p: Vec3, tangent: Vec3, length: f32, area: f32, strand: u64) {
        let (t, l) = Self::piece(tangent, length);
        self.p.push(p);
        self.tangent.push(t);
        self.length.push(l);
        self.area.push(area);
        self.strand.push(strand);
    }

    /// The pieces in `order` (indices into these), every column alike.
    pub fn permuted(&self, order: &[u32]) -> NearHair {
        use rayon::prelude::*;
        fn pick<T: Copy + Send + Sync>(v: &[T], order: &[u32]) -> Vec<T> {
            order.par_iter().map(|&i| v[i as usize]).collect()
        }
        NearHair {
            p: pick(&self.p, order),
            tangent: pick(&self.tangent, order),
            length: pick(&self.length, order),
            area: pick(&self.area, order),
            strand: pick(&self.strand, order),
            radius: self.radius,
        }
    }

    /// The tangent and length a piece is stored with ([`Self::push`]).
    #[inline]
    pub fn piece(tangent: Vec3, length: f32) -> (Vec3, f32) {
        let t = tangent.normalize_or_zero();
        if t != Vec3::ZERO && length > 0.0 && length.is_finite() {
            (t, length)
        } else {
            (Vec3::ZERO, 0.0)
        }
    }
}

/// How occlusion is computed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GiMode {
    /// Clusters of small solid angle are rasterised as one blob (Christensen).
    #[default]
    Approx,
    /// No clusters: every disc is rasterised on its own with exact visibility
    /// (brute force, O(surfels) per receiver). The reference for `approx`.
    Exact,
}

/// How an occluder's weight decays with distance d.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Falloff {
    /// Weight 1 up to `max_distance`.
    #[default]
    None,
    /// `exp(-falloff_power · d)`, `falloff_power` in 1/scene units.
    Exponential,
    /// `(1 - d / max_distance)^falloff_power`; no effect without `max_distance`.
    Polynomial,
}

/// How hair points occlude.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum HairModel {
    /// As the strand pieces they stand for: projected area by the tangent,
    /// coverage composited as optical depth (see [`Surfels::tangent`]).
    #[default]
    Strands,
    /// As opaque two-sided discs facing the filter normal (before 0.2).
    Discs,
}

/// What the hair beyond the near field is made of, for the gather.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FarModel {
    /// The octree's clusters of strand surfels, splatted per receiver
    /// (before 0.7): the cut follows the hair's optical depth.
    Clusters,
    /// A fibre volume of every strand, read along directions shared by all
    /// receivers from where the near field ends (`volume.rs`, `sweep.rs`):
    /// its cost does not grow with the hair's density. Needs the near field;
    /// without one the clusters are used.
    #[default]
    Volume,
}

/// What the meshes beyond the near radius are, for the gather, when the far
/// hair is the volume.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FarMeshes {
    /// The octree's clusters and discs, splatted per receiver.
    #[default]
    Clusters,
    /// Maps along the far hair's shared directions (`meshmap.rs`), read by
    /// every receiver: the gather traverses the meshes within the near
    /// radius only.
    Maps,
}

/// The knobs of the GI stage (ptfilter's, under our names).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct GiParams {
    /// `approx` (default) or `exact`.
    pub mode: GiMode,
    /// Octree nodes seen under a solid angle (total area / distance²) below
    /// this are rasterised as one cluster, steradians. Default 0.05. Smaller
    /// is slower and more accurate. ptfilter's `-maxsolidangle`.
    pub max_solid_angle: f32,
    /// Micro-buffer pixels per cube-face side (6 faces). Default 12 (from the
    /// error-against-time front: docs/error-vs-time.md). Discs
    /// wider than two pixels are ray-cast per pixel, smaller ones splatted.
    pub resolution: u32,
    /// Receivers are moved this far along their normal before gathering, and
    /// surfels this far before casting shadow rays, scene units. Default 0.001.
    pub bias: f32,
    /// Occluders farther than this are ignored, scene units; `None`
    /// (default): no limit. ptfilter's `-maxdist`.
    pub max_distance: Option<f32>,
    /// Default `none`. ptfilter's `-falloffmode`.
    pub falloff: Falloff,
    /// Exponent or rate of `falloff`. Default 1. ptfilter's `-falloff`.
    pub falloff_power: f32,
    /// Half-angle of the cone of gathered directions about the normal,
    /// degrees, in (0, 90]. Default 90 (the hemisphere).
    pub cone_angle: f32,
    /// Coverage in a micro-buffer pixel adds up to at most 1, nearer
    /// occluders hiding farther ones. Default true. `false` sums overlapping
    /// occluders (ptfilter's fast `-clamp 0`): faster, over-darkens dense hair.
    pub clamp: bool,
    /// Composite colour bleeding front to back by depth in each pixel (with
    /// `clamp`). Default true. `false` averages the colours of the partial
    /// occluders of a pixel by coverage. ptfilter's `-sortbleeding`.
    pub sort_bleeding: bool,
    /// Light bounces in colour bleeding. Default 1 (direct light reflected
    /// once). Each extra bounce gathers once at every surfel.
    pub bounces: u32,
    /// Also return the mean unoccluded direction per receiver. Default false.
    pub bent_normals: bool,
    /// Surfel spacing for meshes, scene units; `None` (default): derived, see
    /// [`GiParams::mesh_spacing_for`].
    pub mesh_spacing: Option<f32>,
    /// Shadow rays per light and surfel for soft distant lights (angle > 0),
    /// sphere lights and dome lights. Default 16.
    pub light_samples: u32,
    /// How hair points occlude: `strands` (default) or `discs`.
    pub hair: HairModel,
    /// The points the filter drops (inside the hair, or thinned into a
    /// neighbour) still occlude where they are, as occluders only (not
    /// receivers), and a kept point occludes with its own area. Default true;
    /// false: interior area is dropped and thinned area moved to the
    /// survivor (before 0.2).
    pub occlude_dropped: bool,
    /// Every receiver sees every strand of the hair (not only the baked
    /// fraction) within a near radius: four median bundle radii of the baked
    /// strands (`pipeline::NEAR_RADIUS_BUNDLES`). Default true.
    pub near_field: bool,
    /// The far hair: `volume` (default) or `clusters`.
    pub far: FarModel,
    /// Directions of the far field per cube-face side (6 faces): 6 · n²
    /// directions shared by every receiver. Default 6 (216 directions),
    /// interpolated bilinearly to the micro-buffer's pixels.
    pub far_resolution: u32,
    /// Shared directions of the far hair's radiance per cube-face side
    /// (colour bleeding only). Default 3 (54 directions): the far hair's
    /// radiance is its lit colour averaged, smooth over directions where its
    /// transmittance is not, and a sweep that carries it costs about twice
    /// one that does not (10,000-curve groom: 216 sweeps with it 6.1 s, 216
    /// without it and 54 with it 4.75 s, before empty rows were skipped). At `far_resolution` or above, the radiance
    /// rides along the transmittance's sweeps (the exact mode).
    pub far_color_resolution: u32,
    /// Voxel edge of the fibre volume in near-field radii. Default 0.5. The
    /// volume's blur overlaps the near field where it hands over, which biases
    /// the hair's AO up by an amount that grows with the voxel (head groom:
    /// +0.007 at 0.5, +0.023 at 1; `docs/gi.md`).
    pub far_voxel: f32,
    /// Most voxels of the fibre volume (a memory bound: about 130 bytes a
    /// voxel while it is built; kept: 132 bytes per occupied voxel); a larger
    /// hair gets larger voxels. Default 8,000,000.
    pub far_max_voxels: u32,
    /// `max_solid_angle` for the gather's octree when it holds the meshes
    /// alone (the far hair as the volume), steradians. Default 0.1: opaque
    /// surfaces clustered twice as coarsely cost a fifth less of the gather
    /// less the sweep for 0.002 of mesh AO (docs/error-vs-time.md, 0.8).
    pub mesh_max_solid_angle: f32,
    /// The meshes beyond the near radius, with the far hair as the volume:
    /// `clusters` (default) or `maps`.
    pub far_meshes: FarMeshes,
}

impl Default for GiParams {
    fn default() -> Self {
        GiParams {
            mode: GiMode::Approx,
            max_solid_angle: 0.05,
            resolution: 12,
            bias: 0.001,
            max_distance: None,
            falloff: Falloff::None,
            falloff_power: 1.0,
            cone_angle: 90.0,
            clamp: true,
            sort_bleeding: true,
            bounces: 1,
            bent_normals: false,
            mesh_spacing: None,
            light_samples: 16,
            hair: HairModel::Strands,
            occlude_dropped: true,
            near_field: true,
            far: FarModel::Volume,
            far_resolution: 6,
            far_color_resolution: 3,
            far_voxel: 0.5,
            far_max_voxels: 8_000_000,
            mesh_max_solid_angle: 0.1,
            far_meshes: FarMeshes::Clusters,
        }
    }
}

impl GiParams {
    /// `mesh_spacing`, or when `None` the square root of the meshes' mean
    /// triangle area (about one surfel per triangle).
    pub fn mesh_spacing_for(&self, meshes: &[TriMesh]) -> f32 {
        self.mesh_spacing.unwrap_or_else(|| derived_spacing(meshes))
    }
}

/// Counts and timings of one [`gi`] call.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct GiStats {
    pub mode: GiMode,
    pub n_surfels: usize,
    /// Surfels in the octree the gather traversed (finite position, positive
    /// area; the meshes' alone when the far hair is a volume), its nodes and
    /// depth.
    pub n_surfels_used: usize,
    pub n_receivers: usize,
    pub n_nodes: usize,
    pub octree_depth: u32,
    /// Micro-buffer pixels per receiver (6 · resolution²).
    pub n_pixels: usize,
    pub has_environment: bool,
    pub bounces: u32,
    /// Mean per receiver of clusters splatted, discs ray-cast, discs splatted.
    pub mean_clusters: f64,
    pub mean_discs_raster: f64,
    pub mean_discs_splat: f64,
    /// Mean per receiver of octree nodes skipped by occlusion culling.
    #[serde(default)]
    pub mean_culled: f64,
    /// Mean per receiver of strand pieces splatted one by one (decimated
    /// surfels at leaves and near-field pieces).
    #[serde(default)]
    pub mean_strands: f64,
    /// Of those, near-field pieces.
    #[serde(default)]
    pub mean_near: f64,
    /// Of the near pieces, those wider than three pixels, ray-cast as
    /// opaque capsules.
    #[serde(default)]
    pub mean_near_raster: f64,
    /// The far field, when the far hair is a volume.
    #[serde(default)]
    pub far: FarStats,
    pub build_seconds: f64,
    /// Extra bounces (gathers at the surfels).
    pub bounce_seconds: f64,
    /// The near pieces' radiance (colour bleeding only).
    #[serde(default)] pub near_radiance_seconds: f64,
    pub gather_seconds: f64,
}

/// The fibre volume and its sweeps (`GiStats::far`); all zero when the far
/// hair is the clusters'.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct FarStats {
    /// `volume` when it ran, else `clusters`.
    pub model: FarModel,
    /// Shared directions.
    pub directions: usize,
    /// Shared directions of the far hair's radiance (`far_color_resolution`;
    /// 0 without colour).
    pub color_directions: usize,
    /// Voxel edge, scene units, and voxels per axis.
    pub voxel: f32,
    pub grid: [usize; 3],
    /// Voxels holding strands; of those, voxels no lit surfel reached.
    pub occupied: usize,
    pub unlit: usize,
    /// Where each receiver's far field starts (the near radius), scene units.
    pub start: f32,
    pub volume_seconds: f64,
    pub sweep_seconds: f64,
    /// The meshes beyond the near radius: `maps` when they were read from
    /// the maps (`gi.far_meshes`, and there are meshes), else `clusters`.
    #[serde(default)]
    pub meshes: FarMeshes,
    /// Building and reading the maps.
    #[serde(default)]
    pub mesh_map_seconds: f64,
    /// Building the meshes' octree (counted in `GiStats::build_seconds`).
    #[serde(skip)]
    pub mesh_tree_seconds: f64,
    /// The part of the near field's strand area in pieces wider than a
    /// quarter of the voxel asked for (`THICK_OF_VOXEL`): above one half the
    /// strands are not fibres at the volume's scale (a splat by centre would
    /// shrink them to their centres, and too few fill a voxel for its random
    /// medium) and the far hair stays the clusters' (`model` says which ran).
    pub thick_fraction: f32,
    /// Why the far hair is the clusters' although `gi.far` asked for the
    /// volume; absent when it ran as asked.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fallback: Option<String>,
}

/// A strand wider than this part of the voxel is thick: fewer than four of
/// them side by side fill a voxel across, and the volume's statistics (a
/// random medium of fibres thin at its scale, each splatted by its centre)
/// do not hold. Measured on strands 0.4–0.6 of the voxel wide (400 locks as
/// wide as their spacing, `make_groom.py --style locks`): hair AO bias
/// +0.015 with the volume, +0.001 with the clusters; the example grooms'
/// strands are at most 0.1 of theirs.
const THICK_OF_VOXEL: f32 = 0.25;

/// The part of `hair`'s strand area in pieces wider than `voxel`.
fn thick_fraction(hair: &NearHair, voxel: f32) -> f32 {
    let (mut thick, mut total) = (0.0f64, 0.0f64);
    for (&a, &l) in hair.area.iter().zip(&hair.length) {
        if a > 0.0 && l > 0.0 && a.is_finite() {
            total += a as f64;
            if a > voxel * l {
                thick += a as f64;
            }
        }
    }
    if total > 0.0 {
        (thick / total) as f32
    } else {
        0.0
    }
}

/// The fibre volume's grid: voxels of `far_voxel` near radii about every
/// piece of `hair`, larger where that would make more than `far_max_voxels`
/// (empty when the hair has no valid piece).
fn hair_grid(hair: &NearHair, params: &GiParams) -> volume::VoxelGrid {
    let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
    for (j, &p) in hair.p.iter().enumerate() {
        if hair.length[j] > 0.0 && p.is_finite() {
            lo = lo.min(p);
            hi = hi.max(p);
        }
    }
    let max_voxels = params.far_max_voxels as usize;
    let h = volume::VoxelGrid::edge_within(lo, hi, params.far_voxel * hair.radius, 2, max_voxels);
    volume::VoxelGrid::around(lo, hi, h, 2, max_voxels).unwrap_or(volume::VoxelGrid {
        origin: Vec3::ZERO,
        h: 1.0,
        n: [0, 0, 0],
    })
}

/// The lit hair surfels of `surfels` on `grid`: what the fibre volume's
/// voxels and the near field's pieces radiate.
fn hair_radiance(surfels: &Surfels, grid: volume::VoxelGrid) -> volume::RadianceGrid {
    // The hair surfels direct lighting lit: those with a normal (not the
    // rows the filter dropped inside the hair, `direct::Facing::of`).
    let rows: Vec<usize> = (0..surfels.len()).filter(|&i| surfels.two_sided[i] && surfels.n[i] != Vec3::ZERO).collect();
    let pick = |v: &[Vec3]| rows.iter().map(|&i| v[i]).collect::<Vec<Vec3>>();
    let area: Vec<f32> = rows.iter().map(|&i| surfels.area[i]).collect();
    let side: Vec<Side> = rows.iter().map(|&i| surfels.side_of(i)).collect();
    volume::RadianceGrid::build(
        grid,
        volume::LitHair {
            p: &pick(&surfels.p),
            area: &area,
            radiosity: &pick(&surfels.radiosity),
            side: &side,
        },
    )
}

/// Builds the fibre volume of `hair`, sweeps it along the shared directions
/// for every receiver, and returns the far field, its taps onto the
/// micro-buffer, the octree of the meshes alone (what the gather still
/// traverses) and the stats.
#[allow(clippy::too_many_arguments)]
fn far_volume(
    surfels: &Surfels,
    hair: &NearHair,
    grid: volume::VoxelGrid,
    radiance: Option<volume::RadianceGrid>,
    receivers: &Receivers,
    layout: &CubeLayout,
    params: &GiParams,
    want_color: bool,
) -> (sweep::FarField, Option<sweep::FarField>, sweep::FarTaps, Octree, FarStats) {
    let t_tree = Instant::now();
    let mesh_tree = Octree::build(&surfels.select(|i| !surfels.two_sided[i]));
    let mesh_tree_seconds = t_tree.elapsed().as_secs_f64();
    let t0 = Instant::now();
    let vol = volume::FibreVolume::build(grid, hair, radiance.as_ref());
    // The dense radiance grid is not needed past the voxels' records (0.5 GB
    // at 30,000 × 400 beside the far field the sweeps fill).
    drop(radiance);
    let volume_seconds = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let dirs = CubeLayout::new(params.far_resolution.clamp(1, 64) as usize);
    let color_dirs = (want_color && params.far_color_resolution < params.far_resolution).then(|| CubeLayout::new(params.far_color_resolution.max(1) as usize));
    let bias = params.bias.max(0.0);
    let x: Vec<Vec3> = receivers
        .p
        .iter()
        .zip(&receivers.n)
        .map(|(&p, &n)| p + n.normalize_or_zero() * bias)
        .collect();
    let far = sweep::far_field(&vol, &dirs, color_dirs.as_ref(), &x, hair.radius, want_color);
    let sweep_seconds = t1.elapsed().as_secs_f64();
    let t3 = Instant::now();
    let mesh_far = (params.far_meshes == FarMeshes::Maps && !mesh_tree.p.is_empty()).then(|| meshmap::mesh_far(&mesh_tree, &dirs, color_dirs.as_ref(), &x, &receivers.n, hair.radius, want_color));
    let mesh_map_seconds = t3.elapsed().as_secs_f64();
    let taps = sweep::FarTaps::with_color(layout, &dirs, color_dirs.as_ref().unwrap_or(&dirs));
    let stats = FarStats {
        model: FarModel::Volume,
        directions: dirs.n_pixels(),
        color_directions: if want_color { far.n_color_dirs } else { 0 },
        voxel: grid.h,
        grid: grid.n,
        occupied: vol.n_occupied,
        unlit: vol.n_unlit,
        start: hair.radius,
        volume_seconds,
        sweep_seconds,
        meshes: if mesh_far.is_some() { FarMeshes::Maps } else { FarMeshes::Clusters },
        mesh_map_seconds,
        mesh_tree_seconds,
        thick_fraction: 0.0,
        fallback: None,
    };
    (far, mesh_far, taps, mesh_tree, stats)
}

/// What [`gi`] returns, one entry per receiver.
#[derive(Clone, Debug, Default)]
pub struct GiOutput {
    /// Cosine-weighted occluded fraction of the cone: 0 open, 1 fully occluded.
    pub ao: Vec<f32>,
    /// Colour bleeding: cosine-weighted incoming radiance (irradiance / π)
    /// from the surfels' radiosity where they cover the micro-buffer. The
    /// dome lights are not in it (see `environment`). Multiply by the
    /// receiver's albedo for its outgoing radiance. `None` when there are no
    /// lights.
    pub indirect: Option<Vec<Vec3>>,
    /// The dome lights' radiance through the unoccluded directions,
    /// cosine-weighted, irradiance / π like `indirect` (for a constant dome
    /// of radiance L: L·(1 − AO)). `Some` only when there is a DomeLight.
    /// A renderer that lights the hair with the dome itself does not need it.
    pub environment: Option<Vec<Vec3>>,
    /// Unit mean unoccluded direction (the normal when fully occluded);
    /// `Some` when [`GiParams::bent_normals`].
    pub bent_normal: Option<Vec<Vec3>>,
    pub stats: GiStats,
}

/// Fills `surfels.radiosity` with the outgoing diffuse radiance from direct
/// light, `albedo / π · E`, shadowed by all surfels. For a disc (meshes, hair
/// without strands) E is the irradiance from `lights` over the front
/// hemisphere of its normal; for a strand piece (a surfel with a tangent)
/// the mean irradiance over the circumference of a round Lambertian strand,
/// `E₀ · sin θ / π` from light at θ to the strand, from every side, which is
/// what the strand reflects averaged over the directions it is seen from,
/// and [`Surfels::side`]. A surfel without a normal (a hair row the filter
/// dropped inside the hair) is not lit: radiosity 0.
///
/// Light units: `color` of a distant light is the irradiance on a surface
/// facing it; of sphere and dome lights the emitted radiance. Shadows: rays
/// through the octree against every disc (both sides block), the surfel's
/// own disc skipped, origin moved by `bias` along the normal. A sharp distant
/// light takes one ray; soft distant (angle > 0), sphere and dome lights
/// `light_samples` deterministic stratified rays (Vogel spiral, rotated per
/// surfel by a hash of its index).
pub fn direct_lighting(surfels: &mut Surfels, lights: &[Light], params: &GiParams) {
    direct::direct_lighting(surfels, lights, params)
}

fn gather_cfg<'a>(params: &GiParams, layout: &'a CubeLayout, env: Option<&'a [Vec3]>, want_color: bool, near: Option<Near<'a>>) -> GatherCfg<'a> {
    GatherCfg {
        layout,
        exact: params.mode == GiMode::Exact,
        max_solid_angle: params.max_solid_angle.max(0.0),
        bias: params.bias.max(0.0),
        max_distance: params.max_distance.filter(|d| *d > 0.0).unwrap_or(f32::INFINITY),
        falloff: params.falloff,
        falloff_power: params.falloff_power,
        cos_cone: params.cone_angle.clamp(0.0, 90.0).to_radians().cos(),
        clamp: params.clamp,
        sort_bleeding: params.sort_bleeding,
        env,
        want_color,
        want_bent: params.bent_normals,
        near,
        far: None,
        mesh_reach: f32::INFINITY,
    }
}

/// Gathers at every point, in parallel, results in input order; with a far
/// field, point i's is `far`'s receiver i.
#[allow(clippy::too_many_arguments)]
fn gather_all(tree: &Octree, cfg: &GatherCfg, p: &[Vec3], n: &[Vec3], own: &(dyn Fn(usize) -> Own + Sync), far: Option<&sweep::FarField>, mesh_far: Option<&sweep::FarField>, progress: Option<&dyn Progress>) -> Vec<GatherOut> {
    let total = p.len();
    let chunk = (total / 100).max(1024);
    // In space order: neighbours in turn read the same near pieces and
    // tree nodes from cache. Each result is its receiver's alone, so the
    // order changes nothing but the time.
    let order = crate::spatial::morton_order(p);
    let mut out = vec![GatherOut::default(); total];
    let mut start = 0;
    while start < total {
        let end = (start + chunk).min(total);
        let part: Vec<GatherOut> = order[start..end]
            .par_iter()
            .map_init(|| Scratch::new(cfg.layout), |s, &i| {
                let i = i as usize;
                let mesh = mesh_far.map(|m| MeshSample { t: m.t_of(i), l: m.l_of(i), a: m.a_of(i) });
                gather(tree, cfg, p[i], n[i], own(i), far.map(|f| FarSample { t: f.t_of(i), l: f.l_of(i), a: f.a_of(i), mesh }), s)
            })
            .collect();
        for (&i, o) in order[start..end].iter().zip(part) {
            out[i as usize] = o;
        }
        start = end;
        if let Some(pr) = progress {
            pr.update("gi", start, total);
        }
    }
    out
}

/// Ambient occlusion, colour bleeding and (optionally) bent normals at every
/// receiver. `surfels.radiosity` must already hold the direct light
/// ([`direct_lighting`]); `lights` are used for the dome lights' radiance in
/// unoccluded directions (`environment`) and to decide whether colour is
/// wanted at all.
///
/// A receiver is not occluded by the surfel it sits on: it is moved `bias`
/// along its normal, and a disc through the receiver with the receiver's
/// normal lies wholly below its horizon.
///
/// Deterministic whatever the thread count. Calls
/// `progress.update("gi", done, total)` about a hundred times.
///
/// # Panics
/// If `receivers.n` and `receivers.p`, or the columns of `surfels`, differ in
/// length.
pub fn gi(surfels: &Surfels, receivers: &Receivers, lights: &[Light], params: &GiParams, progress: &dyn Progress) -> GiOutput {
    gi_near(surfels, None, receivers, lights, params, progress)
}

/// [`gi`] with a near field: every receiver sees the strands of `near`
/// within its radius instead of the decimated strand surfels there (a hair
/// receiver not its own strand, `Receivers::strand`).
pub fn gi_near(surfels: &Surfels, near: Option<&NearHair>, receivers: &Receivers, lights: &[Light], params: &GiParams, progress: &dyn Progress) -> GiOutput {
    let ns = surfels.p.len();
    assert!(
        surfels.n.len() == ns && surfels.area.len() == ns && surfels.albedo.len() == ns && surfels.radiosity.len() == ns && surfels.two_sided.len() == ns,
        "gi: surfel columns differ in length (p {}, n {}, area {}, albedo {}, radiosity {}, two_sided {})",
        ns,
        surfels.n.len(),
        surfels.area.len(),
        surfels.albedo.len(),
        surfels.radiosity.len(),
        surfels.two_sided.len()
    );
    assert_eq!(receivers.p.len(), receivers.n.len(), "gi: receivers have {} positions but {} normals", receivers.p.len(), receivers.n.len());
    let want_color = !lights.is_empty();
    let layout = CubeLayout::new(params.resolution.clamp(1, 256) as usize);
    let env = env::env_per_pixel(lights, &layout);

    // The octree of every surfel: what the cluster gather traverses, and
    // what extra bounces gather from; with the far hair as a volume and one
    // bounce, only the meshes' tree is needed (`far_volume`).
    let bounces = params.bounces.max(1);
    let thick = near.map_or(0.0, |h| thick_fraction(h, THICK_OF_VOXEL * params.far_voxel * h.radius));
    // The sweeps run to the grid's edge at full weight: a distance limit or
    // an exponential falloff is the clusters' to honour.
    let limited = params.max_distance.is_some_and(|d| d > 0.0 && d.is_finite()) || params.falloff == Falloff::Exponential;
    let volume_far = params.far == FarModel::Volume && near.is_some_and(|h| h.radius > 0.0 && !h.is_empty()) && thick <= 0.5 && !limited;
    let extra_bounces = want_color && bounces > 1 && ns > 0;
    let t0 = Instant::now();
    let mut tree = if volume_far && !extra_bounces { Octree::build(&Surfels::default()) } else { Octree::build(surfels) };
    let mut build_seconds = t0.elapsed().as_secs_f64();

    // Extra bounces: gather at the surfels (no dome: direct lighting already
    // holds it) and add the reflected part to the direct radiosity.
    let t1 = Instant::now();
    if extra_bounces {
        let cfg = gather_cfg(params, &layout, None, true, None);
        let mut radiosity = surfels.radiosity.clone();
        let nobody = |_: usize| Own { strand: u64::MAX, radiosity: Vec3::ZERO };
        for _ in 1..bounces {
            let g = gather_all(&tree, &cfg, &surfels.p, &surfels.n, &nobody, None, None, None);
            for i in 0..ns {
                radiosity[i] = surfels.radiosity[i] + surfels.albedo[i] * g[i].indirect;
            }
            tree.set_radiosity(&radiosity);
        }
    }
    let bounce_seconds = t1.elapsed().as_secs_f64();

    let t2 = Instant::now();
    // The gather reads the near pieces in space order (a receiver's pieces
    // and its neighbours' share cache lines, not one line per strand a
    // piece), the index over them; the volume and the joints of strands
    // read them as given, strand by strand.
    let near_index = near.filter(|h| h.radius > 0.0 && !h.is_empty()).map(|h| {
        let order = crate::spatial::morton_order(&h.p);
        let spatial = h.permuted(&order);
        let index = crate::spatial::PointIndex::new(&spatial.p);
        (h, spatial, order, index)
    });
    // What the near pieces radiate: the lit hair about them (a receiver's
    // own radiosity, lit about its filter normal, is neither a mesh's nor
    // that of the strands round a hair point).
    let t_rad = Instant::now();
    let grid = near_index.as_ref().map(|(hair, ..)| hair_grid(hair, params));
    let radiance = grid.filter(|_| want_color).map(|g| hair_radiance(surfels, g));
    let near_colour: Vec<(Vec3, Side)> = match (&near_index, &radiance) { (Some((_, spatial, ..)), Some(r)) => spatial.p.par_iter().map(|&p| r.at(p)).collect(), _ => Vec::new() };
    let near_radiance_seconds = t_rad.elapsed().as_secs_f64();
    // Only the fibre volume still reads it.
    let radiance = radiance.filter(|_| volume_far);
    let mut cfg = gather_cfg(params, &layout, env.as_deref(), want_color, near_index.as_ref().map(|(hair, spatial, order, index)| Near { hair: spatial, index, radiance: &near_colour, joints_from: Some((hair, order)) }));
    let own = |i: usize| Own {
        strand: receivers.strand.get(i).copied().unwrap_or(u64::MAX),
        radiosity: receivers.self_radiosity.get(i).copied().unwrap_or(Vec3::ZERO),
    };
    let fallback = (params.far == FarModel::Volume && !volume_far).then_some(
        if limited {
            "gi.max_distance or an exponential falloff is set (the volume's sweeps are not limited)"
        } else if thick > 0.5 {
            "more than half the strand area is in strands wider than a quarter of the voxel"
        } else {
            "no near field (gi.near_field off, or no hair)"
        },
    );
    let mut far_stats = FarStats { model: FarModel::Clusters, thick_fraction: thick, fallback: fallback.map(str::to_string), ..Default::default() };
    // The tree the gather traversed: (surfels, nodes, depth).
    let mut traversed = (tree.p.len(), tree.nodes.len(), tree.depth);
    let mut g = match near_index.as_ref().filter(|_| volume_far) {
        Some((hair, ..)) => {
            // The hair beyond the near field is the fibre volume's; the
            // gather's tree holds the meshes only.
            let (far, mesh_far, taps, mesh_tree, st) = far_volume(surfels, hair, grid.expect("a near field has a grid"), radiance, receivers, &layout, params, want_color);
            build_seconds += st.mesh_tree_seconds;
            far_stats = FarStats { thick_fraction: thick, fallback: None, ..st };
            traversed = (mesh_tree.p.len(), mesh_tree.nodes.len(), mesh_tree.depth);
            cfg.far = Some(&taps);
            cfg.max_solid_angle = params.mesh_max_solid_angle.max(0.0);
            if mesh_far.is_some() {
                cfg.mesh_reach = hair.radius;
            }
            gather_all(&mesh_tree, &cfg, &receivers.p, &receivers.n, &own, Some(&far), mesh_far.as_ref(), Some(progress))
        }
        None => gather_all(&tree, &cfg, &receivers.p, &receivers.n, &own, None, None, Some(progress)),
    };
    // The receiver's own bundle is nearest of all: it hides the rest.
    for (i, &tau) in receivers.self_depth.iter().enumerate().take(g.len()) {
        if tau > 0.0 {
            let t = (-tau).exp();
            let o = &mut g[i];
            o.ao = 1.0 - t * (1.0 - o.ao);
            let own = receivers.self_radiosity.get(i).copied().unwrap_or(Vec3::ZERO);
            o.indirect = o.indirect * t + own * (1.0 - t);
            o.environment *= t;
        }
    }
    let gather_seconds = t2.elapsed().as_secs_f64();

    let nr = g.len().max(1) as f64;
    let stats = GiStats {
        mode: params.mode,
        n_surfels: ns,
        n_surfels_used: traversed.0,
        n_receivers: receivers.p.len(),
        n_nodes: traversed.1,
        octree_depth: traversed.2,
        n_pixels: layout.n_pixels(),
        has_environment: env.is_some(),
        bounces,
        mean_clusters: g.iter().map(|o| o.n_clusters as f64).sum::<f64>() / nr,
        mean_discs_raster: g.iter().map(|o| o.n_discs_raster as f64).sum::<f64>() / nr,
        mean_discs_splat: g.iter().map(|o| o.n_discs_splat as f64).sum::<f64>() / nr,
        mean_culled: g.iter().map(|o| o.n_culled as f64).sum::<f64>() / nr,
        mean_strands: g.iter().map(|o| o.n_strands as f64).sum::<f64>() / nr,
        mean_near: g.iter().map(|o| o.n_near as f64).sum::<f64>() / nr,
        mean_near_raster: g.iter().map(|o| o.n_strands_raster as f64).sum::<f64>() / nr,
        far: far_stats,
        build_seconds,
        bounce_seconds,
        near_radiance_seconds,
        gather_seconds,
    };
    GiOutput {
        ao: g.iter().map(|o| o.ao).collect(),
        indirect: want_color.then(|| g.iter().map(|o| o.indirect).collect()),
        environment: env.is_some().then(|| g.iter().map(|o| o.environment).collect()),
        bent_normal: params.bent_normals.then(|| g.iter().map(|o| o.bent).collect()),
        stats,
    }
}
