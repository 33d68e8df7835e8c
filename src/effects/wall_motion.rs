//! Moving walls (method.md §6): rotation about the wall centre, then translation.
//!
//! Deliberate difference from the reference (method.md §9.2): the rotation angle is `|ω| Δt`
//! about the unit axis `ω/|ω|`, and the rotation is applied to a copy of `r`, not in place.
//! In 2D `ω` is the scalar angular velocity about z. Translation-only walls are unaffected.

use crate::particles::Particles;
use crate::scene::fill::{rotation_velocity, to_vector};
use crate::scene::Scene;
use crate::{Matrix, Vector};

/// Motion of one moving wall group.
#[derive(Debug, Clone)]
pub struct MovingWall<const D: usize> {
    /// Material type id of the group.
    pub type_id: u16,
    /// Current centre of rotation.
    pub center: Vector<D>,
    /// Translation velocity.
    pub velocity: Vector<D>,
    /// Angular velocity (1 component in 2D, 3 in 3D).
    pub omega: Vec<f64>,
    /// Rotation by `|ω| Δt` about `ω/|ω|`.
    pub rotation: Matrix<D>,
}

/// All moving wall groups of a scene.
#[derive(Debug, Clone)]
pub struct WallMotion<const D: usize> {
    /// The groups that move (stationary ones are absent).
    pub walls: Vec<MovingWall<D>>,
}

/// Rotation matrix by angle `|ω| dt` (2D: `ω dt`) about `ω / |ω|`, from the unit quaternion.
pub fn rotation_matrix<const D: usize>(omega: &[f64], dt: f64) -> Matrix<D> {
    let mut m = Matrix::<D>::identity();
    if D == 2 {
        let (s, c) = (omega[0] * dt).sin_cos();
        m[(0, 0)] = c;
        m[(0, 1)] = -s;
        m[(1, 0)] = s;
        m[(1, 1)] = c;
    } else {
        let w = nalgebra::Vector3::new(omega[0], omega[1], omega[2]);
        let theta = w.norm();
        if theta > 0.0 {
            let axis = nalgebra::Unit::new_normalize(w);
            let r =
                nalgebra::UnitQuaternion::from_axis_angle(&axis, theta * dt).to_rotation_matrix();
            for a in 0..3 {
                for b in 0..3 {
                    m[(a, b)] = r[(a, b)];
                }
            }
        }
    }
    m
}

impl<const D: usize> WallMotion<D> {
    /// The moving wall groups of a scene, or `None` if every wall is stationary.
    pub fn from_scene(scene: &Scene) -> Option<Self> {
        let n_phases = scene.phases.len();
        let walls: Vec<MovingWall<D>> = scene
            .walls
            .iter()
            .enumerate()
            .filter_map(|(i, w)| {
                let v = w
                    .velocity
                    .as_deref()
                    .map(to_vector::<D>)
                    .unwrap_or_else(Vector::<D>::zeros);
                let omega = w
                    .angular_velocity
                    .clone()
                    .unwrap_or_else(|| vec![0.0; if D == 2 { 1 } else { 3 }]);
                if v.iter().all(|c| *c == 0.0) && omega.iter().all(|c| *c == 0.0) {
                    return None;
                }
                Some(MovingWall {
                    type_id: (n_phases + i) as u16,
                    center: w
                        .center
                        .as_deref()
                        .map(to_vector::<D>)
                        .unwrap_or_else(Vector::<D>::zeros),
                    velocity: v,
                    rotation: rotation_matrix::<D>(&omega, scene.dt),
                    omega,
                })
            })
            .collect();
        (!walls.is_empty()).then_some(WallMotion { walls })
    }

    /// Moves wall particles `[n_fluid, len)` by one step and sets their velocities
    /// (method.md §6: `r' = R r`, `u = ω × r' + V`, `x = c + r' + V Δt`; then `c += V Δt`).
    /// The wall surface normals turn with their wall.
    pub fn apply(&mut self, p: &mut Particles<D>, dt: f64) {
        let nf = p.n_fluid;
        for w in &mut self.walls {
            let rotates = w.omega.iter().any(|c| *c != 0.0);
            for i in nf..p.x.len() {
                if p.type_id[i] != w.type_id {
                    continue;
                }
                let r = w.rotation * (p.x[i] - w.center);
                p.u[i] = rotation_velocity(&w.omega, &r) + w.velocity;
                p.x[i] = w.center + r + w.velocity * dt;
                if rotates {
                    let n = &mut p.wall_frame[i - nf].normal;
                    *n = w.rotation * *n;
                }
            }
            w.center += w.velocity * dt;
        }
    }

    /// Turns the wall normals of rotating groups by their rotation over `elapsed` seconds (a
    /// restored state's time minus the current one).
    pub fn rotate_normals(&self, p: &mut Particles<D>, elapsed: f64) {
        let nf = p.n_fluid;
        for w in &self.walls {
            if w.omega.iter().all(|c| *c == 0.0) {
                continue;
            }
            let rot = rotation_matrix::<D>(&w.omega, elapsed);
            for i in nf..p.x.len() {
                if p.type_id[i] == w.type_id {
                    let n = &mut p.wall_frame[i - nf].normal;
                    *n = rot * *n;
                }
            }
        }
    }
}

impl<const D: usize> super::Effect<D> for WallMotion<D> {
    fn name(&self) -> &'static str {
        "wall_motion"
    }
    fn moves_particles(&self) -> bool {
        true
    }
    fn move_particles(&mut self, p: &mut Particles<D>, dt: f64) {
        self.apply(p, dt);
    }
    fn save_state(&self, into: &mut Vec<Vector<D>>) {
        into.extend(self.walls.iter().map(|w| w.center));
    }
    fn state_len(&self) -> usize {
        self.walls.len()
    }
    fn restore_state(&mut self, from: &[Vector<D>], p: &mut Particles<D>, elapsed: f64) {
        for (w, c) in self.walls.iter_mut().zip(from) {
            w.center = *c;
        }
        self.rotate_normals(p, elapsed);
    }
}
