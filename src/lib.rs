//! # mphflow
//!
//! Incompressible single- and multi-phase flow with the MPH-I particle method (Moving Particle
//! Hydrodynamics for Incompressible flows), after Kondo et al. The method, with every equation
//! this code cites as "method.md §N", is in `shared/docs/method.md`.
//!
//! The modules follow one time step:
//!
//! ```text
//! scene (TOML) → particles → neighbours → densities → effects → system assembly
//!       → linear solver (native CG | PETSc KSP) → diagnostics / output
//! ```
//!
//! * [`scene`]: the TOML schema, overrides, validation and the lattice fill of primitives.
//! * [`particles`]: structure-of-arrays particle state, fluid first and walls after.
//! * [`kernel`]: weight functions, radii and lattice constants (method.md §1).
//! * [`neighbors`]: cell-list search with periodic minimum image (method.md §2 step 6).
//! * [`densities`]: `n^a`, `G` and the volumetric strain (method.md §2 step 7).
//! * [`effects`]: surface tension, gravity, the elastic force of an own elastic kernel, wall motion,
//!   periodic wrap (one module each).
//! * [`system`]: the implicit velocity system `A = M + K + C Λ Cᵀ` (method.md §3).
//! * [`solver`]: the [`solver::LinearSolver`] seam, native CG and (feature `petsc`) PETSc KSP.
//! * [`diagnostics`]: energy budget, momenta, per-step CSV rows.
//! * [`output`]: VTU/PVD frames, the timing tree.
//! * [`simulation`]: the step pipeline composed from the scene.
//! * [`reduce`]: parallel sums with the same bits for any thread count.
//! * [`commands`]: the subcommands of the `mphflow` binary, one module each (`run`, `check`,
//!   `plot`, `bench`, `validate`, `stability`, `batch`, `sweep`).
//!
//! ## Cargo features
//! * `petsc` (default): the PETSc backend; needs Debian's `petsc-dev`, `libclang-dev`,
//!   `pkg-config`. `--no-default-features` builds the native solver alone.

pub mod commands;
pub mod densities;
pub mod diagnostics;
pub mod effects;
pub mod kernel;
pub mod neighbors;
pub mod output;
pub mod particles;
pub mod reduce;
pub mod scene;
pub mod simulation;
pub mod solver;
pub mod system;

/// Fixed-size vector of the scene's dimension.
pub type Vector<const D: usize> = nalgebra::SVector<f64, D>;
/// Fixed-size matrix of the scene's dimension.
pub type Matrix<const D: usize> = nalgebra::SMatrix<f64, D, D>;
