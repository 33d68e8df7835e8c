//! Solver configuration as plain data: the scene's `[solver]` table and its enums. This module
//! imports nothing from the crate, so the scene can hold it and the solvers can read it without
//! an import cycle (`scene` → `solver::config` ← `solver`).

use serde::{Deserialize, Serialize};

/// `[solver] backend`: who solves a step's linear system.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq, Eq, Hash)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// The built-in CG (`crate::solver::native_cg`).
    #[default]
    Native,
    /// PETSc KSP/PC (cargo feature `petsc`).
    Petsc,
}

impl Backend {
    /// Every backend, in the order `--solver` lists them.
    pub const ALL: [Backend; 2] = [Backend::Native, Backend::Petsc];

    /// The scene spelling (`native`, `petsc`).
    pub fn name(self) -> &'static str {
        match self {
            Backend::Native => "native",
            Backend::Petsc => "petsc",
        }
    }

    /// The backends this build can run (PETSc only with the `petsc` feature).
    pub fn available() -> Vec<Backend> {
        Backend::ALL
            .into_iter()
            .filter(|b| *b == Backend::Native || cfg!(feature = "petsc"))
            .collect()
    }
}

impl std::fmt::Display for Backend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The scene override that selects a backend, as `--solver NAME` writes it (`NAME` unchecked:
/// the scene loader names a bad one).
pub fn backend_override(name: &str) -> String {
    format!("solver.backend=\"{name}\"")
}

fn d_rtol() -> f64 {
    1e-6
}
fn d_max_iter() -> usize {
    10_000
}

/// Preconditioner of the native CG.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Preconditioner {
    /// Point Jacobi: `1 / A_rr`.
    Jacobi,
    /// Block Jacobi: the inverse of each particle's `d × d` diagonal block.
    BlockJacobi,
    /// `(M + C Λ Cᵀ)⁻¹` by the Sherman–Morrison–Woodbury identity, with an inner solve of the
    /// scalar pressure system `S = Λ⁻¹ + Cᵀ M⁻¹ C` (`crate::solver::schur`).
    PressureSchur,
}

/// `[solver]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Solver {
    /// Backend: `native` (or `petsc` when built with the feature).
    #[serde(default)]
    pub backend: Backend,
    /// Relative tolerance on `||r||/||b||` (the reference's criterion).
    #[serde(default = "d_rtol")]
    pub rtol: f64,
    /// Iteration cap.
    #[serde(default = "d_max_iter")]
    pub max_iterations: usize,
    /// Preconditioner of the native CG.
    #[serde(default = "Solver::default_pc")]
    pub preconditioner: Preconditioner,
    /// Inner solve of the pressure-Schur preconditioner (`auto`: PETSc when built with it).
    #[serde(default)]
    pub schur_inner: SchurInnerKind,
    /// Relative tolerance of the native inner solve of the pressure-Schur preconditioner.
    #[serde(default = "d_schur_rtol")]
    pub schur_rtol: f64,
    /// Which linear system a step solves (`velocity` or `mixed`); unset, the backend's default
    /// ([`Solver::formulation`]: mixed for PETSc, velocity for native). Left out of the resolved
    /// scene when unset, so the scene hash of earlier runs holds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub formulation: Option<Formulation>,
    /// PETSc-specific settings (`[solver.petsc]`).
    #[serde(default)]
    pub petsc: PetscSettings,
}

/// `[solver] formulation`: the system one time step hands to the linear solver. Unset, PETSc
/// solves the mixed system (its default strategy, a Schur fieldsplit, is the fastest PETSc
/// strategy measured: `docs/studies/preconditioners.md`) and the native CG the velocity system.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Formulation {
    /// The velocity system `A u = b`, `A = M + K + C Λ Cᵀ` (method.md §3.2).
    #[default]
    Velocity,
    /// The velocity–pressure saddle point of the mixed system (`crate::system::MixedSystem`); PETSc only, so that
    /// PCFIELDSPLIT sees the fields `u` and `p`.
    Mixed,
}

impl Formulation {
    /// The scene spelling (`velocity`, `mixed`).
    pub fn name(&self) -> &'static str {
        match self {
            Formulation::Velocity => "velocity",
            Formulation::Mixed => "mixed",
        }
    }
}

impl Solver {
    /// The system a step solves: `[solver] formulation` when set, else the backend's default
    /// (mixed for `petsc`, velocity for `native`, which solves only the velocity system). A
    /// PETSc run given a `-pc_type` other than `fieldsplit` solves the velocity system too
    /// (`solver::petsc::unset_formulation_is_mixed`); this method does not see PETSc options.
    pub fn formulation(&self) -> Formulation {
        self.formulation
            .unwrap_or(if self.backend == Backend::Petsc {
                Formulation::Mixed
            } else {
                Formulation::Velocity
            })
    }

    /// Whether this solver runs PETSc: the PETSc backend, or the native CG whose
    /// pressure-Schur inner solve is PETSc's.
    pub fn uses_petsc(&self) -> bool {
        self.backend == Backend::Petsc
            || (cfg!(feature = "petsc")
                && self.preconditioner == Preconditioner::PressureSchur
                && self.schur_inner != SchurInnerKind::Native)
    }

    fn default_pc() -> Preconditioner {
        Preconditioner::BlockJacobi
    }
}

impl Default for Solver {
    fn default() -> Self {
        Solver {
            backend: Backend::Native,
            rtol: d_rtol(),
            max_iterations: d_max_iter(),
            preconditioner: Solver::default_pc(),
            schur_inner: SchurInnerKind::default(),
            schur_rtol: d_schur_rtol(),
            formulation: None,
            petsc: PetscSettings::default(),
        }
    }
}

fn d_schur_rtol() -> f64 {
    1e-7
}

/// Who solves the pressure system `S` inside the pressure-Schur preconditioner
/// (`crate::solver::schur`).
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum SchurInnerKind {
    /// PETSc when the build has it, else native.
    #[default]
    Auto,
    /// Jacobi-CG on `S` to `schur_rtol`.
    Native,
    /// A PETSc KSP with options prefix `schur_` (default: one BoomerAMG V-cycle).
    Petsc,
}

/// `[solver.petsc]`.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PetscSettings {
    /// PETSc options as written on a command line (lowest precedence).
    #[serde(default)]
    pub options: String,
    /// Rebuild the preconditioner only every N steps (1: every step). In the mixed form a change
    /// of either field's size (a wall particle coming within or leaving `R_P` of the fluid)
    /// rebuilds it too, and so does a kept one that fails to converge.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pc_lag: Option<usize>,
}
