//! Energy flows of one implicit step (method.md §7, exact discrete balance), with moving walls.
//!
//! # Balance with moving walls (**[DERIVED]**, extends method.md §7)
//!
//! Let `U = u^{n+1}` (fluid, unknown) and `W` the prescribed wall velocities of the step. The
//! assembled system (method.md §3.2) is, per volume, `M(U - u*) + (K + CΛCᵀ) U = K_fw W - C p - r`
//! with `K_fw W = Σ_{wall j} c_ij e eᵀ W_j` and `p = κ ε⁺ + Λ d^w`, where `d^w_k` is the
//! wall-velocity part of `D_k` (method.md §3.2). Both wall terms are the `W`-derivative part of
//! the dissipation function `𝒟(U, W)` of method.md §7 (seed eq. 6) evaluated with the wall
//! velocities: `∂_U 𝒟 = V((K + CΛCᵀ) U - K_fw W + C Λ d^w)`. Dotting the system with `Δt V U`
//! (as method.md §7 does) and using Euler's identity `U·∂_U 𝒟 + W·∂_W 𝒟 = 2𝒟` (𝒟 is
//! quadratic) gives
//!
//! `H^{n+1} - H^n = -Δt 2𝒟(U, W) - ½ Σ m |U - u^n|² + Δt W·∂_W 𝒟 - Δt V r·U + 𝓡^n`.
//!
//! So the wall work is `Δt W·∂_W 𝒟`, the power of the forces the walls need to keep their
//! prescribed velocity; for `W = 0` the dissipation is `Δt V Uᵀ(K + CΛCᵀ)U` of method.md §7.

use super::VelocitySystem;
use crate::kernel::Kernels;
use crate::neighbors::NeighborLists;
use crate::particles::{MaterialTable, Particles};
use crate::Vector;
use rayon::prelude::*;

/// Energy that left or entered the fluid, per step or summed over steps (J, J/m in 2D).
///
/// `H^{n+1} = H^n - viscous - bulk - damping + wall_work - residual_work + 𝓡^n` for each step
/// (module doc); 𝓡 = 0 for κ = σ = 0.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct EnergyFlows {
    /// Shear-viscous dissipation `Δt V Σ_pairs c_ij (e_ij·u_ij)²` (2𝒟 of the μ term).
    pub viscous: f64,
    /// Bulk-viscous dissipation `Δt V Σ_k λ_k D_k(u)²` (2𝒟 of the λ term).
    pub bulk: f64,
    /// Implicit-Euler damping `½ Σ m |u^{n+1} - u^n|²`.
    pub damping: f64,
    /// Work done by moving walls, `Δt W·∂_W 𝒟` (0 for stationary walls).
    pub wall_work: f64,
    /// Solver-residual term `Δt V r·U`, `r = b - A U`.
    pub residual_work: f64,
}

impl EnergyFlows {
    /// Adds another step's flows.
    pub fn accumulate(&mut self, step: &EnergyFlows) {
        self.viscous += step.viscous;
        self.bulk += step.bulk;
        self.damping += step.damping;
        self.wall_work += step.wall_work;
        self.residual_work += step.residual_work;
    }

    /// `viscous + bulk + damping - wall_work`: what `H` lost, up to the residual term and 𝓡.
    pub fn net_loss(&self) -> f64 {
        self.viscous + self.bulk + self.damping - self.wall_work
    }
}

/// Computes one step's [`EnergyFlows`] from the solved system.
///
/// `p.u` holds `u^n` for fluid and this step's velocities for walls; `u_new` is the solution
/// `U` (component `r` of fluid particle `i` at `D i + r`); `sys` the system just solved;
/// `masses` the fluid masses; `scratch` is reused for `A U`. Costs one product with `A` and one
/// pass over the `R_V` and `R_P` neighbour lists; reads only, so the trajectory is unchanged.
#[allow(clippy::too_many_arguments)]
pub fn step_energy_flows<const D: usize>(
    k: &Kernels,
    nl: &NeighborLists<D>,
    p: &Particles<D>,
    mats: &MaterialTable,
    masses: &[f64],
    sys: &VelocitySystem,
    u_new: &[f64],
    dt: f64,
    viscosity: bool,
    scratch: &mut Vec<f64>,
) -> EnergyFlows {
    let nf = p.n_fluid;
    let dtv = dt * k.volume;
    let fluid_new = |i: usize| Vector::<D>::from_fn(|r, _| u_new[i * D + r]);
    // u^{n+1} for fluid, the prescribed velocity for walls
    let velocity = |i: usize| if i < nf { fluid_new(i) } else { p.u[i] };

    let damping: f64 = (0..nf)
        .into_par_iter()
        .map(|i| 0.5 * masses[i] * (fluid_new(i) - p.u[i]).norm_squared())
        .sum();

    // method.md §7: residual term Δt V r·U with r = b - A U
    scratch.clear();
    scratch.resize(u_new.len(), 0.0);
    sys.matrix.mul_vec(u_new, scratch);
    let r_dot_u: f64 = (scratch.par_iter().zip(&sys.rhs).zip(u_new))
        .map(|((au, b), u)| (b - au) * u)
        .sum();

    // Shear term: 2𝒟_μ = Σ_fluid pairs c (e·u_ij)² + Σ_fluid-wall c (e·u_ij)² (method.md §3.3,
    // with wall velocities); wall power c (e·u_ij)(e·W_j) for each fluid-wall pair.
    let (viscous, wall_viscous) = if viscosity {
        let factor = 2.0 * (D as f64 + 2.0);
        (0..nf)
            .into_par_iter()
            .map(|i| {
                let (ui, ti) = (fluid_new(i), p.type_id[i]);
                let (mut dissipated, mut wall) = (0.0, 0.0);
                for e in nl.within(i, k.r_v) {
                    let j = e.j as usize;
                    let mu = mats.mu_pair(ti, p.type_id[j]);
                    if e.r == 0.0 || mu == 0.0 {
                        continue;
                    }
                    // c_ij (e·a)(e·b) = c_ij/r² (x·a)(x·b), as the assembler builds K
                    let c = factor * mu * (-k.dw_q(e.r, k.r_v)) / e.r / (e.r * e.r);
                    let uj = velocity(j);
                    let x_du = e.dx.dot(&(uj - ui));
                    if j < nf {
                        dissipated += 0.5 * c * x_du * x_du; // each pair is seen from both ends
                    } else {
                        dissipated += c * x_du * x_du;
                        wall += c * x_du * e.dx.dot(&uj);
                    }
                }
                (dissipated, wall)
            })
            .reduce(|| (0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1))
    } else {
        (0.0, 0.0)
    };

    // Bulk term: 2𝒟_λ = Σ_k λ_k D_k², D_k = Σ_j g_kj e_kj·(u_k - u_j) over all particles
    // (method.md §3.1); wall power λ_k D_k d^w_k with d^w_k the wall-velocity part of D_k.
    let (bulk, wall_bulk) = (0..p.len())
        .into_par_iter()
        .map(|kk| {
            let lam = mats.bulk_viscosity[p.type_id[kk] as usize];
            if lam == 0.0 {
                return (0.0, 0.0);
            }
            let uk = velocity(kk);
            let uk_wall = if kk < nf { Vector::<D>::zeros() } else { uk };
            let (mut d, mut d_wall) = (0.0, 0.0);
            for e in nl.within(kk, k.r_p) {
                if e.r == 0.0 {
                    continue;
                }
                let j = e.j as usize;
                let g_over_r = -k.dw_q(e.r, k.r_p) / e.r;
                d += g_over_r * e.dx.dot(&(uk - velocity(j)));
                if kk >= nf || j >= nf {
                    let uj_wall = if j < nf { Vector::<D>::zeros() } else { p.u[j] };
                    d_wall += g_over_r * e.dx.dot(&(uk_wall - uj_wall));
                }
            }
            (lam * d * d, lam * d * d_wall)
        })
        .reduce(|| (0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));

    EnergyFlows {
        viscous: dtv * viscous,
        bulk: dtv * bulk,
        damping,
        wall_work: dtv * (wall_viscous + wall_bulk),
        residual_work: dtv * r_dot_u,
    }
}

#[cfg(test)]
mod tests {
    //! The flows use the conventions of the assembled matrix: for stationary walls
    //! `viscous + bulk = Δt V Uᵀ(A - M)U` (method.md §7).
    use super::*;
    use crate::scene::Scene;
    use crate::simulation::{scene_kernels, Simulation, SimulationOptions};
    use crate::solver::{NativeCg, Preconditioner, SolverSettings};
    use crate::system::{assemble_velocity_system, SystemTerms};

    const SCENE: &str = r#"
dim = 2
spacing = 0.1
dt = 1e-3
end_time = 1.0
[domain]
min = [-0.5, -0.5]
max = [1.5, 1.5]
[[phase]]
name = "a"
density = 1000.0
shear_viscosity = 0.7
bulk_viscosity = 30.0
[[phase]]
name = "b"
density = 10.0
shear_viscosity = 0.2
bulk_viscosity = 5.0
[[wall]]
name = "tank"
density = 1000.0
shear_viscosity = 0.4
bulk_viscosity = 20.0
geometry = { shape = "tank", min = [0.0, 0.0], max = [1.0, 1.0] }
[[region]]
phase = "a"
geometry = { shape = "box", min = [0.0, 0.0], max = [1.0, 0.6] }
[[region]]
phase = "b"
geometry = { shape = "box", min = [0.0, 0.6], max = [1.0, 1.0] }
"#;

    fn pseudo_random(n: usize) -> Vec<f64> {
        let mut s: u64 = 12345;
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
            })
            .collect()
    }

    fn simulation() -> Simulation<2> {
        let scene = Scene::from_toml_str(SCENE, "<test>", &[]).unwrap();
        let solver = NativeCg::new(
            SolverSettings {
                rtol: 1e-10,
                max_iterations: 1000,
            },
            Preconditioner::BlockJacobi,
        );
        Simulation::<2>::new(scene, Box::new(solver), SimulationOptions::default())
    }

    #[test]
    fn dissipation_equals_the_assembled_quadratic_form_and_residual_is_b_minus_au() {
        let sim = simulation();
        let k = scene_kernels(&sim.scene);
        let p = &sim.particles;
        let nf = p.n_fluid;
        assert!(nf > 50 && p.n_wall() > 50);
        let u = pseudo_random(2 * nf);
        let u_star = vec![Vector::<2>::zeros(); nf];
        let strain = vec![0.0; p.len()];
        let dt = sim.scene.dt;
        let terms = SystemTerms {
            viscosity: true,
            walls: true,
        };
        let sys = assemble_velocity_system(
            &k,
            &sim.neighbors,
            p,
            &sim.materials,
            &strain,
            &u_star,
            dt,
            terms,
        );
        let flows = step_energy_flows(
            &k,
            &sim.neighbors,
            p,
            &sim.materials,
            sim.masses(),
            &sys,
            &u,
            dt,
            true,
            &mut vec![],
        );
        // Uᵀ A U, and Uᵀ M U from the diagonal density term
        let mut au = vec![0.0; u.len()];
        sys.matrix.mul_vec(&u, &mut au);
        let uau: f64 = au.iter().zip(&u).map(|(a, b)| a * b).sum();
        let umu: f64 = (0..nf)
            .map(|i| {
                let rho = sim.materials.density[p.type_id[i] as usize];
                rho / dt * (u[2 * i].powi(2) + u[2 * i + 1].powi(2))
            })
            .sum();
        let dtv = dt * k.volume;
        let expected = dtv * (uau - umu);
        let got = flows.viscous + flows.bulk;
        assert!(flows.viscous > 0.0 && flows.bulk > 0.0);
        assert!(
            (got - expected).abs() <= 1e-9 * expected,
            "2𝒟 Δt = {got:e}, Δt V Uᵀ(K + CΛCᵀ)U = {expected:e}"
        );
        assert_eq!(flows.wall_work, 0.0, "walls at rest do no work");
        // b = 0 here, so Δt V r·U = -Δt V UᵀAU
        assert!((flows.residual_work + dtv * uau).abs() <= 1e-12 * dtv * uau);
        // damping against u^n = 0
        let half_mu2: f64 = (0..nf)
            .map(|i| 0.5 * sim.masses()[i] * (u[2 * i].powi(2) + u[2 * i + 1].powi(2)))
            .sum();
        assert!((flows.damping - half_mu2).abs() <= 1e-12 * half_mu2);
    }

    #[test]
    fn wall_work_is_the_power_of_the_wall_terms_of_the_right_hand_side() {
        // With wall velocities W and U = 0 the assembled rhs holds K_fw W - C Λ d^w; the flows
        // must satisfy U·∂_U 𝒟 = 2𝒟 - W·∂_W 𝒟 for any U, i.e. (module doc)
        // Δt V U·(rhs_wall - (K + CΛCᵀ)U) = wall_work - viscous - bulk.
        let mut sim = simulation();
        let k = scene_kernels(&sim.scene);
        let nf = sim.particles.n_fluid;
        let n = sim.particles.len();
        let w = pseudo_random(2 * n);
        for i in nf..n {
            sim.particles.u[i] = Vector::<2>::new(w[2 * i], w[2 * i + 1]);
        }
        let p = &sim.particles;
        let u = pseudo_random(2 * nf + 7)[7..].to_vec();
        let strain = vec![0.0; n];
        let dt = sim.scene.dt;
        let terms = SystemTerms {
            viscosity: true,
            walls: true,
        };
        let u_star = vec![Vector::<2>::zeros(); nf];
        let sys = assemble_velocity_system(
            &k,
            &sim.neighbors,
            p,
            &sim.materials,
            &strain,
            &u_star,
            dt,
            terms,
        );
        let flows = step_energy_flows(
            &k,
            &sim.neighbors,
            p,
            &sim.materials,
            sim.masses(),
            &sys,
            &u,
            dt,
            true,
            &mut vec![],
        );
        let mut au = vec![0.0; u.len()];
        sys.matrix.mul_vec(&u, &mut au);
        let umu: f64 = (0..nf)
            .map(|i| {
                let rho = sim.materials.density[p.type_id[i] as usize];
                rho / dt * (u[2 * i].powi(2) + u[2 * i + 1].powi(2))
            })
            .sum();
        let u_rhs: f64 = sys.rhs.iter().zip(&u).map(|(b, x)| b * x).sum();
        let uau: f64 = au.iter().zip(&u).map(|(a, b)| a * b).sum();
        let dtv = dt * k.volume;
        let lhs = dtv * (u_rhs - (uau - umu));
        let rhs = flows.wall_work - flows.viscous - flows.bulk;
        let scale = flows.wall_work.abs() + flows.viscous + flows.bulk;
        assert!(flows.wall_work.abs() > 1e-3 * scale);
        assert!(
            (lhs - rhs).abs() <= 1e-9 * scale,
            "Δt V U·(b_wall - (K + CΛCᵀ)U) = {lhs:e}, wall_work - 2𝒟Δt = {rhs:e}"
        );
    }
}
