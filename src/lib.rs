//! # mphflow
//!
//! Incompressible single- and multi-phase flow with the MPH-I particle method (Moving Particle
//! Hydrodynamics for Incompressible flows), after Kondo et al. The method, with every equation
//! this code cites as "method.md §N", is in `shared/docs/method.md`.
//!
//! The folders follow one time step:
//!
//! ```text
//! scene (TOML) → particles (kernel, neighbours, densities) → effects → system assembly
//!       → solver (native CG | PETSc KSP) → step → diagnostics / output
//! ```
//!
//! * [`scene`]: the TOML schema, overrides, validation and the lattice fill of primitives.
//! * [`particles`]: structure-of-arrays particle state (fluid first, walls after), and what is
//!   computed from positions alone: [`particles::kernel`] (weight functions, radii, lattice
//!   constants; method.md §1), [`particles::neighbours`] (cell-list search with periodic minimum
//!   image; §2 step 6), [`particles::densities`] (`n^a`, `G`, the volumetric strain; §2 step 7).
//! * [`effects`]: one module per explicit effect behind the one [`effects::Effect`] interface
//!   (gravity, surface tension, body force, the elastic force, the repulsive core, wall motion,
//!   periodic wrap).
//! * [`system`]: the implicit velocity system `A = M + K + C Λ Cᵀ` (method.md §3).
//! * [`solver`]: the [`solver::LinearSolver`] seam, its plain-data configuration, the native CG
//!   and (feature `petsc`) PETSc KSP.
//! * [`step`]: [`step::Simulation`], the step pipeline composed once from the scene.
//! * [`diagnostics`]: energy budget, momenta, per-step CSV rows.
//! * [`output`]: VTU/PVD frames, checkpoints, the run folder, plots, the timing tree.
//! * [`reduce`]: parallel sums with the same bits for any thread count.
//! * [`parallel`]: splitting a scene across MPI ranks (issue 17; so far the decomposition).
//! * [`commands`]: the subcommands of the `mphflow` binary, one module each (`run`, `check`,
//!   `plot`, `bench`, `validate`, `stability`, `batch`, `sweep`).
//!
//! ## Cargo features
//! * `petsc` (default): the PETSc backend; needs Debian's `petsc-dev`, `libclang-dev`,
//!   `pkg-config`. `--no-default-features` builds the native solver alone.

pub mod commands;
pub mod diagnostics;
pub mod effects;
pub mod output;
pub mod parallel;
pub mod particles;
pub mod reduce;
pub mod scene;
pub mod solver;
pub mod step;
pub mod system;

/// Fixed-size vector of the scene's dimension.
pub type Vector<const D: usize> = nalgebra::SVector<f64, D>;
/// Fixed-size matrix of the scene's dimension.
pub type Matrix<const D: usize> = nalgebra::SMatrix<f64, D, D>;
