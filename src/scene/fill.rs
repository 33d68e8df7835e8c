//! Lattice fill of the scene's primitives: fluid regions in order (a later region overrides an
//! earlier one), then wall groups over them (a wall overrides fluid where they overlap).
//!
//! Every particle sits at `domain.min + (m + 1/2) l` for integer `m`, so regions and walls share
//! one lattice and never overlap.

use super::{Scene, Shape, ViscousBoundary};
use crate::particles::{Particles, WallFrame};
use crate::Vector;
use std::collections::BTreeMap;

/// Parses a face name like `+y` into (axis, upper side).
pub fn parse_face(s: &str, dim: usize) -> Option<(usize, bool)> {
    if s.len() != 2 {
        return None;
    }
    let (sign, axis) = s.split_at(1);
    let upper = match sign {
        "+" => true,
        "-" => false,
        _ => return None,
    };
    let k = match axis {
        "x" => 0,
        "y" => 1,
        "z" => 2,
        _ => return None,
    };
    (k < dim).then_some((k, upper))
}

/// Converts a scene vector (already validated to have `D` components) to a fixed vector.
pub fn to_vector<const D: usize>(v: &[f64]) -> Vector<D> {
    Vector::<D>::from_fn(|k, _| v[k])
}

/// Rigid-body velocity `ω × r` for a 2D scalar or 3D vector `ω`.
pub fn rotation_velocity<const D: usize>(omega: &[f64], r: &Vector<D>) -> Vector<D> {
    let mut v = Vector::<D>::zeros();
    if D == 2 {
        v[0] = -omega[0] * r[1];
        v[1] = omega[0] * r[0];
    } else {
        v[0] = omega[1] * r[2] - omega[2] * r[1];
        v[1] = omega[2] * r[0] - omega[0] * r[2];
        v[2] = omega[0] * r[1] - omega[1] * r[0];
    }
    v
}

#[derive(Clone, Copy)]
struct Slot<const D: usize> {
    type_id: u16,
    velocity: Vector<D>,
    wall: bool,
    frame: WallFrame<D>,
}

/// The nearest surface of a wall `shape` that faces the inside of the domain `[dmin, dmax]`, seen
/// from the wall particle at `p` inside it: `(normal out of the wall, depth)`. Box and cylinder
/// faces on the domain's boundary face nothing and are skipped (a box wall spanning a periodic
/// axis has no surface across it).
fn surface_frame<const D: usize>(
    shape: &Shape,
    p: &Vector<D>,
    dmin: &Vector<D>,
    dmax: &Vector<D>,
    min_gap: f64,
) -> Option<WallFrame<D>> {
    let tol = 1e-9 * (dmax - dmin).amax();
    let unit = |k: usize, sign: f64| Vector::<D>::from_fn(|a, _| if a == k { sign } else { 0.0 });
    let mut best: Option<WallFrame<D>> = None;
    let mut offer = |normal: Vector<D>, depth: f64| {
        if best.is_none_or(|b| depth < b.depth) {
            best = Some(WallFrame {
                normal,
                depth,
                min_gap,
            });
        }
    };
    // axis-aligned faces at `lo` / `hi` on axis k, skipped on the domain boundary
    let faces = |k: usize, lo: f64, hi: f64, offer: &mut dyn FnMut(Vector<D>, f64)| {
        if lo > dmin[k] + tol {
            offer(unit(k, -1.0), p[k] - lo);
        }
        if hi < dmax[k] - tol {
            offer(unit(k, 1.0), hi - p[k]);
        }
    };
    match shape {
        Shape::Box { min, max } => {
            for k in 0..D {
                faces(k, min[k], max[k], &mut offer);
            }
        }
        Shape::Tank { min, max, .. } => {
            // the surface is the inner box: from p to its nearest point
            let q = Vector::<D>::from_fn(|k, _| p[k].clamp(min[k], max[k]));
            let d = q - p;
            let depth = d.norm();
            if depth > 0.0 {
                offer(d / depth, depth);
            }
        }
        Shape::Circle { center, radius } => {
            let r = p - to_vector::<D>(center);
            if r.norm() > 0.0 {
                offer(r.normalize(), radius - r.norm());
            }
        }
        Shape::Cylinder {
            center,
            radius,
            axis,
            start,
            end,
        } => {
            let mut r = p - to_vector::<D>(center);
            if D == 3 {
                r[*axis] = 0.0;
                faces(*axis, start.min(*end), start.max(*end), &mut offer);
            }
            if r.norm() > 0.0 {
                offer(r.normalize(), radius - r.norm());
            }
        }
    }
    best.filter(|b| b.depth > 0.0)
}

fn inside<const D: usize>(shape: &Shape, p: &Vector<D>, layers_thickness: f64) -> bool {
    match shape {
        Shape::Box { min, max } => (0..D).all(|k| p[k] >= min[k] && p[k] <= max[k]),
        Shape::Circle { center, radius } => {
            (0..D).map(|k| (p[k] - center[k]).powi(2)).sum::<f64>() <= radius * radius
        }
        Shape::Cylinder {
            center,
            radius,
            axis,
            start,
            end,
        } => {
            if D == 2 {
                return (0..D).map(|k| (p[k] - center[k]).powi(2)).sum::<f64>() <= radius * radius;
            }
            let along = p[*axis];
            let r2: f64 = (0..D)
                .filter(|k| k != axis)
                .map(|k| (p[k] - center[k]).powi(2))
                .sum();
            r2 <= radius * radius && along >= start.min(*end) && along <= start.max(*end)
        }
        Shape::Tank { min, max, open } => {
            let t = layers_thickness;
            let mut in_outer = true;
            let mut in_inner = true;
            for k in 0..D {
                let lo_open = open.iter().any(|o| parse_face(o, D) == Some((k, false)));
                let hi_open = open.iter().any(|o| parse_face(o, D) == Some((k, true)));
                let lo = if lo_open { min[k] } else { min[k] - t };
                let hi = if hi_open { max[k] } else { max[k] + t };
                in_outer &= p[k] >= lo && p[k] <= hi;
                in_inner &= p[k] >= min[k] && p[k] <= max[k];
            }
            in_outer && !in_inner
        }
    }
}

fn shape_center<const D: usize>(shape: &Shape) -> Vector<D> {
    match shape {
        Shape::Box { min, max } | Shape::Tank { min, max, .. } => {
            Vector::<D>::from_fn(|k, _| 0.5 * (min[k] + max[k]))
        }
        Shape::Circle { center, .. } | Shape::Cylinder { center, .. } => to_vector(center),
    }
}

/// Lattice sites per axis of the scene's domain, `floor(W_k / l)` (saturating).
fn domain_counts<const D: usize>(scene: &Scene) -> [i64; D] {
    let l = scene.spacing;
    std::array::from_fn(|k| ((scene.domain.max[k] - scene.domain.min[k]) / l + 1e-9).floor() as i64)
}

/// Calls `f(m, x)` for every lattice site `m` (position `x`) inside `shape` and the domain,
/// until `f` returns `false`.
fn visit_lattice<const D: usize>(
    scene: &Scene,
    shape: &Shape,
    thickness: f64,
    f: &mut dyn FnMut([i64; D], Vector<D>) -> bool,
) {
    let l = scene.spacing;
    let dmin = to_vector::<D>(&scene.domain.min);
    let counts = domain_counts::<D>(scene);
    let point = |m: &[i64; D]| Vector::<D>::from_fn(|k, _| dmin[k] + (m[k] as f64 + 0.5) * l);
    // Lattice range of the shape's bounding box, clipped to the domain.
    let (lo, hi) = shape.bounds(D, thickness);
    let m_lo: [i64; D] =
        std::array::from_fn(|k| (((lo[k] - dmin[k]) / l - 0.5).floor() as i64).max(0));
    let m_hi: [i64; D] =
        std::array::from_fn(|k| (((hi[k] - dmin[k]) / l - 0.5).ceil() as i64).min(counts[k] - 1));
    if (0..D).any(|k| m_hi[k] < m_lo[k]) {
        return;
    }
    let mut m = m_lo;
    loop {
        let p = point(&m);
        if inside(shape, &p, thickness) && !f(m, p) {
            return;
        }
        let mut k = 0;
        loop {
            if k == D {
                return;
            }
            m[k] += 1;
            if m[k] <= m_hi[k] {
                break;
            }
            m[k] = m_lo[k];
            k += 1;
        }
    }
}

/// Number of lattice sites `shape` selects inside the domain (a wall's `thickness` for tanks),
/// ignoring overlaps with other shapes. The scene needs its shapes' component counts checked.
pub fn lattice_sites<const D: usize>(scene: &Scene, shape: &Shape, thickness: f64) -> usize {
    let mut n = 0;
    visit_lattice::<D>(scene, shape, thickness, &mut |_, _| {
        n += 1;
        true
    });
    n
}

/// Does `shape` select any lattice site inside the domain? Stops at the first (a box or tank at
/// once, a circle within its first rows), so it is cheap where [`lattice_sites`] is not.
pub fn has_lattice_site<const D: usize>(scene: &Scene, shape: &Shape, thickness: f64) -> bool {
    let mut found = false;
    visit_lattice::<D>(scene, shape, thickness, &mut |_, _| {
        found = true;
        false
    });
    found
}

/// Estimated lattice sites of `shape` inside the domain without visiting them: its volume over
/// `l^dim` (box and tank clipped to the domain), at most [`bounding_sites`].
pub fn volume_sites(scene: &Scene, shape: &Shape, thickness: f64) -> f64 {
    let d = scene.dim;
    let (dmin, dmax) = (&scene.domain.min, &scene.domain.max);
    let clipped = |lo: &[f64], hi: &[f64]| -> f64 {
        (0..d)
            .map(|k| (hi[k].min(dmax[k]) - lo[k].max(dmin[k])).max(0.0))
            .product()
    };
    let disc = |r: f64| std::f64::consts::PI * r * r;
    let volume = match shape {
        Shape::Box { min, max } => clipped(min, max),
        Shape::Tank { min, max, open } => {
            let (mut lo, mut hi) = shape.bounds(d, thickness);
            for o in open {
                match parse_face(o, d) {
                    Some((k, false)) => lo[k] = min[k],
                    Some((k, true)) => hi[k] = max[k],
                    None => {}
                }
            }
            clipped(&lo, &hi) - clipped(min, max)
        }
        Shape::Circle { radius, .. } if d == 2 => disc(*radius),
        Shape::Circle { radius, .. } => 4.0 / 3.0 * disc(*radius) * radius,
        Shape::Cylinder { radius, .. } if d == 2 => disc(*radius),
        Shape::Cylinder {
            radius, start, end, ..
        } => disc(*radius) * (end - start).abs(),
    };
    (volume / scene.spacing.powi(d as i32)).min(bounding_sites(scene, shape, thickness))
}

/// Upper bound on the lattice sites `shape` can select: the sites of its bounding box clipped
/// to the domain, as a float (no overflow for absurd sizes). Needs finite component checks.
pub fn bounding_sites(scene: &Scene, shape: &Shape, thickness: f64) -> f64 {
    let d = scene.dim;
    let l = scene.spacing;
    let (lo, hi) = shape.bounds(d, thickness);
    (0..d)
        .map(|k| {
            let domain = ((scene.domain.max[k] - scene.domain.min[k]) / l)
                .floor()
                .max(0.0);
            let lo = lo[k].max(scene.domain.min[k]);
            let hi = hi[k].min(scene.domain.max[k]);
            if hi < lo {
                0.0
            } else {
                ((hi - lo) / l + 2.0).min(domain)
            }
        })
        .product()
}

/// Builds the initial particles of a validated scene; wall velocities follow their motion.
pub fn fill<const D: usize>(scene: &Scene) -> Particles<D> {
    assert_eq!(scene.dim, D, "fill called with the wrong dimension");
    let l = scene.spacing;
    let dmin = to_vector::<D>(&scene.domain.min);
    let point = |m: &[i64; D]| Vector::<D>::from_fn(|k, _| dmin[k] + (m[k] as f64 + 0.5) * l);
    let mut slots: BTreeMap<[i64; D], Slot<D>> = BTreeMap::new();
    let n_phases = scene.phases.len();

    let visit = |shape: &Shape, thickness: f64, f: &mut dyn FnMut([i64; D], Vector<D>) -> bool| {
        visit_lattice::<D>(scene, shape, thickness, f)
    };

    for region in &scene.regions {
        let type_id = scene
            .phases
            .iter()
            .position(|p| p.name == region.phase)
            .expect("validated phase name") as u16;
        let v0 = region
            .velocity
            .as_deref()
            .map(to_vector::<D>)
            .unwrap_or_else(Vector::<D>::zeros);
        let c = shape_center::<D>(&region.geometry);
        let omega = region.angular_velocity.clone();
        let gradient = region.velocity_gradient.clone();
        visit(&region.geometry, 0.0, &mut |m, p| {
            let mut v = v0;
            if let Some(w) = &omega {
                v += rotation_velocity(w, &(p - c));
            }
            if let Some(g) = &gradient {
                let r = p - c;
                v += Vector::<D>::from_fn(|a, _| (0..D).map(|b| g[a][b] * r[b]).sum());
            }
            slots.insert(
                m,
                Slot {
                    type_id,
                    velocity: v,
                    wall: false,
                    frame: WallFrame::none(),
                },
            );
            true
        });
    }
    for (w_idx, wall) in scene.walls.iter().enumerate() {
        let type_id = (n_phases + w_idx) as u16;
        let v0 = wall
            .velocity
            .as_deref()
            .map(to_vector::<D>)
            .unwrap_or_else(Vector::<D>::zeros);
        let c = wall
            .center
            .as_deref()
            .map(to_vector::<D>)
            .unwrap_or_else(Vector::<D>::zeros);
        let omega = wall.angular_velocity.clone();
        let thickness = wall.layers as f64 * l;
        let dmax = to_vector::<D>(&scene.domain.max);
        visit(&wall.geometry, thickness, &mut |m, p| {
            let mut v = v0;
            if let Some(w) = &omega {
                v += rotation_velocity(w, &(p - c));
            }
            let frame = match wall.viscous_boundary() {
                ViscousBoundary::Mirror => surface_frame(&wall.geometry, &p, &dmin, &dmax, 0.5 * l),
                ViscousBoundary::Plain => None,
            };
            slots.insert(
                m,
                Slot {
                    type_id,
                    velocity: v,
                    wall: true,
                    frame: frame.unwrap_or_else(WallFrame::none),
                },
            );
            true
        });
    }
    let mut x = Vec::with_capacity(slots.len());
    let mut u = Vec::with_capacity(slots.len());
    let mut type_id = Vec::with_capacity(slots.len());
    let mut wall_frame = Vec::new();
    for pass_wall in [false, true] {
        for (m, s) in &slots {
            if s.wall == pass_wall {
                x.push(point(m));
                u.push(s.velocity);
                type_id.push(s.type_id);
                if s.wall {
                    wall_frame.push(s.frame);
                }
            }
        }
    }
    let n_fluid = slots.values().filter(|s| !s.wall).count();
    let x_unwrapped = x[..n_fluid].to_vec();
    Particles {
        x,
        u,
        type_id,
        n_fluid,
        x_unwrapped,
        wall_frame,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tank's wall particles face its inside at depths l/2, 3l/2, ...; the corners face the
    /// corner point; a box wall on the domain's edge faces only its inner side; `plain` walls and
    /// the mirror's factor 1 + d_j/d_i.
    #[test]
    fn wall_frames_face_the_fluid() {
        let text = r#"
dim = 2
spacing = 0.1
dt = 1e-3
end_time = 0.1
[domain]
min = [-0.4, -0.4]
max = [1.4, 1.4]
[[phase]]
name = "water"
density = 1000.0
[[wall]]
name = "tank"
density = 1000.0
shear_viscosity = 1.0
layers = 4
geometry = { shape = "tank", min = [0.0, 0.0], max = [1.0, 1.0] }
[[region]]
phase = "water"
geometry = { shape = "box", min = [0.0, 0.0], max = [1.0, 1.0] }
"#;
        let scene = Scene::from_toml_str(text, "t.toml", &[]).unwrap();
        let p = fill::<2>(&scene);
        assert_eq!(p.wall_frame.len(), p.n_wall());
        let l = 0.1;
        for (k, f) in p.wall_frame.iter().enumerate() {
            let x = p.x[p.n_fluid + k];
            let q = Vector::<2>::new(x[0].clamp(0.0, 1.0), x[1].clamp(0.0, 1.0));
            assert!(((q - x).norm() - f.depth).abs() < 1e-12, "{x:?} {f:?}");
            assert!((f.normal - (q - x) / f.depth).norm() < 1e-12);
            assert_eq!(f.min_gap, 0.5 * l);
        }
        // a particle under the floor at depth 3l/2, and the first fluid row above it
        let k = (0..p.n_wall())
            .find(|&k| {
                let x = p.x[p.n_fluid + k];
                (x[0] - 0.45).abs() < 1e-9 && (x[1] + 0.15).abs() < 1e-9
            })
            .unwrap();
        let f = p.wall_frame[k];
        assert!(
            (f.depth - 1.5 * l).abs() < 1e-12
                && (f.normal - Vector::<2>::new(0.0, 1.0)).norm() < 1e-12
        );
        let j = p.n_fluid + k;
        // fluid at (0.45, 0.05): d_i = l/2, factor 1 + 3 = 4; at (0.45, 0.25): 1 + 1.5/2.5
        let factor = |y: f64| p.no_slip_factor(j, &(p.x[j] - Vector::<2>::new(0.45, y)));
        assert!((factor(0.05) - 4.0).abs() < 1e-12);
        assert!((factor(0.25) - 1.6).abs() < 1e-12);
        // closer than l/2 (or behind the surface) counts as l/2
        assert!((factor(-0.01) - 4.0).abs() < 1e-12);

        // a floor box on the domain's lower edge: every particle faces up, never down
        let text_box = text
            .replace(
                r#"geometry = { shape = "tank", min = [0.0, 0.0], max = [1.0, 1.0] }"#,
                r#"geometry = { shape = "box", min = [-0.4, -0.4], max = [1.4, 0.0] }"#,
            )
            .replace("layers = 4\n", "");
        let scene = Scene::from_toml_str(&text_box, "t.toml", &[]).unwrap();
        let p = fill::<2>(&scene);
        for (k, f) in p.wall_frame.iter().enumerate() {
            let x = p.x[p.n_fluid + k];
            assert!(
                (f.normal - Vector::<2>::new(0.0, 1.0)).norm() < 1e-12,
                "{x:?} {f:?}"
            );
            assert!((f.depth + x[1]).abs() < 1e-12);
        }
        // `plain` leaves the coefficient alone
        let plain = text_box.replace(
            "shear_viscosity = 1.0\n",
            "shear_viscosity = 1.0\nviscous_boundary = \"plain\"\n",
        );
        let scene = Scene::from_toml_str(&plain, "t.toml", &[]).unwrap();
        let p = fill::<2>(&scene);
        let j = p.n_fluid;
        assert!(p.wall_frame.iter().all(|f| f.depth.is_nan()));
        assert_eq!(p.no_slip_factor(j, &Vector::<2>::new(0.0, -0.1)), 1.0);
    }

    /// The volume estimate is within 3 % of the counted sites for each shape, the first-site
    /// test agrees with the count, and a shape between lattice rows has none.
    #[test]
    fn volume_estimate_matches_the_lattice_count() {
        // `shape` as the region, and as a 4-layer wall when it is a tank
        let scene = |dim: usize, spacing: f64, shape: &str| {
            let (min, max) = if dim == 2 {
                ("[0.0, 0.0]", "[1.0, 1.0]")
            } else {
                ("[0.0, 0.0, 0.0]", "[1.0, 1.0, 1.0]")
            };
            let region = if shape.contains("tank") {
                format!(r#"{{ shape = "box", min = {min}, max = {max} }}"#)
            } else {
                shape.to_string()
            };
            let mut text = format!(
                "dim = {dim}\nspacing = {spacing}\ndt = 1e-3\nend_time = 0.1\n[domain]\nmin = {min}\nmax = {max}\n[[phase]]\nname = \"a\"\ndensity = 1.0\n[[region]]\nphase = \"a\"\ngeometry = {region}\n"
            );
            if shape.contains("tank") {
                text += &format!(
                    "[[wall]]\nname = \"w\"\ndensity = 1.0\nlayers = 4\ngeometry = {shape}\n"
                );
            }
            Scene::from_toml_str(&text, "t.toml", &[])
        };
        let count = |s: &Scene, g: &Shape, t: f64| match s.dim {
            2 => (lattice_sites::<2>(s, g, t), has_lattice_site::<2>(s, g, t)),
            _ => (lattice_sites::<3>(s, g, t), has_lattice_site::<3>(s, g, t)),
        };
        for (dim, shape) in [
            (
                2,
                r#"{ shape = "box", min = [0.1, 0.2], max = [0.7, 0.9] }"#,
            ),
            (
                2,
                r#"{ shape = "circle", center = [0.5, 0.5], radius = 0.3 }"#,
            ),
            (
                3,
                r#"{ shape = "circle", center = [0.5, 0.5, 0.5], radius = 0.3 }"#,
            ),
            (
                3,
                r#"{ shape = "cylinder", center = [0.5, 0.0, 0.5], radius = 0.3, axis = 1, start = 0.1, end = 0.8 }"#,
            ),
        ] {
            let s = scene(dim, 0.01, shape).unwrap();
            let g = &s.regions[0].geometry;
            let (n, any) = count(&s, g, 0.0);
            let est = volume_sites(&s, g, 0.0);
            assert!(
                any && (est / n as f64 - 1.0).abs() < 0.03,
                "{shape}: {est} vs {n}"
            );
        }
        // a tank's shell with an open top: 4 layers around the 0.2..0.8 box
        let s = scene(
            2,
            0.01,
            r#"{ shape = "tank", min = [0.2, 0.2], max = [0.8, 0.8], open = ["+y"] }"#,
        )
        .unwrap();
        let g = &s.walls[0].geometry;
        let (n, any) = count(&s, g, 0.04);
        assert_eq!(n, 60 * 4 + 2 * 64 * 4);
        let est = volume_sites(&s, g, 0.04);
        assert!(any && (est / n as f64 - 1.0).abs() < 0.03, "{est} vs {n}");
        // a thin box between two lattice rows (y = 0.45, 0.55) holds no site: validation
        // finds that with the first-site test
        let e = scene(
            2,
            0.1,
            r#"{ shape = "box", min = [0.1, 0.46], max = [0.9, 0.54] }"#,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("`region[0].geometry`: holds no particle"), "{e}");
    }
}
