//! The implicit velocity system of method.md §3 and its sparse storage.

pub mod assembly;
pub mod block_csr;
pub mod divergence;
pub mod energy_flows;
pub mod mixed;
pub mod pressure_coupling;

pub(crate) use assembly::{add_pair_term, for_each_row, Partner};
pub use assembly::{
    assemble_mixed_system, assemble_velocity_system, Coupling, SystemTerms, VelocityAssembler,
};

pub use block_csr::{BlockCsr, RowSlots};
pub use divergence::DivergenceMetric;
pub use energy_flows::{
    counted_energy_flows, pairwise_energy_flows, step_energy_flows, EnergyFlows,
};
pub use mixed::{CarriedPressure, MixedSystem};
pub use pressure_coupling::PressureCoupling;
use rayon::prelude::*;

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
    /// preconditioner and the mixed formulation (empty otherwise).
    pub coupling: PressureCoupling,
    /// The bulk term's divergence measure of this step ([`DivergenceMetric`]; plain: empty).
    pub divergence: DivergenceMetric,
    /// `matrix` holds only `M + K` and `A = matrix + C Λ Cᵀ` is applied through `coupling`
    /// ([`VelocitySystem::apply`]): the mixed formulation never assembles `C Λ Cᵀ`.
    pub implicit_coupling: bool,
}

impl VelocitySystem {
    /// Number of scalar unknowns, `dim * n_fluid`.
    pub fn unknowns(&self) -> usize {
        self.dim * self.n_fluid
    }

    /// `y = A x`, with `A = M + K + C Λ Cᵀ` whether `C Λ Cᵀ` is assembled or implicit.
    pub fn apply(&self, x: &[f64], y: &mut [f64]) {
        self.apply_with(x, y, &mut (vec![], vec![]));
    }

    /// [`VelocitySystem::apply`] with the two work vectors of an implicit `C Λ Cᵀ` (`Cᵀ x`
    /// per carrier, `C Λ Cᵀ x` per unknown) kept by the caller.
    pub fn apply_with(&self, x: &[f64], y: &mut [f64], scratch: &mut (Vec<f64>, Vec<f64>)) {
        self.matrix.mul_vec(x, y);
        if self.implicit_coupling {
            let c = &self.coupling;
            let (t, ct) = scratch;
            t.resize(c.schur_rows(), 0.0);
            c.apply_ct(x, t);
            t.par_iter_mut()
                .zip(c.lambda.par_iter())
                .for_each(|(t, l)| *t *= l);
            ct.resize(x.len(), 0.0);
            c.apply_c(t, ct);
            y.par_iter_mut()
                .zip(ct.par_iter())
                .for_each(|(y, v)| *y += v);
        }
    }

    /// Turns the `u` block of the mixed formulation (`M + K`, `b_u`) into this step's velocity
    /// system with `C Λ Cᵀ` implicit: `b = b_u − C Λ d^w` (`wall_divergence` per particle, empty
    /// without walls). Needs `coupling`.
    pub fn make_coupling_implicit(&mut self, wall_divergence: &[f64]) {
        let c = &self.coupling;
        if !wall_divergence.is_empty() {
            let t: Vec<f64> = c
                .particle
                .iter()
                .zip(&c.lambda)
                .map(|(&k, l)| l * wall_divergence[k as usize])
                .collect();
            let mut ct = vec![0.0; self.rhs.len()];
            c.apply_c(&t, &mut ct);
            self.rhs.iter_mut().zip(&ct).for_each(|(b, v)| *b -= v);
        }
        self.implicit_coupling = true;
    }

    /// The same system with `C Λ Cᵀ` assembled into the matrix (a copy when it already is): for
    /// dumps and for checks against the velocity-form solvers. Row `i` gains the blocks
    /// `λ_s C_is C_jsᵀ` of every carrier `s` that couples fluid particles `i` and `j`.
    pub fn explicit(&self) -> VelocitySystem {
        if !self.implicit_coupling {
            return self.clone();
        }
        let (d, c, a) = (self.dim, &self.coupling, &self.matrix);
        let b2 = d * d;
        let rows: Vec<std::collections::BTreeMap<u32, Vec<f64>>> = (0..self.n_fluid)
            .into_par_iter()
            .map(|i| {
                let mut row: std::collections::BTreeMap<u32, Vec<f64>> = a
                    .row_cols(i)
                    .iter()
                    .zip(a.row_values(i).chunks_exact(b2))
                    .map(|(&j, blk)| (j, blk.to_vec()))
                    .collect();
                for p in c.c_ptr[i]..c.c_ptr[i + 1] {
                    let s = c.c_col[p] as usize;
                    let c_is = &c.c_val[p * d..(p + 1) * d];
                    for q in c.ct_ptr[s]..c.ct_ptr[s + 1] {
                        let c_js = &c.ct_val[q * d..(q + 1) * d];
                        let blk = row.entry(c.ct_row[q]).or_insert_with(|| vec![0.0; b2]);
                        for r in 0..d {
                            for col in 0..d {
                                blk[r * d + col] += c.lambda[s] * c_is[r] * c_js[col];
                            }
                        }
                    }
                }
                row
            })
            .collect();
        let mut m = BlockCsr {
            bs: d,
            row_ptr: vec![0],
            col_idx: vec![],
            values: vec![],
        };
        for row in rows {
            for (j, blk) in row {
                m.col_idx.push(j);
                m.values.extend(blk);
            }
            m.row_ptr.push(m.col_idx.len());
        }
        VelocitySystem {
            dim: d,
            n_fluid: self.n_fluid,
            matrix: m,
            rhs: self.rhs.clone(),
            coupling: self.coupling.clone(),
            divergence: self.divergence.clone(),
            implicit_coupling: false,
        }
    }

    /// `||b - A x||_2 / ||b||_2` (0 when `b = 0` and `x = 0`).
    pub fn relative_residual(&self, x: &[f64]) -> f64 {
        let mut ax = vec![0.0; self.unknowns()];
        self.apply(x, &mut ax);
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
