//! Energy flows of one implicit step (method.md §7, exact discrete balance), with moving walls.
//!
//! # Balance with moving walls (**\[DERIVED\]**, extends method.md §7)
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
use crate::particles::kernel::Kernels;
use crate::particles::neighbours::NeighborLists;
use crate::particles::{MaterialTable, Particles};
use crate::reduce;
use crate::Vector;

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

/// `g_kj / r_kj = -w_p'(r)/r` for `r < R_P`, with the kernel constant hoisted (same values as
/// `-Kernels::dw_q(r, R_P) / r`).
struct PressureWeight {
    coef: f64,
    r_p: f64,
}

impl PressureWeight {
    fn new(k: &Kernels) -> Self {
        PressureWeight {
            coef: -k.dw_q(0.0, k.r_p),
            r_p: k.r_p,
        }
    }

    #[inline]
    fn g_over_r(&self, r: f64) -> f64 {
        self.coef * (1.0 - r / self.r_p) / r
    }
}

/// The bulk part from one pass over the `R_P` lists: `(Σ λ D², Σ λ D d^w, Σ λ (CᵀU)²)` with
/// `D_k = Σ_j g_kj e_kj·(u_k - u_j)` over all particles (method.md §3.1), `d^w_k` its
/// wall-velocity part and `(CᵀU)_k = D_k - d^w_k` its fluid part (method.md §3.2). Wall
/// particles without a fluid neighbour take no part (they exchange no energy with the fluid).
#[allow(clippy::too_many_arguments)]
fn bulk_terms<const D: usize>(
    k: &Kernels,
    nl: &NeighborLists<D>,
    p: &Particles<D>,
    mats: &MaterialTable,
    u_new: &[f64],
    walls_move: bool,
    metric: &super::DivergenceMetric,
    ghost: Option<&[bool]>,
) -> (f64, f64, f64) {
    let nf = p.n_fluid;
    let weight = PressureWeight::new(k);
    let fluid_new = |i: usize| Vector::<D>::from_fn(|r, _| u_new[i * D + r]);
    let [bulk, wall_bulk, fluid_bulk] = reduce::sums(p.len(), |kk| {
        let lam = mats.bulk_viscosity[p.type_id[kk] as usize];
        if lam == 0.0 || ghost.is_some_and(|g| g[kk]) {
            return [0.0; 3];
        }
        let is_wall = kk >= nf;
        let (uk_fluid, uk_wall) = if is_wall {
            (Vector::<D>::zeros(), p.u[kk])
        } else {
            (fluid_new(kk), Vector::<D>::zeros())
        };
        let (mut d_fluid, mut d_wall, mut touches_fluid) = (0.0, 0.0, !is_wall);
        for e in nl.within(kk, k.r_p) {
            let j = e.j as usize;
            // a wall–wall pair of stationary walls adds nothing
            if e.r == 0.0 || (is_wall && j >= nf && !walls_move) {
                continue;
            }
            let c = metric.apply(kk, weight.g_over_r(e.r) * e.dx);
            if j < nf {
                touches_fluid = true;
                d_fluid += c.dot(&(uk_fluid - fluid_new(j)));
                if walls_move && is_wall {
                    d_wall += c.dot(&uk_wall);
                }
            } else {
                d_fluid += c.dot(&uk_fluid);
                if walls_move {
                    d_wall += c.dot(&(uk_wall - p.u[j]));
                }
            }
        }
        if !touches_fluid {
            return [0.0; 3];
        }
        let d = d_fluid + d_wall;
        [lam * d * d, lam * d * d_wall, lam * d_fluid * d_fluid]
    });
    (bulk, wall_bulk, fluid_bulk)
}

/// Computes one step's [`EnergyFlows`] from the solved system.
///
/// `p.u` holds `u^n` for fluid and this step's velocities for walls; `u_new` is the solution
/// `U` (component `r` of fluid particle `i` at `D i + r`); `sys` the system just solved;
/// `masses` the fluid masses; `walls_move`: some wall has a velocity (else its terms are
/// skipped); `scratch` is reused for `A U`. The matrix is the one the solver
/// used: `Uᵀ(K + CΛCᵀ)U = UᵀAU - UᵀMU`; `Σ λ (CᵀU)²` from one pass over the `R_P` lists splits
/// off the bulk part; with moving walls a pass over the fluid–wall pairs within `R_V` adds the
/// wall-velocity terms of `𝒟`. Cost: one product with `A` and about one more; reads only, so
/// the trajectory is unchanged. [`pairwise_energy_flows`] evaluates the same from the pair sums.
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
    walls_move: bool,
    scratch: &mut Vec<f64>,
) -> EnergyFlows {
    counted_energy_flows(
        k, nl, p, mats, masses, sys, u_new, dt, walls_move, scratch, None,
    )
}

/// [`step_energy_flows`] over the particles that are not `ghost` (a distributed step: this
/// rank's own rows and pressure carriers, whose terms are the serial ones; `None`: all).
#[allow(clippy::too_many_arguments)]
pub fn counted_energy_flows<const D: usize>(
    k: &Kernels,
    nl: &NeighborLists<D>,
    p: &Particles<D>,
    mats: &MaterialTable,
    masses: &[f64],
    sys: &VelocitySystem,
    u_new: &[f64],
    dt: f64,
    walls_move: bool,
    scratch: &mut Vec<f64>,
    ghost: Option<&[bool]>,
) -> EnergyFlows {
    let nf = p.n_fluid;
    let dtv = dt * k.volume;
    let fluid_new = |i: usize| Vector::<D>::from_fn(|r, _| u_new[i * D + r]);
    let skip = |i: usize| ghost.is_some_and(|g| g[i]);

    // ½ Σ m |U - u^n|² and Uᵀ M U with M = diag(ρ/Δt) as assembled (method.md §3.2)
    let [damping, u_m_u] = reduce::sums(nf, |i| {
        if skip(i) {
            return [0.0; 2];
        }
        let rho = mats.density[p.type_id[i] as usize];
        let ui = fluid_new(i);
        [
            0.5 * masses[i] * (ui - p.u[i]).norm_squared(),
            rho / dt * ui.norm_squared(),
        ]
    });

    // U·AU and the residual term Δt V r·U, r = b - A U (method.md §7)
    scratch.clear();
    scratch.resize(u_new.len(), 0.0);
    sys.apply(u_new, scratch);
    let au = &scratch[..];
    let [u_a_u, u_b] = reduce::sums(u_new.len(), |i| {
        if skip(i / D) {
            return [0.0; 2];
        }
        [au[i] * u_new[i], sys.rhs[i] * u_new[i]]
    });

    let (bulk, wall_bulk, u_cc_u) =
        bulk_terms(k, nl, p, mats, u_new, walls_move, &sys.divergence, ghost);
    // Uᵀ K U of the assembled matrix
    let u_k_u = u_a_u - u_m_u - u_cc_u;

    // Wall-velocity terms of the shear part: Σ_fw c (e·W)² and U·K_fw W (method.md §3.2 rhs)
    let (w_k_w, u_k_w) = if walls_move {
        let factor = k.viscous_coefficient;
        let [ww, uw] = reduce::sums(nf, |i| {
            if skip(i) {
                return [0.0; 2];
            }
            let (ui, ti) = (fluid_new(i), p.type_id[i]);
            let (mut ww, mut uw) = (0.0, 0.0);
            for e in nl.within(i, k.r_v) {
                let j = e.j as usize;
                if j < nf || e.r == 0.0 {
                    continue;
                }
                let mu = mats.mu_pair(ti, p.type_id[j]);
                // c_ij (e·a)(e·b) = c_ij/r² (x·a)(x·b), as the assembler builds K
                let c = factor * mu * (-k.dw_q(e.r, k.r_v)) / e.r / (e.r * e.r)
                    * p.no_slip_factor(j, &e.dx);
                let x_w = e.dx.dot(&p.u[j]);
                ww += c * x_w * x_w;
                uw += c * x_w * e.dx.dot(&ui);
            }
            [ww, uw]
        });
        (ww, uw)
    } else {
        (0.0, 0.0)
    };

    EnergyFlows {
        // 2𝒟_μ = Σ c (e·(u_j - u_i))² = UᵀKU - 2 U·K_fw W + Σ_fw c (e·W)²
        viscous: dtv * (u_k_u - 2.0 * u_k_w + w_k_w),
        bulk: dtv * bulk,
        damping,
        // W·∂_W 𝒟: shear Σ_fw c (e·(W - U))(e·W), bulk Σ λ D d^w
        wall_work: dtv * (w_k_w - u_k_w + wall_bulk),
        residual_work: dtv * (u_b - u_a_u),
    }
}

/// The same flows as [`step_energy_flows`], with the dissipation evaluated from the pair sums of
/// `𝒟` (method.md §7) instead of the assembled matrix: an independent check that the matrix the
/// solver used is the dissipation function's (tests; about three times the cost).
#[allow(clippy::too_many_arguments)]
pub fn pairwise_energy_flows<const D: usize>(
    k: &Kernels,
    nl: &NeighborLists<D>,
    p: &Particles<D>,
    mats: &MaterialTable,
    masses: &[f64],
    sys: &VelocitySystem,
    u_new: &[f64],
    dt: f64,
) -> EnergyFlows {
    let nf = p.n_fluid;
    let dtv = dt * k.volume;
    let fluid_new = |i: usize| Vector::<D>::from_fn(|r, _| u_new[i * D + r]);
    // u^{n+1} for fluid, the prescribed velocity for walls
    let velocity = |i: usize| if i < nf { fluid_new(i) } else { p.u[i] };
    let damping: f64 = (0..nf)
        .map(|i| 0.5 * masses[i] * (fluid_new(i) - p.u[i]).norm_squared())
        .sum();
    let mut au = vec![0.0; u_new.len()];
    sys.apply(u_new, &mut au);
    let r_dot_u: f64 = (au.iter().zip(&sys.rhs).zip(u_new))
        .map(|((au, b), u)| (b - au) * u)
        .sum();
    // shear: Σ_fluid pairs c (e·u_ij)² + Σ_fluid-wall c (e·u_ij)²; wall power c (e·u_ij)(e·W_j)
    let factor = k.viscous_coefficient;
    let (mut viscous, mut wall_work) = (0.0, 0.0);
    for i in 0..nf {
        let (ui, ti) = (fluid_new(i), p.type_id[i]);
        for e in nl.within(i, k.r_v) {
            let j = e.j as usize;
            let mu = mats.mu_pair(ti, p.type_id[j]);
            if e.r == 0.0 || mu == 0.0 {
                continue;
            }
            let mut c = factor * mu * (-k.dw_q(e.r, k.r_v)) / e.r / (e.r * e.r);
            if j >= nf {
                c *= p.no_slip_factor(j, &e.dx);
            }
            let uj = velocity(j);
            let x_du = e.dx.dot(&(uj - ui));
            if j < nf {
                viscous += 0.5 * c * x_du * x_du; // each pair is seen from both ends
            } else {
                viscous += c * x_du * x_du;
                wall_work += c * x_du * e.dx.dot(&uj);
            }
        }
    }
    // bulk: Σ_k λ_k D_k², wall power λ_k D_k d^w_k, over particles touching fluid
    let mut bulk = 0.0;
    for kk in 0..p.len() {
        let lam = mats.bulk_viscosity[p.type_id[kk] as usize];
        let list = nl.within(kk, k.r_p);
        if lam == 0.0 || (kk >= nf && list.iter().all(|e| e.j as usize >= nf)) {
            continue;
        }
        let wall_only = |i: usize| if i < nf { Vector::<D>::zeros() } else { p.u[i] };
        let (mut d, mut d_wall) = (0.0, 0.0);
        for e in list.iter().filter(|e| e.r > 0.0) {
            let c = sys.divergence.apply(kk, (-k.dw_q(e.r, k.r_p) / e.r) * e.dx);
            let j = e.j as usize;
            d += c.dot(&(velocity(kk) - velocity(j)));
            d_wall += c.dot(&(wall_only(kk) - wall_only(j)));
        }
        bulk += lam * d * d;
        wall_work += lam * d * d_wall;
    }
    EnergyFlows {
        viscous: dtv * viscous,
        bulk: dtv * bulk,
        damping,
        wall_work: dtv * wall_work,
        residual_work: dtv * r_dot_u,
    }
}

#[cfg(test)]
mod tests {
    //! The flows use the conventions of the assembled matrix: for stationary walls
    //! `viscous + bulk = Δt V Uᵀ(A - M)U` (method.md §7).
    use super::*;
    use crate::scene::Scene;
    use crate::solver::{NativeCg, Preconditioner, SolverSettings};
    use crate::step::{scene_kernels, Simulation, SimulationOptions};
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

    struct Case {
        sim: Simulation<2>,
        sys: VelocitySystem,
        u: Vec<f64>,
    }

    /// Random fluid velocities `U`, and random wall velocities if `moving_walls`, with the
    /// system assembled for them (u* = 0, ε = 0, so `b` holds only the wall terms).
    fn case(moving_walls: bool) -> Case {
        let mut sim = simulation();
        let (nf, n) = (sim.particles.n_fluid, sim.particles.len());
        assert!(nf > 50 && n - nf > 50);
        if moving_walls {
            let w = pseudo_random(2 * n);
            for i in nf..n {
                sim.particles.u[i] = Vector::<2>::new(w[2 * i], w[2 * i + 1]);
            }
        }
        let u = pseudo_random(2 * nf + 7)[7..].to_vec();
        let k = scene_kernels(&sim.scene);
        let terms = SystemTerms {
            viscosity: true,
            walls: true,
        };
        let sys = assemble_velocity_system(
            &k,
            &sim.neighbors,
            &sim.particles,
            &sim.materials,
            &vec![0.0; n],
            &vec![Vector::<2>::zeros(); nf],
            sim.scene.dt,
            terms,
        );
        Case { sim, sys, u }
    }

    fn flows(c: &Case, walls_move: bool) -> (EnergyFlows, EnergyFlows) {
        let s = &c.sim;
        let k = scene_kernels(&s.scene);
        let (nl, p, m, dt) = (&s.neighbors, &s.particles, &s.materials, s.scene.dt);
        (
            step_energy_flows(
                &k,
                nl,
                p,
                m,
                s.masses(),
                &c.sys,
                &c.u,
                dt,
                walls_move,
                &mut vec![],
            ),
            pairwise_energy_flows(&k, nl, p, m, s.masses(), &c.sys, &c.u, dt),
        )
    }

    /// `U·AU` and `UᵀMU` of the assembled system.
    fn quadratic_forms(c: &Case) -> (f64, f64) {
        let (p, dt) = (&c.sim.particles, c.sim.scene.dt);
        let mut au = vec![0.0; c.u.len()];
        c.sys.matrix.mul_vec(&c.u, &mut au);
        let uau = au.iter().zip(&c.u).map(|(a, b)| a * b).sum();
        let umu = (0..p.n_fluid)
            .map(|i| {
                let rho = c.sim.materials.density[p.type_id[i] as usize];
                rho / dt * (c.u[2 * i].powi(2) + c.u[2 * i + 1].powi(2))
            })
            .sum();
        (uau, umu)
    }

    fn assert_same(a: &EnergyFlows, b: &EnergyFlows, scale: f64) {
        for (name, x, y) in [
            ("viscous", a.viscous, b.viscous),
            ("bulk", a.bulk, b.bulk),
            ("damping", a.damping, b.damping),
            ("wall_work", a.wall_work, b.wall_work),
            ("residual_work", a.residual_work, b.residual_work),
        ] {
            assert!(
                (x - y).abs() <= 1e-10 * scale,
                "{name}: from the matrix {x:e}, from the pair sums {y:e}"
            );
        }
    }

    #[test]
    fn pairwise_dissipation_is_the_assembled_quadratic_form_for_walls_at_rest() {
        let c = case(false);
        let (cheap, pairwise) = flows(&c, false);
        let (uau, umu) = quadratic_forms(&c);
        let dtv = c.sim.scene.dt * c.sim.kernels.volume;
        // method.md §7: 2𝒟 Δt = Δt V Uᵀ(K + CΛCᵀ)U, with K, CΛCᵀ as the solver saw them
        let expected = dtv * (uau - umu);
        let got = pairwise.viscous + pairwise.bulk;
        assert!(pairwise.viscous > 0.1 * got && pairwise.bulk > 0.1 * got);
        assert!(
            (got - expected).abs() <= 1e-10 * expected,
            "2𝒟 Δt = {got:e}, Δt V Uᵀ(K + CΛCᵀ)U = {expected:e}"
        );
        assert_eq!(pairwise.wall_work, 0.0, "walls at rest do no work");
        // b = 0 here, so Δt V r·U = -Δt V UᵀAU; damping against u^n = 0 is ½ Σ m U²
        assert!((pairwise.residual_work + dtv * uau).abs() <= 1e-12 * dtv * uau);
        assert!((pairwise.damping - 0.5 * dtv * umu).abs() <= 1e-12 * dtv * umu);
        assert_same(&cheap, &pairwise, dtv * uau);
    }

    #[test]
    fn wall_work_is_the_power_of_the_wall_terms_of_the_right_hand_side() {
        // With U = 0 in b, b = K_fw W - C Λ d^w; Euler's identity U·∂_U 𝒟 = 2𝒟 - W·∂_W 𝒟 gives
        // Δt V U·(b - (K + CΛCᵀ)U) = wall_work - viscous - bulk for any U (module doc).
        let c = case(true);
        let (cheap, pairwise) = flows(&c, true);
        let (uau, umu) = quadratic_forms(&c);
        let u_b: f64 = c.sys.rhs.iter().zip(&c.u).map(|(b, x)| b * x).sum();
        let dtv = c.sim.scene.dt * c.sim.kernels.volume;
        let lhs = dtv * (u_b - (uau - umu));
        let rhs = pairwise.wall_work - pairwise.viscous - pairwise.bulk;
        let scale = pairwise.wall_work.abs() + pairwise.viscous + pairwise.bulk;
        assert!(pairwise.wall_work.abs() > 1e-3 * scale);
        assert!(
            (lhs - rhs).abs() <= 1e-10 * scale,
            "Δt V U·(b_wall - (K + CΛCᵀ)U) = {lhs:e}, wall_work - 2𝒟Δt = {rhs:e}"
        );
        assert_same(&cheap, &pairwise, dtv * uau);
    }
}
