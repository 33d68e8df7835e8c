//! Periodic wrap (method.md §2 step 4), on the scene's periodic axes only.

use crate::particles::neighbours::BoxGeometry;
use crate::Vector;
use rayon::prelude::*;

/// Wraps every particle into the box on periodic axes.
#[derive(Debug, Clone, Copy)]
pub struct PeriodicWrap<const D: usize> {
    /// The box (its periodic flags say which axes wrap).
    pub geometry: BoxGeometry<D>,
}

impl<const D: usize> PeriodicWrap<D> {
    /// Applies the wrap in place.
    pub fn apply(&self, x: &mut [Vector<D>]) {
        x.par_iter_mut().for_each(|p| self.geometry.wrap(p));
    }
}

impl<const D: usize> super::Effect<D> for PeriodicWrap<D> {
    fn name(&self) -> &'static str {
        "periodic_wrap"
    }
    fn moves_particles(&self) -> bool {
        true
    }
    fn move_particles(&mut self, p: &mut crate::particles::Particles<D>, _dt: f64) {
        self.apply(&mut p.x);
    }
}
