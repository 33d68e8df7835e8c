//! The implicit velocity system of method.md §3 and its sparse storage.

pub mod assembly;
pub mod block_csr;
pub mod energy_flows;
pub mod mixed;
pub mod pressure_coupling;

pub use assembly::{
    assemble_mixed_system, assemble_velocity_system, SystemTerms, VelocityAssembler,
};

pub use block_csr::BlockCsr;
pub use energy_flows::{pairwise_energy_flows, step_energy_flows, EnergyFlows};
pub use mixed::MixedSystem;
pub use pressure_coupling::PressureCoupling;

/// The assembled system `A U = b` of one time step (method.md §3.2).
///
/// `A = M + K + C Λ Cᵀ` is symmetric positive definite with `dim × dim` blocks, one block row per
/// fluid particle; component `r` of fluid particle `i` is unknown `dim * i + r`.
#[derive(Debug, Clone, Default)]
pub struct VelocitySystem {
    /// Spatial dimension, also the block size of `matrix`.
    pub dim: usize,
    /// Number of fluid particles (block rows).
    pub n_fluid: usize,
    /// `A` (method.md §3.2).
    pub matrix: BlockCsr,
    /// `b` (method.md §3.2, right-hand side).
    pub rhs: Vec<f64>,
    /// `M`, `C`, `Λ` and `S = Λ⁻¹ + Cᵀ M⁻¹ C`, assembled only for the pressure-Schur
    /// preconditioner (empty otherwise).
    pub coupling: PressureCoupling,
}

impl VelocitySystem {
    /// Number of scalar unknowns, `dim * n_fluid`.
    pub fn unknowns(&self) -> usize {
        self.dim * self.n_fluid
    }

    /// `||b - A x||_2 / ||b||_2` (0 when `b = 0` and `x = 0`).
    pub fn relative_residual(&self, x: &[f64]) -> f64 {
        let mut ax = vec![0.0; self.unknowns()];
        self.matrix.mul_vec(x, &mut ax);
        let r2: f64 = ax
            .iter()
            .zip(&self.rhs)
            .map(|(a, b)| (b - a) * (b - a))
            .sum();
        let b2: f64 = self.rhs.iter().map(|b| b * b).sum();
        if b2 > 0.0 {
            (r2 / b2).sqrt()
        } else {
            r2.sqrt()
        }
    }
}
