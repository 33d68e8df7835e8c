//! Effects, one module each. The step pipeline (see [`crate::simulation`]) holds only the
//! effects a scene calls for: surface tension only if some σ > 0, gravity only if g ≠ 0, a
//! body force only on a phase that sets one, wall motion only for moving walls, periodic wrap
//! only on periodic axes, the repulsive core only where `kernel.core` sets it.

pub mod body_force;
pub mod elastic;
pub mod gravity;
pub mod periodic;
pub mod repulsive_core;
pub mod surface_tension;
pub mod wall_motion;

pub use body_force::BodyForce;
pub use gravity::Gravity;
pub use periodic::PeriodicWrap;
pub use repulsive_core::RepulsiveCore;
pub use surface_tension::SurfaceTension;
pub use wall_motion::WallMotion;
