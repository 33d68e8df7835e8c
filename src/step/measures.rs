//! What a simulation reports about its state: energies (method.md §7), momenta and the
//! pressure field (method.md §4).

use super::Simulation;
use crate::effects::{elastic, EnergyColumn};
use crate::particles::kernel::ElasticKernel;
use crate::reduce;
use crate::Vector;
use rayon::prelude::*;

impl<const D: usize> Simulation<D> {
    /// Kinetic energy `Σ ½ m |u|²` of the fluid (this rank's own in a distributed step).
    pub fn kinetic_energy(&self) -> f64 {
        let (u, m) = (&self.particles.u, &self.masses);
        reduce::sum(self.counted_fluid(), |i| 0.5 * m[i] * u[i].norm_squared())
    }

    /// The fluid particles the measures sum over: all of them, or in a distributed step this
    /// rank's own (they come first).
    fn counted_fluid(&self) -> usize {
        self.distribution
            .as_ref()
            .map_or(self.particles.n_fluid, |d| d.owned_fluid())
    }

    /// Fluid masses.
    pub fn masses(&self) -> &[f64] {
        &self.masses
    }

    /// The potential energy of one `diagnostics.csv` column: the sum over the effects whose
    /// [`Effect::energy_column`] it is, in pipeline order (0 without any).
    fn column_energy(&self, column: EnergyColumn) -> f64 {
        let s = step_state!(self);
        self.pipeline
            .iter()
            .filter(|e| e.energy_column() == Some(column))
            .fold(0.0, |sum, e| sum + e.energy(&s))
    }

    /// Elastic energy `Σ ½ κ (ε⁺)² V` over all particles (method.md §7); with a separate
    /// elastic kernel, [`elastic::own_kernel_energy`] (the stabiliser's `U_s` included); with
    /// the repulsive core, its `U_c` too ([`crate::effects::RepulsiveCore::energy`]).
    pub fn elastic_energy(&self) -> f64 {
        self.column_energy(EnergyColumn::Elastic)
    }

    /// Surface energy `U_A + U_G` (0 without surface tension).
    pub fn surface_energy(&self) -> f64 {
        self.column_energy(EnergyColumn::Surface)
    }

    /// Potential of the uniform external forces from unwrapped positions: gravity's
    /// `-Σ m g·x` plus the body forces' `-Σ V f·x` (0 without either).
    pub fn gravity_energy(&self) -> f64 {
        self.column_energy(EnergyColumn::GravityPotential)
    }

    /// Conservative forces on fluid particles at the current positions: every effect's force,
    /// the published elastic force `-V C (κ ε⁺)` included (method.md §7, test 1). Needs
    /// current densities.
    pub fn conservative_forces(&mut self) -> Vec<Vector<D>> {
        let nf = self.particles.n_fluid;
        let mut f = vec![Vector::<D>::zeros(); nf];
        for e in self.pipeline.iter_mut().filter(|e| e.has_forces()) {
            e.add_forces(&step_state!(self), &mut f);
        }
        f
    }

    /// Potential energy `U_el + U_A + U_G + U_grav` at the current positions.
    pub fn potential_energy(&self) -> f64 {
        self.elastic_energy() + self.surface_energy() + self.gravity_energy()
    }

    /// Fluid linear momentum `Σ m u`.
    pub fn momentum(&self) -> Vector<D> {
        let nf = self.counted_fluid();
        self.particles.u[..nf]
            .iter()
            .zip(&self.masses)
            .map(|(u, m)| *m * u)
            .sum()
    }

    /// Fluid angular momentum `Σ m x × u` about the origin, from unwrapped positions.
    pub fn angular_momentum(&self) -> Vec<f64> {
        let p = &self.particles;
        let mut l = [0.0; 3];
        for i in 0..self.counted_fluid() {
            let (x, u, m) = (&p.x_unwrapped[i], &p.u[i], self.masses[i]);
            if D == 2 {
                l[2] += m * (x[0] * u[1] - x[1] * u[0]);
            } else {
                l[0] += m * (x[1] * u[2] - x[2] * u[1]);
                l[1] += m * (x[2] * u[0] - x[0] * u[2]);
                l[2] += m * (x[0] * u[1] - x[1] * u[0]);
            }
        }
        if D == 2 {
            vec![l[2]]
        } else {
            l.to_vec()
        }
    }

    /// Largest fluid speed.
    pub fn max_speed(&self) -> f64 {
        let nf = self.counted_fluid();
        self.particles.u[..nf]
            .par_iter()
            .map(|u| u.norm())
            .reduce(|| 0.0, f64::max)
    }

    /// The pressure the last mixed solve left for the next one's start.
    pub fn carried_pressure(&self) -> &crate::system::CarriedPressure {
        &self.carried_pressure
    }

    /// Pressure `P_k = λ_k D_k(u) + κ_k ε_k⁺` of every particle with the current velocities and
    /// neighbour lists (method.md §4). With a separate elastic kernel the elastic part is the
    /// pair forces' virial ([`elastic::virial_pressure`]), which also holds the stabiliser's.
    pub fn pressure(&self) -> Vec<f64> {
        let (k, p, nl, mats, strain) = (
            &self.kernels,
            &self.particles,
            &self.neighbors,
            &self.materials,
            &self.strain,
        );
        let own_kernel = k.elastic != ElasticKernel::Pressure;
        // this step's measure (the plain one before the first step)
        let plain = crate::system::DivergenceMetric::default();
        let metric = match &self.assembler.divergence {
            m if m.covers(p.len()) => m,
            _ => &plain,
        };
        let (mut pi, mut pi_p) = (vec![], vec![]);
        if own_kernel {
            elastic::own_kernel_pressures(k, p, mats, strain, &self.strain_p, &mut pi, &mut pi_p);
        }
        (0..p.len())
            .into_par_iter()
            .map(|i| {
                let t = p.type_id[i] as usize;
                let mut d = 0.0;
                for e in nl.within(i, k.r_p) {
                    if e.r > 0.0 {
                        let c = metric.apply(i, (-k.dw_q(e.r, k.r_p) / e.r) * e.dx);
                        d += c.dot(&(p.u[i] - p.u[e.j as usize]));
                    }
                }
                let elastic = if own_kernel {
                    elastic::virial_pressure(k, nl, &pi, &pi_p, i)
                } else {
                    mats.bulk_modulus[t] * strain[i].max(0.0)
                };
                mats.bulk_viscosity[t] * d + elastic
            })
            .collect()
    }
}
