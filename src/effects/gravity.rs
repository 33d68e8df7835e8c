//! Gravity (method.md §2 step 11): `F_i += m_i g` on fluid particles.

use crate::Vector;

/// Uniform gravity.
#[derive(Debug, Clone, Copy)]
pub struct Gravity<const D: usize> {
    /// Acceleration (m/s²).
    pub g: Vector<D>,
}

impl<const D: usize> Gravity<D> {
    /// Adds `m g` to the first `masses.len()` (fluid) forces.
    pub fn add_forces(&self, masses: &[f64], forces: &mut [Vector<D>]) {
        for (f, m) in forces.iter_mut().zip(masses) {
            *f += *m * self.g;
        }
    }

    /// `U_grav = -Σ m g·x` over fluid particles (method.md §7), from unwrapped positions.
    pub fn potential(&self, masses: &[f64], x: &[Vector<D>]) -> f64 {
        -masses
            .iter()
            .zip(x)
            .map(|(m, x)| m * self.g.dot(x))
            .sum::<f64>()
    }
}

impl<const D: usize> super::Effect<D> for Gravity<D> {
    fn name(&self) -> &'static str {
        "gravity"
    }
    fn has_forces(&self) -> bool {
        true
    }
    fn add_forces(&mut self, s: &super::StepState<D>, f: &mut [Vector<D>]) {
        Gravity::add_forces(self, s.masses, f);
    }
    fn energy_column(&self) -> Option<super::EnergyColumn> {
        Some(super::EnergyColumn::GravityPotential)
    }
    fn energy(&self, s: &super::StepState<D>) -> f64 {
        if s.ghost.is_none() {
            return self.potential(s.masses, &s.particles.x_unwrapped);
        }
        let x = &s.particles.x_unwrapped;
        -(0..s.masses.len())
            .map(|i| {
                if s.counts(i) {
                    s.masses[i] * self.g.dot(&x[i])
                } else {
                    0.0
                }
            })
            .sum::<f64>()
    }
}
