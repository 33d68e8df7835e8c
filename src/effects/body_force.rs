//! Per-phase body force (`[[phase]] body_force`, N/m³): `F_i += V f_{t_i}` on fluid particles,
//! beside gravity's `m_i g` (method.md §2 step 11), with the potential `U = -Σ V f_{t_i}·x_i`
//! that joins gravity's in the energy (method.md §7). It drives a flow by a force on one phase
//! only, such as the forced disk of `docs/validation/lattice-rigidity.md` §5, without the
//! hydrostatic pressure a gravity on every phase would bring.

use crate::scene::Material;
use crate::Vector;

/// `V f` of every material type (zero for walls and for phases without a body force).
#[derive(Debug, Clone)]
pub struct BodyForce<const D: usize> {
    per_type: Vec<Vector<D>>,
}

impl<const D: usize> BodyForce<D> {
    /// The body forces of `materials` (phases first, as [`crate::scene::Scene::materials`])
    /// for particles of volume `volume`; `None` when no phase has a non-zero one.
    pub fn of(materials: &[Material], volume: f64) -> Option<Self> {
        let per_type: Vec<Vector<D>> = materials
            .iter()
            .map(|m| {
                let mut v = Vector::<D>::zeros();
                if let Some(f) = &m.body_force {
                    for (k, c) in f.iter().take(D).enumerate() {
                        v[k] = volume * c;
                    }
                }
                v
            })
            .collect();
        per_type
            .iter()
            .any(|v| v.iter().any(|c| *c != 0.0))
            .then_some(BodyForce { per_type })
    }

    /// Adds `V f_t` to the first `forces.len()` (fluid) forces.
    pub fn add_forces(&self, type_id: &[u16], forces: &mut [Vector<D>]) {
        for (f, t) in forces.iter_mut().zip(type_id) {
            *f += self.per_type[*t as usize];
        }
    }

    /// `U = -Σ V f_t·x` over the first `n_fluid` particles, from unwrapped positions.
    pub fn potential(&self, type_id: &[u16], x: &[Vector<D>], n_fluid: usize) -> f64 {
        -type_id
            .iter()
            .zip(x)
            .take(n_fluid)
            .map(|(t, x)| self.per_type[*t as usize].dot(x))
            .sum::<f64>()
    }
}

impl<const D: usize> super::Effect<D> for BodyForce<D> {
    fn name(&self) -> &'static str {
        "body_force"
    }
    fn has_forces(&self) -> bool {
        true
    }
    fn add_forces(&mut self, s: &super::StepState<D>, f: &mut [Vector<D>]) {
        BodyForce::add_forces(self, &s.particles.type_id, f);
    }
    fn energy_column(&self) -> Option<super::EnergyColumn> {
        Some(super::EnergyColumn::GravityPotential)
    }
    fn energy(&self, s: &super::StepState<D>) -> f64 {
        let p = s.particles;
        if s.ghost.is_none() {
            return self.potential(&p.type_id, &p.x_unwrapped, p.n_fluid);
        }
        -(0..p.n_fluid)
            .filter(|&i| s.counts(i))
            .map(|i| self.per_type[p.type_id[i] as usize].dot(&p.x_unwrapped[i]))
            .sum::<f64>()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn material(name: &str, body_force: Option<Vec<f64>>) -> Material {
        Material {
            name: name.into(),
            density: 1000.0,
            shear_viscosity: 0.0,
            bulk_modulus: 0.0,
            bulk_viscosity: 0.0,
            surface_tension: 0.0,
            body_force,
        }
    }

    #[test]
    fn force_is_minus_the_gradient_of_the_potential_and_only_on_its_phase() {
        let mats = [
            material("liquid", None),
            material("disk", Some(vec![1.5, 882.0])),
            material("wall", None),
        ];
        let b = BodyForce::<2>::of(&mats, 4e-4).expect("one phase has a body force");
        let type_id = [0u16, 1, 1, 2];
        let x = vec![Vector::<2>::new(0.1, 0.2); 4];
        let mut f = vec![Vector::<2>::zeros(); 3];
        b.add_forces(&type_id, &mut f);
        assert_eq!(f[0], Vector::<2>::zeros());
        assert!((f[1] - Vector::<2>::new(6e-4, 0.3528)).norm() < 1e-15);
        // -dU/dx of particle 1, by central differences
        let h = 1e-6;
        for k in 0..2 {
            let (mut xp, mut xm) = (x.clone(), x.clone());
            xp[1][k] += h;
            xm[1][k] -= h;
            let grad = (b.potential(&type_id, &xp, 3) - b.potential(&type_id, &xm, 3)) / (2.0 * h);
            assert!(
                (-grad - f[1][k]).abs() < 1e-9,
                "component {k}: {grad} against {}",
                f[1][k]
            );
        }
        // the wall particle (index 3, beyond n_fluid) carries none
        assert_eq!(b.potential(&type_id, &x, 3), b.potential(&type_id, &x, 4));
        assert!(BodyForce::<2>::of(&[material("a", Some(vec![0.0, 0.0]))], 1.0).is_none());
    }
}
