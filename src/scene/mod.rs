//! Scene files: the TOML schema, defaults, overrides and validation.
//!
//! Every parameter is declared once here, as a field of [`Scene`]; the scene file, the `--set
//! key=value` overrides and the resolved scene written into each run folder all go through it.
//! Unknown keys and wrong types are rejected by serde (`deny_unknown_fields`) with the file, line
//! and key; [`Scene::validate`] checks values (positive densities, regions inside the domain, ...).

mod errors;
pub mod fill;
mod overrides;
mod validate;

use errors::with_hint;
pub use errors::SceneError;
use overrides::{apply_override, override_origin};

use crate::particles::kernel::{BulkDivergence, ElasticKernel};
pub use crate::solver::config::{Backend, Formulation, PetscSettings, SchurInnerKind, Solver};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Largest scene file [`Scene::load`] reads.
pub const MAX_SCENE_BYTES: u64 = 16 << 20;

/// The text of a scene file (`file` names it in errors): at most [`MAX_SCENE_BYTES`], UTF-8.
pub fn read_scene_text(path: &Path, file: &str) -> Result<String, SceneError> {
    use std::io::Read;
    let io = |error| SceneError::Io {
        file: file.into(),
        error,
    };
    let mut bytes = vec![];
    // `take`: a device or pipe reports length 0 whatever it holds
    std::fs::File::open(path)
        .map_err(io)?
        .take(MAX_SCENE_BYTES + 1)
        .read_to_end(&mut bytes)
        .map_err(io)?;
    if bytes.len() as u64 > MAX_SCENE_BYTES {
        return Err(SceneError::TooLarge { file: file.into() });
    }
    String::from_utf8(bytes).map_err(|e| {
        let bytes = e.as_bytes();
        let at = e.utf8_error().valid_up_to();
        let valid = std::str::from_utf8(&bytes[..at]).unwrap_or_default();
        let last_line = valid.rsplit('\n').next().unwrap_or_default();
        SceneError::NotUtf8 {
            file: file.into(),
            byte: bytes[at],
            line: valid.matches('\n').count() + 1,
            column: last_line.chars().count() + 1,
        }
    })
}

fn d_attraction() -> f64 {
    3.5
}
fn d_pressure() -> f64 {
    1.75
}
fn d_viscosity() -> f64 {
    3.5
}
fn d_layers() -> usize {
    4
}

/// Default cap on the particles a scene may create (and on its neighbour-search cells), checked
/// from the shapes' bounding boxes before anything is allocated; the scene key `max_particles`
/// (e.g. `--set max_particles=50000000`) raises it.
pub const DEFAULT_MAX_PARTICLES: u64 = 10_000_000;

/// Most time steps a scene may ask for (`end_time / dt`).
pub const MAX_STEPS: f64 = 1e10;

/// Largest kernel radius ratio `R/l` accepted: neighbour lists grow as `(R/l)^dim`, and the
/// method is used at 1.75 to 3.5.
pub const MAX_KERNEL_RATIO: f64 = 20.0;

/// A whole scene (one TOML file).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Scene {
    /// Spatial dimension, 2 or 3.
    pub dim: usize,
    /// Particle spacing `l` (m); every particle sits on the lattice of this spacing.
    pub spacing: f64,
    /// Time step (s).
    pub dt: f64,
    /// Simulated end time (s).
    pub end_time: f64,
    /// Gravity vector (m/s²), `dim` components; absent or zero means no gravity pass.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gravity: Option<Vec<f64>>,
    /// Kernel radii as multiples of the spacing (method.md §1.2).
    #[serde(default)]
    pub kernel: KernelRatios,
    /// The simulation box.
    pub domain: Domain,
    /// Fluid phases.
    #[serde(default, rename = "phase")]
    pub phases: Vec<Material>,
    /// Wall groups.
    #[serde(default, rename = "wall", skip_serializing_if = "Vec::is_empty")]
    pub walls: Vec<Wall>,
    /// Fluid fill regions, applied in order; a later region overrides an earlier one.
    #[serde(default, rename = "region")]
    pub regions: Vec<Region>,
    /// Surface-tension weights `β[a][b]` between named phases/walls (method.md §5); default 1.
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub interaction: std::collections::BTreeMap<String, std::collections::BTreeMap<String, f64>>,
    /// Output settings.
    #[serde(default)]
    pub output: Output,
    /// Linear solver settings.
    #[serde(default)]
    pub solver: Solver,
    /// Refuse the scene if it would create more particles (or neighbour-search cells) than
    /// this; default [`DEFAULT_MAX_PARTICLES`].
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "whole_number"
    )]
    pub max_particles: Option<u64>,
    /// Which form of MPH-I: mphflow's (default) or the published one.
    #[serde(default, skip_serializing_if = "Method::is_default")]
    pub method: Method,
    /// What loading changed on its own (e.g. the domain grown to hold a tank's layers); `check`
    /// prints these.
    #[serde(skip)]
    pub notes: Vec<String>,
}

/// A count written as an integer or as a whole float (`max_particles = 1e12`).
fn whole_number<'de, De: serde::Deserializer<'de>>(d: De) -> Result<Option<u64>, De::Error> {
    struct Whole;
    impl serde::de::Visitor<'_> for Whole {
        type Value = u64;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("a whole number, e.g. 50000000 or 5e7")
        }
        fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<u64, E> {
            Ok(v)
        }
        fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<u64, E> {
            u64::try_from(v)
                .map_err(|_| E::custom(format!("must be a whole number of at least 0, got {v}")))
        }
        fn visit_f64<E: serde::de::Error>(self, v: f64) -> Result<u64, E> {
            // 2^64 is the first float above u64::MAX
            if v >= 0.0 && v.fract() == 0.0 && v < 18_446_744_073_709_551_616.0 {
                Ok(v as u64)
            } else {
                Err(E::custom(format!(
                    "must be a whole number of at least 0, e.g. 50000000 or 5e7, got {v}"
                )))
            }
        }
    }
    d.deserialize_any(Whole).map(Some)
}

/// Kernel radius ratios `R/l` (method.md §1.2).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct KernelRatios {
    /// Attraction (surface tension) radius `R_A / l`; also `R_G / l`.
    #[serde(default = "d_attraction")]
    pub attraction: f64,
    /// Pressure radius `R_P / l`.
    #[serde(default = "d_pressure")]
    pub pressure: f64,
    /// Viscosity radius `R_V / l`.
    #[serde(default = "d_viscosity")]
    pub viscosity: f64,
    /// How the viscous pair coefficient is normalised (`"lattice"`, mphflow's form, or
    /// `"continuum"`, the published form's); unset, `[method] form` decides.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub viscosity_normalisation: Option<ViscosityNormalisation>,
    /// Kernel of the elastic potential ([`ElasticKernel`]): `"pressure"` (unset: both forms,
    /// the published method) or the opt-in `"gaussian"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub elastic: Option<ElasticKernel>,
    /// Width `h_e / l` of the Gaussian elastic kernel (2.0 unless set).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub elastic_width: Option<f64>,
    /// Cut-off `R_E / l` of the Gaussian elastic kernel (6.0 unless set).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub elastic_radius: Option<f64>,
    /// Stiffness `α = κ_s / κ` of the Gaussian kernel's particle-scale stabiliser
    /// (`Kernels::with_elastic_stabiliser`; 0, off, unless set). Left out of the resolved
    /// scene while unset, so the scene hashes of earlier Gaussian runs hold.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub elastic_stabiliser: Option<f64>,
    /// The bulk term's divergence measure ([`BulkDivergence`]): `"plain"` (unset: both forms,
    /// the published method) or the opt-in `"isotropic"`. Left out of the resolved scene while
    /// unset, so earlier scene hashes hold.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub divergence: Option<BulkDivergence>,
    /// Stiffness `β = κ_c / κ` of the opt-in repulsive core (`Kernels::with_repulsive_core`;
    /// off unless set). Left out of the resolved scene while unset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub core: Option<f64>,
    /// Radius `r_c / l` of the repulsive core ([`CORE_RADIUS`] unless set; needs `core`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub core_radius: Option<f64>,
}

/// Default `kernel.core_radius` (`r_c / l`): held pairs sit near 0.7 l, and the core's damping
/// (to 1.2 r_c = 0.9 l) stays clear of a lattice's nearest neighbours, even compressed by a
/// percent. Measured in Hysing 1 at 25 per diameter (issue 14): 0.65 lets the gas pair below
/// 0.7 l, 0.8 and 0.9 slow the bubble at t = 0.5 by 1 % and 20 % more than 0.75.
pub const CORE_RADIUS: f64 = 0.75;

/// Default `kernel.elastic_width` (`h_e / l`).
pub const ELASTIC_WIDTH: f64 = 2.0;
/// Default `kernel.elastic_radius` (`R_E / l`).
pub const ELASTIC_RADIUS: f64 = 6.0;

impl KernelRatios {
    /// The normalisation in force (resolved from the form at load).
    pub fn viscosity_normalisation(&self) -> ViscosityNormalisation {
        self.viscosity_normalisation.unwrap_or_default()
    }

    /// The elastic kernel in force.
    pub fn elastic(&self) -> ElasticKernel {
        self.elastic.unwrap_or(ElasticKernel::Pressure)
    }

    /// `R_E / l` of the elastic kernel in force (`R_P / l` for the pressure kernel).
    pub fn elastic_reach(&self) -> f64 {
        match self.elastic() {
            ElasticKernel::Pressure => self.pressure,
            ElasticKernel::Gaussian => self.elastic_radius.unwrap_or(ELASTIC_RADIUS),
        }
    }

    /// `R_max / l = max(R_A, 2 R_P, R_V, R_E) / l`, the neighbour-list radius (method.md §1.2
    /// with the elastic kernel's reach added).
    pub fn max_reach(&self) -> f64 {
        crate::particles::kernel::max_reach(
            self.attraction,
            self.pressure,
            self.viscosity,
            self.elastic_reach(),
        )
    }
}

/// `[method]`: which form of MPH-I a scene runs.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Method {
    /// `"mphflow"` (default) or `"published"`.
    #[serde(default)]
    pub form: Form,
}

impl Method {
    fn is_default(&self) -> bool {
        *self == Method::default()
    }
}

/// The form of MPH-I (issue 12).
///
/// `published` is the method as Kondo et al. publish it and as their reference implementation
/// runs it; `mphflow` (the default) departs from it in the switches [`Form::switches`] lists,
/// each a scene key of its own that, when set, overrides the form:
///
/// | switch | `mphflow` | `published` |
/// |---|---|---|
/// | `wall.viscous_boundary` ([`ViscousBoundary`]) | `mirror` | `plain` |
/// | `kernel.viscosity_normalisation` ([`ViscosityNormalisation`]) | `lattice` | `continuum` |
///
/// `kernel.elastic = "gaussian"` ([`ElasticKernel`], issue 14) is an opt-in outside both forms
/// for now; `check` lists it as a departure from either.
///
/// Both forms keep two corrections of the reference implementation that are defects of the
/// implementation, not part of the method (method.md §9): the diffuse-interface force uses the
/// corrected `a_j`, and walls rotate with the corrected rotation. A scene without `[method]` is
/// the `mphflow` form, and its resolved TOML has no `[method]` table, so scenes and checkpoints
/// written before the key existed keep their scene hash and resume as the form they ran with.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Form {
    /// mphflow's corrections of the method (the default).
    #[default]
    Mphflow,
    /// The published MPH-I, as its reference implementation runs it.
    Published,
}

impl Form {
    /// `(key, value in this form)` of every switch that separates the two forms.
    pub fn switches(self) -> [(&'static str, &'static str); 2] {
        match self {
            Form::Mphflow => [
                ("wall.viscous_boundary", "mirror"),
                ("kernel.viscosity_normalisation", "lattice"),
            ],
            Form::Published => [
                ("wall.viscous_boundary", "plain"),
                ("kernel.viscosity_normalisation", "continuum"),
            ],
        }
    }

    fn viscous_boundary(self) -> ViscousBoundary {
        match self {
            Form::Mphflow => ViscousBoundary::Mirror,
            Form::Published => ViscousBoundary::Plain,
        }
    }

    fn viscosity_normalisation(self) -> ViscosityNormalisation {
        match self {
            Form::Mphflow => ViscosityNormalisation::Lattice,
            Form::Published => ViscosityNormalisation::Continuum,
        }
    }

    /// The name in scenes.
    pub fn name(self) -> &'static str {
        match self {
            Form::Mphflow => "mphflow",
            Form::Published => "published",
        }
    }
}

/// The constant `C_v` in the viscous pair coefficient `c_ij = C_v μ_ij (-w_v'(r))/r`
/// (method.md §3.1, which gives `C_v = 2(d+2)`).
///
/// **Decision (departs from the reference).** `2(d+2)` makes the neighbour sum equal
/// `μ(∇²u + 2∇∇·u)` only when the sum is replaced by a continuum integral. On the particle
/// lattice the sum falls short: a simple shear sees `0.9404 μ` in 2D and `0.9788 μ` in 3D at
/// `R_V = 3.5 l` (the shear-wave case of `mphflow validate` measures 0.935 in 2D), so every
/// viscous time scale came out 6 % slow. The default therefore divides `2(d+2)` by that lattice
/// shear moment, computed like the reference densities `N_0` of method.md §1.3 (a lattice sum,
/// `Kernels::viscous_lattice_moment`). This is one positive constant per scene, so `K` stays
/// symmetric positive semi-definite and the dissipation function, energy decay and the
/// conservation laws are untouched. `"continuum"` keeps the reference's constant for
/// comparisons with it; the published form ([`Form`]) sets it.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum ViscosityNormalisation {
    /// `C_v = 2(d+2) / (lattice shear moment)`: the lattice sees the viscosity it is given.
    #[default]
    Lattice,
    /// `C_v = 2(d+2)`, the continuum constant of the reference.
    Continuum,
}

impl Default for KernelRatios {
    fn default() -> Self {
        KernelRatios {
            attraction: d_attraction(),
            pressure: d_pressure(),
            viscosity: d_viscosity(),
            viscosity_normalisation: None,
            elastic: None,
            elastic_width: None,
            elastic_radius: None,
            elastic_stabiliser: None,
            divergence: None,
            core: None,
            core_radius: None,
        }
    }
}

/// Axis-aligned simulation box.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Domain {
    /// Lower corner (m).
    pub min: Vec<f64>,
    /// Upper corner (m).
    pub max: Vec<f64>,
    /// Periodic per axis (default: none). A non-periodic axis has no wrap; a particle leaving
    /// the box there is an error.
    #[serde(default)]
    pub periodic: Vec<bool>,
}

/// The five material parameters of a phase or a wall group (SI units).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Material {
    /// Name used by regions and `[interaction]`.
    pub name: String,
    /// Density ρ (kg/m³), > 0.
    pub density: f64,
    /// Shear viscosity μ (Pa s), ≥ 0.
    #[serde(default)]
    pub shear_viscosity: f64,
    /// Bulk modulus κ (Pa), ≥ 0.
    #[serde(default)]
    pub bulk_modulus: f64,
    /// Bulk viscosity λ (Pa s), ≥ 0.
    #[serde(default)]
    pub bulk_viscosity: f64,
    /// Surface tension σ (N/m) of a flat free surface of this type, ≥ 0 (method.md §5).
    #[serde(default)]
    pub surface_tension: f64,
    /// A uniform body force per unit volume `f` (N/m³, `dim` components) on this phase's
    /// particles, beside gravity: `F_i += V f` ([`crate::effects::BodyForce`]). A `[[phase]]`
    /// key (walls do not move); absent or zero means no body-force pass.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub body_force: Option<Vec<f64>>,
}

/// A primitive on which lattice particles are selected.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(tag = "shape", rename_all = "lowercase", deny_unknown_fields)]
pub enum Shape {
    /// Axis-aligned box `[min, max]`.
    Box { min: Vec<f64>, max: Vec<f64> },
    /// Disk (2D) or ball (3D).
    #[serde(alias = "sphere")]
    Circle { center: Vec<f64>, radius: f64 },
    /// 3D cylinder along `axis` (0, 1 or 2) between `start` and `end` along that axis; in 2D a
    /// cylinder is a disk.
    Cylinder {
        center: Vec<f64>,
        radius: f64,
        axis: usize,
        start: f64,
        end: f64,
    },
    /// A closed tank: interior box `[min, max]` surrounded by the wall's `layers` of particles,
    /// except on the faces named in `open` (e.g. `["+y"]`).
    Tank {
        min: Vec<f64>,
        max: Vec<f64>,
        #[serde(default)]
        open: Vec<String>,
    },
}

/// How wall particles enter the viscous term (method.md §3.1, §6).
///
/// Decision: `mirror` in mphflow's form (the default, [`Form`]), `plain` in the published
/// form. With `plain` (the reference's choice) a wall particle enters
/// `c_ij (e·u_ij)²` with its own velocity, so a fluid layer next to a wall at rest is pulled back
/// only by wall particles that do not move, not by the negative extrapolated velocity a linear
/// profile would have there: the no-slip point sits inside the wall and the first fluid rows slip
/// (E1 Poiseuille was 5–11 % of `u_max` off at 20 particles across, validation.md §5.1).
/// `mirror` uses Morris, Fox & Zhu 1997's extrapolated wall velocity
/// `u_j = V_w - (d_j/d_i)(u_i - V_w)` (`d`: distance to the wall surface), which scales the pair
/// coefficient by `1 + d_j/d_i`, with `d_i` held at no less than `l/2`. Morris caps the factor at
/// 1.5 for his explicit scheme; the implicit solve needs no cap. Measured on quick E1 (20
/// particles across, τ ≤ 0.2): 2.6–4.7 % of `u_max` with Morris's cap, 1.1–1.7 % with a cap of 2,
/// 0.4 % without. The factor is
/// positive, so `K` stays symmetric positive semi-definite and the dissipation function
/// (method.md §7) keeps its form with the scaled coefficient: the energy cannot grow.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum ViscousBoundary {
    /// Extrapolated (mirrored) wall velocity: no slip at the wall surface.
    #[default]
    Mirror,
    /// The wall particle's own velocity (the reference MPH-I).
    Plain,
}

/// A named wall group: material, geometry, layers and motion.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Wall {
    /// Name used by `[interaction]`.
    pub name: String,
    /// Density ρ (kg/m³), > 0; walls are full pressure and surface-tension participants.
    pub density: f64,
    /// Shear viscosity μ (Pa s); 0 gives a free-slip (frictionless) wall.
    #[serde(default)]
    pub shear_viscosity: f64,
    /// Bulk modulus κ (Pa).
    #[serde(default)]
    pub bulk_modulus: f64,
    /// Bulk viscosity λ (Pa s).
    #[serde(default)]
    pub bulk_viscosity: f64,
    /// Surface tension σ (N/m).
    #[serde(default)]
    pub surface_tension: f64,
    /// Geometry the wall particles fill.
    pub geometry: Shape,
    /// Layers of particles for a `tank` geometry; `check` warns if `layers * l < max(R_A, R_P, R_E)`.
    #[serde(default = "d_layers")]
    pub layers: usize,
    /// How the wall's particles enter the viscous term: `mirror` (mphflow's form) or `plain`
    /// (the published form's); unset, `[method] form` decides.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub viscous_boundary: Option<ViscousBoundary>,
    /// Translation velocity (m/s).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub velocity: Option<Vec<f64>>,
    /// Angular velocity (rad/s): one number in 2D (about z), three in 3D.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub angular_velocity: Option<Vec<f64>>,
    /// Centre of rotation (m); default the origin.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub center: Option<Vec<f64>>,
}

impl Shape {
    /// Axis-aligned bounding box in `dim` dimensions; a tank grows by `thickness` on every side.
    /// Needs component counts already checked.
    pub fn bounds(&self, dim: usize, thickness: f64) -> (Vec<f64>, Vec<f64>) {
        match self {
            Shape::Box { min, max } => (min.clone(), max.clone()),
            Shape::Tank { min, max, .. } => (
                min.iter().map(|v| v - thickness).collect(),
                max.iter().map(|v| v + thickness).collect(),
            ),
            Shape::Circle { center, radius } => (
                center.iter().map(|c| c - radius).collect(),
                center.iter().map(|c| c + radius).collect(),
            ),
            Shape::Cylinder {
                center,
                radius,
                axis,
                start,
                end,
            } => {
                let mut lo: Vec<f64> = center.iter().map(|c| c - radius).collect();
                let mut hi: Vec<f64> = center.iter().map(|c| c + radius).collect();
                if dim == 3 {
                    lo[*axis] = start.min(*end);
                    hi[*axis] = start.max(*end);
                }
                (lo, hi)
            }
        }
    }
}

impl Wall {
    /// The viscous boundary in force (resolved from the form at load).
    pub fn viscous_boundary(&self) -> ViscousBoundary {
        self.viscous_boundary.unwrap_or_default()
    }

    /// The wall's five material parameters.
    pub fn material(&self) -> Material {
        Material {
            name: self.name.clone(),
            density: self.density,
            shear_viscosity: self.shear_viscosity,
            bulk_modulus: self.bulk_modulus,
            bulk_viscosity: self.bulk_viscosity,
            surface_tension: self.surface_tension,
            body_force: None,
        }
    }
}

/// A fluid fill region.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Region {
    /// Phase name.
    pub phase: String,
    /// Geometry, e.g. `{ shape = "circle", center = [0.5, 0.5], radius = 0.25 }`.
    pub geometry: Shape,
    /// Initial velocity (m/s); default zero.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub velocity: Option<Vec<f64>>,
    /// Initial angular velocity about `center` of the region (rigid rotation; 2D: one number).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub angular_velocity: Option<Vec<f64>>,
    /// Initial velocity gradient `∂u_a/∂x_b` (rows a, `dim × dim`) about the region's centre:
    /// `u = velocity + gradient · (x - centre)`, e.g. `[[0.0, 2.0], [0.0, 0.0]]` for simple shear.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub velocity_gradient: Option<Vec<Vec<f64>>>,
}

/// `[output]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Output {
    /// Simulated time between VTU frames (s); 0 writes only the first and last frames.
    #[serde(default)]
    pub interval: f64,
    /// Point fields in each frame.
    #[serde(default = "Output::default_fields")]
    pub fields: Vec<String>,
    /// Simulated time between checkpoints (s), also `mphflow run --checkpoint-every T`; 0 (the
    /// default) writes a checkpoint only at the end, on SIGINT/SIGTERM and on a fault.
    #[serde(default)]
    pub checkpoint_every: f64,
}

impl Output {
    /// Every point field a frame can hold.
    pub const ALL_FIELDS: [&'static str; 7] = [
        "velocity",
        "pressure",
        "strain",
        "type",
        "wall",
        "number_density",
        "speed",
    ];
    fn default_fields() -> Vec<String> {
        ["velocity", "pressure", "strain", "type"]
            .iter()
            .map(|s| s.to_string())
            .collect()
    }
}

impl Default for Output {
    fn default() -> Self {
        Output {
            interval: 0.0,
            fields: Output::default_fields(),
            checkpoint_every: 0.0,
        }
    }
}

impl Scene {
    /// The neighbour-list radius `R_max` in metres ([`KernelRatios::max_reach`] spacings).
    pub fn r_max(&self) -> f64 {
        self.spacing * self.kernel.max_reach()
    }

    /// Number of steps to reach `end_time` (the reference's `t < T_end + 1e-5 dt` loop).
    pub fn step_count(&self) -> usize {
        ((self.end_time / self.dt) + 1e-5).floor() as usize
    }

    /// Reads, overrides (`key.path=value` strings) and validates a scene file.
    pub fn load(path: &Path, overrides: &[String]) -> Result<Scene, SceneError> {
        let file = path.display().to_string();
        let text = read_scene_text(path, &file)?;
        Scene::from_toml_str(&text, &file, overrides)
    }

    /// Parses scene text; `file` names it in errors.
    pub fn from_toml_str(
        text: &str,
        file: &str,
        overrides: &[String],
    ) -> Result<Scene, SceneError> {
        let scene: Scene = if overrides.is_empty() {
            toml::from_str(text).map_err(|e| SceneError::Parse {
                file: file.into(),
                message: with_hint(e.to_string()),
            })?
        } else {
            let mut value: toml::Table = toml::from_str(text).map_err(|e| SceneError::Parse {
                file: file.into(),
                message: with_hint(e.to_string()),
            })?;
            for o in overrides {
                apply_override(&mut value, o)?;
            }
            toml::Value::Table(value)
                .try_into()
                .map_err(|e: toml::de::Error| {
                    let message = e.to_string();
                    // toml ends the message with "in `key`"
                    let key = message
                        .rsplit_once("in `")
                        .and_then(|(_, k)| k.split_once('`'));
                    let origin = key.and_then(|(k, _)| override_origin(overrides, k));
                    SceneError::Parse {
                        file: match origin {
                            Some(o) => format!("{file} (with {o})"),
                            None => format!("{file} (after --set overrides)"),
                        },
                        message: with_hint(message),
                    }
                })?
        };
        let mut scene = scene;
        scene.resolve_form();
        scene.fit_domain_to_tanks();
        scene.validate(file).map_err(|e| match e {
            SceneError::Invalid { file, key, message } => {
                let message = match override_origin(overrides, &key) {
                    Some(o) => format!("{message}; set on the command line by {o}"),
                    None => message,
                };
                SceneError::Invalid { file, key, message }
            }
            e => e,
        })?;
        Ok(scene)
    }

    /// Fills every switch of [`Form`] that the scene leaves unset with the form's value.
    fn resolve_form(&mut self) {
        let form = self.method.form;
        self.kernel
            .viscosity_normalisation
            .get_or_insert(form.viscosity_normalisation());
        if self.kernel.elastic() == ElasticKernel::Gaussian {
            self.kernel.elastic_width.get_or_insert(ELASTIC_WIDTH);
            self.kernel.elastic_radius.get_or_insert(ELASTIC_RADIUS);
        }
        for w in &mut self.walls {
            w.viscous_boundary.get_or_insert(form.viscous_boundary());
        }
    }

    /// The switches whose value departs from the scene's form, as `key = value` (walls named).
    pub fn form_departures(&self) -> Vec<String> {
        let form = self.method.form;
        let mut out = vec![];
        let n = self.kernel.viscosity_normalisation();
        if n != form.viscosity_normalisation() {
            out.push(format!(
                "kernel.viscosity_normalisation = {:?}",
                format!("{n:?}").to_lowercase()
            ));
        }
        if self.kernel.elastic() == ElasticKernel::Gaussian {
            out.push("kernel.elastic = \"gaussian\"".into());
        }
        if self.kernel.divergence == Some(BulkDivergence::Isotropic) {
            out.push("kernel.divergence = \"isotropic\"".into());
        }
        if let Some(b) = self.kernel.core.filter(|b| *b > 0.0) {
            out.push(format!("kernel.core = {b}"));
        }
        for w in &self.walls {
            let v = w.viscous_boundary();
            if v != form.viscous_boundary() {
                out.push(format!(
                    "wall.{}.viscous_boundary = {:?}",
                    w.name,
                    format!("{v:?}").to_lowercase()
                ));
            }
        }
        out
    }

    /// Grows `[domain]` on non-periodic axes so that every tank's wall layers fit, by whole
    /// spacings so that the lattice (`domain.min + (m + ½) l`) stays where it is.
    ///
    /// Decision (issue 13): a tank's wall thickness is `layers × spacing`, so a sweep to a
    /// coarser spacing pushes the layers out of a domain sized for the scene's own spacing; the
    /// domain follows instead of the run failing. Only the layers may grow it: a tank's inner
    /// box outside the domain is still an error. A scene that fits is left exactly as it is.
    fn fit_domain_to_tanks(&mut self) {
        let (d, l) = (self.dim, self.spacing);
        let sane = |v: &[f64]| v.len() == d && v.iter().all(|x| x.is_finite());
        if !(l.is_finite() && l > 0.0 && sane(&self.domain.min) && sane(&self.domain.max)) {
            return; // validate names what is wrong
        }
        let mut grown = vec![];
        let periodic: Vec<bool> = (0..d).map(|k| self.periodic(k)).collect();
        for w in &self.walls {
            let Shape::Tank { min, max, .. } = &w.geometry else {
                continue;
            };
            if !sane(min) || !sane(max) {
                continue;
            }
            let t = w.layers as f64 * l;
            for k in (0..d).filter(|&k| !periodic[k]) {
                let inside = min[k] >= self.domain.min[k] && max[k] <= self.domain.max[k];
                if !inside {
                    continue;
                }
                let below = ((self.domain.min[k] - (min[k] - t)) / l - 1e-9).ceil();
                let above = (((max[k] + t) - self.domain.max[k]) / l - 1e-9).ceil();
                if below >= 1.0 {
                    self.domain.min[k] -= below * l;
                    grown.push(w.name.clone());
                }
                if above >= 1.0 {
                    self.domain.max[k] += above * l;
                    grown.push(w.name.clone());
                }
            }
        }
        grown.dedup();
        if !grown.is_empty() {
            self.notes.push(format!(
                "[domain] grown to min = {:?}, max = {:?} to hold the {} layers of tank(s) {} at spacing {l}",
                self.domain.min,
                self.domain.max,
                self.walls.iter().map(|w| w.layers).max().unwrap_or(0),
                grown.join(", ")
            ));
        }
    }

    /// The scene with every default filled in, as TOML.
    pub fn to_toml(&self) -> String {
        let mut s = self.clone();
        s.domain.periodic = (0..self.dim).map(|k| self.periodic(k)).collect();
        s.solver.petsc.pc_lag.get_or_insert(1);
        toml::to_string(&s).expect("a validated scene always serialises")
    }

    /// All material types: phases first (type index = phase index), then wall groups.
    pub fn materials(&self) -> Vec<Material> {
        self.phases
            .iter()
            .cloned()
            .chain(self.walls.iter().map(Wall::material))
            .collect()
    }

    /// Type index of a phase or wall name.
    pub fn type_index(&self, name: &str) -> Option<usize> {
        self.materials().iter().position(|m| m.name == name)
    }

    /// Gravity as given, or `None` when absent or zero.
    pub fn active_gravity(&self) -> Option<&[f64]> {
        self.gravity
            .as_deref()
            .filter(|g| g.iter().any(|v| *v != 0.0))
    }

    /// Is axis `k` periodic?
    pub fn periodic(&self, k: usize) -> bool {
        self.domain.periodic.get(k).copied().unwrap_or(false)
    }

    /// The `β` matrix over all types (method.md §5), row = own type, column = neighbour type.
    pub fn beta_matrix(&self) -> Vec<Vec<f64>> {
        let n = self.materials().len();
        let mut beta = vec![vec![1.0; n]; n];
        for (a, row) in &self.interaction {
            for (b, w) in row {
                if let (Some(i), Some(j)) = (self.type_index(a), self.type_index(b)) {
                    beta[i][j] = *w;
                }
            }
        }
        beta
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TWO_PHASES: &str = r#"
dim = 2
spacing = 0.1
dt = 1e-3
end_time = 0.1
[domain]
min = [0.0, 0.0]
max = [1.0, 1.0]
[[phase]]
name = "liquid"
density = 1000.0
[[phase]]
name = "gas"
density = 1.0
[[region]]
phase = "liquid"
geometry = { shape = "box", min = [0.0, 0.0], max = [1.0, 1.0] }
"#;

    #[test]
    fn override_picks_array_element_by_name_or_index() {
        let s = Scene::from_toml_str(
            TWO_PHASES,
            "t",
            &[
                "phase.gas.density=0.1".into(),
                "phase.0.shear_viscosity=2.5".into(),
            ],
        )
        .unwrap();
        assert_eq!(s.phases[1].density, 0.1);
        assert_eq!(s.phases[0].shear_viscosity, 2.5);
        assert_eq!(s.phases[0].density, 1000.0);
    }

    #[test]
    fn unknown_key_suggests_the_nearest_valid_key() {
        let e = Scene::from_toml_str(
            "dim = 2\nspacing = 0.1\ndt = 1e-3\nend_tme = 1.0\n",
            "t.toml",
            &[],
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("unknown field `end_tme`") && e.contains("line 4"),
            "{e}"
        );
        assert!(e.ends_with("did you mean `end_time`?"), "{e}");
        let far = Scene::from_toml_str("dim = 2\nbanana = 1\n", "t.toml", &[])
            .unwrap_err()
            .to_string();
        assert!(
            far.contains("unknown field `banana`") && !far.contains("did you mean"),
            "{far}"
        );
    }

    fn err(text: &str, overrides: &[&str]) -> String {
        let o: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
        Scene::from_toml_str(text, "t.toml", &o)
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn parse_errors_carry_a_fix() {
        let e = err(&TWO_PHASES.replace("dt = 1e-3\n", ""), &[]);
        assert!(
            e.contains("missing field `dt`") && e.contains("fix: add `dt = ...`"),
            "{e}"
        );
        let e = err(&TWO_PHASES.replace("dim = 2", "dim = \"two\""), &[]);
        assert!(
            e.contains("line 2") && e.contains("needs a whole number"),
            "{e}"
        );
        let e = err(&TWO_PHASES.replace("dt = 1e-3", "dt = 1e-3\ndt = 1"), &[]);
        assert!(e.contains("duplicate key") && e.contains("fix:"), "{e}");
    }

    #[test]
    fn interaction_weights_lie_in_0_1() {
        for w in ["0.0", "0.5", "1.0"] {
            let text = format!("{TWO_PHASES}[interaction.liquid]\ngas = {w}\n");
            assert!(Scene::from_toml_str(&text, "t", &[]).is_ok(), "{w}");
        }
        for w in ["1.0000001", "-1e-9", "nan", "inf"] {
            let e = err(
                &format!("{TWO_PHASES}[interaction.liquid]\ngas = {w}\n"),
                &[],
            );
            assert!(
                e.contains("`interaction.liquid.gas`") && e.contains("between 0"),
                "{e}"
            );
        }
    }

    #[test]
    fn particle_estimate_bounds_the_fill_and_the_cap_is_a_key() {
        let s = Scene::from_toml_str(TWO_PHASES, "t", &[]).unwrap();
        let n = fill::fill::<2>(&s).x.len();
        assert_eq!(n, 100);
        assert!(
            s.estimated_particles() >= n as f64,
            "{}",
            s.estimated_particles()
        );
        assert!(s.estimated_particles() <= 2.0 * n as f64);
        assert_eq!(s.particle_cap(), DEFAULT_MAX_PARTICLES);
        let e = err(TWO_PHASES, &["max_particles=50"]);
        assert!(
            e.contains("`spacing`") && e.contains("above the cap of 50;"),
            "{e}"
        );
        let e = err(TWO_PHASES, &["spacing=1e-6"]);
        assert!(e.contains("1.000e12 particles"), "{e}");
        // a raised cap lets the scene through, and is kept in the resolved scene
        let s = Scene::from_toml_str(TWO_PHASES, "t", &["max_particles=200".into()]).unwrap();
        assert!(s.to_toml().contains("max_particles = 200"));
    }

    #[test]
    fn empty_regions_narrow_periodic_axes_and_bad_kernel_ratios_are_refused() {
        let e = err(
            &TWO_PHASES.replace(
                "{ shape = \"box\", min = [0.0, 0.0], max = [1.0, 1.0] }",
                "{ shape = \"box\", min = [0.0, 0.0], max = [0.04, 1.0] }",
            ),
            &[],
        );
        assert!(e.contains("`region[0].geometry`: holds no particle"), "{e}");
        let e = err(
            TWO_PHASES,
            &["domain.periodic=[true, false]", "domain.max=[0.6, 1.0]"],
        );
        assert!(
            e.contains("`domain.periodic`") && e.contains("less than two neighbour cells"),
            "{e}"
        );
        // exactly 2 R_max wide is enough
        let ok = Scene::from_toml_str(
            &TWO_PHASES
                .replace(
                    "max = [1.0, 1.0]\n[[phase]]",
                    "max = [0.7, 1.0]\nperiodic = [true, false]\n[[phase]]",
                )
                .replace("max = [1.0, 1.0] }", "max = [0.7, 1.0] }"),
            "t",
            &[],
        );
        assert!(ok.is_ok(), "{ok:?}");
        for r in ["1", "0", "-3", "nan", "20.5"] {
            let e = err(TWO_PHASES, &[&format!("kernel.viscosity={r}")]);
            assert!(e.contains("`kernel.viscosity`: must be above 1"), "{e}");
        }
        // the Gaussian elastic kernel's keys: only with it, and a cut-off of at least 2.5 widths
        let e = err(TWO_PHASES, &["kernel.elastic_width=2.0"]);
        assert!(
            e.contains("`kernel.elastic_width`: applies only to the Gaussian"),
            "{e}"
        );
        let e = err(
            TWO_PHASES,
            &["kernel.elastic=\"gaussian\"", "kernel.elastic_radius=4.0"],
        );
        assert!(
            e.contains("`kernel.elastic_radius`: must be at least 2.5 × kernel.elastic_width = 5"),
            "{e}"
        );
        let e = err(
            TWO_PHASES,
            &["kernel.elastic=\"gaussian\"", "kernel.elastic_width=nan"],
        );
        assert!(
            e.contains("`kernel.elastic_width`: must be at least 0.5"),
            "{e}"
        );
        let e = err(TWO_PHASES, &["kernel.elastic=\"wendland\""]);
        assert!(e.contains("gaussian"), "{e}");
        // the stabiliser: only with the Gaussian, 0 (off, unless set) ..= 10
        let e = err(TWO_PHASES, &["kernel.elastic_stabiliser=1.0"]);
        assert!(
            e.contains("`kernel.elastic_stabiliser`: applies only to the Gaussian"),
            "{e}"
        );
        let e = err(
            TWO_PHASES,
            &[
                "kernel.elastic=\"gaussian\"",
                "kernel.elastic_stabiliser=-1",
            ],
        );
        assert!(
            e.contains("`kernel.elastic_stabiliser`: must be at least 0 (off)"),
            "{e}"
        );
        // the repulsive core: 0 ..= 1, its radius inside (0, 1) and only with it
        for (over, want) in [
            (
                vec!["kernel.core=-0.1"],
                "`kernel.core`: must be at least 0 (off)",
            ),
            (
                vec!["kernel.core=nan"],
                "`kernel.core`: must be at least 0 (off)",
            ),
            (
                vec!["kernel.core_radius=0.7"],
                "`kernel.core_radius`: applies only with the repulsive core",
            ),
            (
                vec!["kernel.core=0.01", "kernel.core_radius=1.0"],
                "`kernel.core_radius`: must be above 0 and at most 0.8",
            ),
        ] {
            let e = err(TWO_PHASES, &over);
            assert!(e.contains(want), "{over:?}: {e}");
        }
        let core = Scene::from_toml_str(TWO_PHASES, "t", &["kernel.core=0.01".into()]).unwrap();
        assert_eq!(
            core.form_departures(),
            vec!["kernel.core = 0.01".to_string()]
        );
        assert!(!Scene::from_toml_str(TWO_PHASES, "t", &[])
            .unwrap()
            .to_toml()
            .contains("core"));
    }

    #[test]
    fn override_values_never_panic() {
        for raw in ["1\nw = 2", "", "[", "{}", "\"x\"\nv = 3", "nan"] {
            let _ = Scene::from_toml_str(TWO_PHASES, "t", &[format!("dt={raw}")]);
        }
    }

    #[test]
    fn override_of_missing_array_element_is_an_error() {
        let e = Scene::from_toml_str(TWO_PHASES, "t", &["phase.steam.density=1".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("no element named `steam`"), "{e}");
    }

    #[test]
    fn override_parse_errors_point_into_the_value() {
        let e = err(TWO_PHASES, &["dt=[1,"]);
        assert_eq!(
            e,
            "--set `dt=[1,`: the value is not valid TOML at column 4: invalid array, expected `]`\n  [1,\n     ^\nfix: write one complete TOML value, e.g. `gravity=[0.0, -9.8]` or `phase.0.name=\"oil\"`"
        );
        let e = err(TWO_PHASES, &["phase.0.name=\"liq"]);
        assert!(
            e.contains("not valid TOML at column 5: invalid basic string"),
            "{e}"
        );
        // bare words stay strings, Rust-spelt floats are floats
        let s = Scene::from_toml_str(TWO_PHASES, "t", &["solver.backend=native".into()]).unwrap();
        assert_eq!(s.solver.backend, Backend::Native);
        let e = err(TWO_PHASES, &["dt=NaN"]);
        assert!(
            e.contains("`dt`: must be a positive number, got NaN"),
            "{e}"
        );
    }

    #[test]
    fn missing_array_elements_list_the_ones_there_are() {
        let e = err(TWO_PHASES, &["phase.5.density=1"]);
        assert!(
            e.ends_with("`phase` has no element named `5`; `phase` has elements 0 and 1 (\"liquid\", \"gas\"): give one of those names or a 0-based index"),
            "{e}"
        );
        // regions have no names
        let e = err(TWO_PHASES, &["region.1.phase=gas"]);
        assert!(e.contains("; `region` has element 0: give one"), "{e}");
    }

    #[test]
    fn invalid_overridden_values_name_the_key_and_the_override() {
        // `mphflow run --end-time nan` passes `end_time=NaN`
        let e = err(TWO_PHASES, &["end_time=NaN"]);
        assert_eq!(
            e,
            "t.toml: `end_time`: must be zero or positive, got NaN (NaN and inf are not numbers a scene takes); set on the command line by `--set end_time=NaN` (or --end-time)"
        );
        let e = err(TWO_PHASES, &["dt=1e-3", "dt=-2"]);
        assert!(
            e.ends_with("got -2; set on the command line by `--set dt=-2`"),
            "{e}"
        );
        // a type error names the override that set the key
        let e = err(TWO_PHASES, &["dt=fast"]);
        assert!(
            e.starts_with("t.toml (with `--set dt=fast`): invalid type: string \"fast\""),
            "{e}"
        );
        // a key no override set is not blamed on one
        let e = err(TWO_PHASES, &["spacing=-1", "dt=1e-3"]);
        assert!(
            e.ends_with("got -1; set on the command line by `--set spacing=-1`"),
            "{e}"
        );
        let e = err(
            &TWO_PHASES.replace("dt = 1e-3", "dt = -1.0"),
            &["spacing=0.1"],
        );
        assert!(
            e.ends_with("`dt`: must be a positive number, got -1"),
            "{e}"
        );
    }

    #[test]
    fn step_counts_above_1e10_or_not_finite_are_refused() {
        // 1e9 steps are allowed
        let s = Scene::from_toml_str(
            TWO_PHASES,
            "t",
            &["end_time=10000".into(), "dt=1e-5".into()],
        )
        .unwrap();
        assert!((s.end_time / s.dt - 1e9).abs() < 1.0);
        let e = err(TWO_PHASES, &["dt=1e-300"]);
        assert_eq!(
            e,
            "t.toml: `end_time`: end_time / dt = 0.1 / 1e-300 = 1.000e299 steps, above the cap of 1e10; raise `dt` or shorten `end_time`"
        );
        // end_time / dt overflows to inf
        let e = err(TWO_PHASES, &["dt=1e-300", "end_time=1e300"]);
        assert!(e.contains("= inf steps, above the cap of 1e10"), "{e}");
        // just above the cap
        let e = err(TWO_PHASES, &["end_time=100001", "dt=1e-5"]);
        assert!(e.contains("= 1.000e10 steps, above"), "{e}");
    }

    #[test]
    fn scene_files_above_the_cap_or_not_utf8_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let load = |name: &str, bytes: &[u8]| {
            let path = dir.path().join(name);
            std::fs::write(&path, bytes).unwrap();
            Scene::load(&path, &[]).unwrap_err().to_string()
        };
        // a valid scene padded with comment lines to one byte over the cap
        let mut big = TWO_PHASES.as_bytes().to_vec();
        let line = format!("# {}\n", "x".repeat(1000));
        while big.len() + line.len() <= MAX_SCENE_BYTES as usize {
            big.extend_from_slice(line.as_bytes());
        }
        big.resize(MAX_SCENE_BYTES as usize + 1, b'\n');
        let e = load("big.toml", &big);
        assert!(
            e.contains("big.toml: the scene file is larger than the cap of 16 MiB"),
            "{e}"
        );
        // exactly at the cap it is read (and parses)
        big.truncate(MAX_SCENE_BYTES as usize);
        let path = dir.path().join("at_cap.toml");
        std::fs::write(&path, &big).unwrap();
        assert!(Scene::load(&path, &[]).is_ok());
        // Latin-1 "é" on line 2, after `name = "`
        let e = load("latin1.toml", b"dim = 2\nname = \"\xe9\"\n");
        assert!(
            e.contains("latin1.toml: not UTF-8 text: invalid byte 0xe9 at line 2, column 9;")
                && e.contains("re-save the file as UTF-8"),
            "{e}"
        );
    }
}
