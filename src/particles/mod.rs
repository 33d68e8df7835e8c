//! Particle state in structure-of-arrays form: fluid particles occupy `[0, n_fluid)`, walls after,
//! and what each step computes from the positions alone before any effect runs:
//!
//! * [`kernel`]: weight functions, radii and lattice constants (method.md §1);
//! * [`neighbours`]: the cell-list search (method.md §2 step 6);
//! * [`densities`]: `ε`, `n^a` and `G` (method.md §2 step 7).

pub mod densities;
pub mod kernel;
pub mod neighbours;

use crate::Vector;

/// Positions, velocities and types of all particles.
#[derive(Debug, Clone, Default)]
pub struct Particles<const D: usize> {
    /// Positions (wrapped into the box on periodic axes).
    pub x: Vec<Vector<D>>,
    /// Velocities (fluid: unknowns of the last solve; walls: prescribed).
    pub u: Vec<Vector<D>>,
    /// Material type of each particle: phases first, then wall groups (see `Scene::materials`).
    pub type_id: Vec<u16>,
    /// Number of fluid particles; they come first.
    pub n_fluid: usize,
    /// Fluid positions never wrapped (for the gravity potential and angular momentum).
    pub x_unwrapped: Vec<Vector<D>>,
    /// Surface frame of each wall particle (index `i - n_fluid`), for the mirrored no-slip
    /// viscous term ([`crate::scene::ViscousBoundary`]).
    pub wall_frame: Vec<WallFrame<D>>,
}

/// Where a wall particle sits below its wall's surface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WallFrame<const D: usize> {
    /// Unit normal of the nearest wall surface, pointing out of the wall (into the fluid).
    pub normal: Vector<D>,
    /// Distance `d_j > 0` below that surface; NaN where the wall is `plain` or has no surface
    /// facing the inside of the domain.
    pub depth: f64,
    /// Least fluid distance `d_i` used in the mirror: half a spacing.
    pub min_gap: f64,
}

impl<const D: usize> WallFrame<D> {
    /// A frame that leaves the viscous pair coefficient as it is.
    pub fn none() -> Self {
        WallFrame {
            normal: Vector::<D>::zeros(),
            depth: f64::NAN,
            min_gap: f64::NAN,
        }
    }
}

impl<const D: usize> Particles<D> {
    /// Total number of particles.
    pub fn len(&self) -> usize {
        self.x.len()
    }

    /// True if there are no particles.
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }

    /// Number of wall particles.
    pub fn n_wall(&self) -> usize {
        self.len() - self.n_fluid
    }

    /// Is particle `i` a wall particle?
    #[inline]
    pub fn is_wall(&self, i: usize) -> bool {
        i >= self.n_fluid
    }

    /// Factor on the viscous coefficient `c_ij` of fluid `i` and wall `j` (`x_ij = x_j - x_i`):
    /// `1 + d_j/d_i` from the mirrored wall velocity `u_j = V_w - (d_j/d_i)(u_i - V_w)`, so that
    /// `u_i - u_j = (1 + d_j/d_i)(u_i - V_w)` ([`crate::scene::ViscousBoundary`]).
    /// `d_i = (x_i - x_j)·n_j - d_j` is the fluid particle's distance to the surface plane at `j`,
    /// held at no less than half a spacing (the lattice's first fluid row), so the factor stays
    /// below `1 + 2 R_V / l`. 1 for `plain` walls.
    #[inline]
    pub fn no_slip_factor(&self, j: usize, x_ij: &Vector<D>) -> f64 {
        let f = &self.wall_frame[j - self.n_fluid];
        if !f.depth.is_finite() {
            return 1.0;
        }
        let d_i = (-x_ij.dot(&f.normal) - f.depth).max(f.min_gap);
        1.0 + f.depth / d_i
    }
}

/// Per-type material tables (phases then walls) with derived surface-tension coefficients.
#[derive(Debug, Clone)]
pub struct MaterialTable {
    /// Type names.
    pub names: Vec<String>,
    /// ρ per type.
    pub density: Vec<f64>,
    /// μ per type.
    pub shear_viscosity: Vec<f64>,
    /// κ per type.
    pub bulk_modulus: Vec<f64>,
    /// λ per type.
    pub bulk_viscosity: Vec<f64>,
    /// σ per type.
    pub surface_tension: Vec<f64>,
    /// `A_t = CofA_t` (method.md §5).
    pub cof_a: Vec<f64>,
    /// `a_t = CofA_t K²` (method.md §5).
    pub a: Vec<f64>,
    /// `β[a * n + b]`: weight of type-b neighbours in a type-a particle's `n^a` and `G`.
    pub beta: Vec<f64>,
    /// Number of fluid phases (types `0..n_phases` are fluid).
    pub n_phases: usize,
}

impl MaterialTable {
    /// Number of types.
    pub fn len(&self) -> usize {
        self.names.len()
    }

    /// True if there are no types.
    pub fn is_empty(&self) -> bool {
        self.names.is_empty()
    }

    /// `β_{ab}`.
    #[inline]
    pub fn beta(&self, a: u16, b: u16) -> f64 {
        self.beta[a as usize * self.len() + b as usize]
    }

    /// Harmonic mean `μ_ij = 2 μ_i μ_j / (μ_i + μ_j)`, 0 when both are 0 (method.md §3.1, §6 guard).
    #[inline]
    pub fn mu_pair(&self, a: u16, b: u16) -> f64 {
        let (mi, mj) = (
            self.shear_viscosity[a as usize],
            self.shear_viscosity[b as usize],
        );
        if mi + mj > 0.0 {
            2.0 * mi * mj / (mi + mj)
        } else {
            0.0
        }
    }
}
