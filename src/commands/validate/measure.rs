//! What the validation cases measure on particles (2D), and the analytical references.
//!
//! * Phase area: particle count × l² (every particle stands for the volume V = l², method.md §0).
//! * Centre of mass and mean velocity of a phase: plain means over its particles (all particles
//!   have the same volume, so this is the volume-weighted mean of validation.md §1.3).
//! * The interface of a phase ([`interface`]): the 0.5 contour of a colour field
//!   c(x) = Σ_phase w(|x − x_j|) / Σ_all w(|x − x_j|), w(r) = (1 − r/h)², h = 2 l, sampled on a
//!   grid of spacing `grid` and traced with marching squares into closed polygons. Its area A
//!   (shoelace formula over the oriented segments) and its perimeter P_b come from the same
//!   polygons.
//! * Circularity (validation.md §1.3): c = π d_a / P_b with d_a = 2√(A/π), the diameter of the
//!   circle of the contour's own area. By the isoperimetric inequality c ≤ 1 for any closed
//!   curve. (Issue 14: d_a from the particle count, as before, paired a count area with a
//!   contour perimeter and gave c up to 1.007.)
//! * Pressure error (E3): the per-particle error is averaged over each particle's fluid
//!   neighbourhood with the weight `(1 − r/R_V)²` ([`neighbourhood_mean`]). The pairwise force
//!   `Σ_k g_ik (Ψ_i + Ψ_k) e_ik` (method.md §3.1) reaches only the adjacent particle rows at
//!   `R_P = 1.75 l`, so a pressure that alternates row by row exerts no force: it is a null mode
//!   of the discrete gradient, never damped, and it shows up at single particles (±3 % of ρgH at
//!   the bottom of a 1 m tank). The average shrinks that mode to 6 % of its amplitude and leaves a
//!   smooth error unchanged. The raw per-particle figures are reported next to it.

use crate::Vector;

/// Indices of the fluid particles of type `t`.
pub fn of_type(types: &[u16], n_fluid: usize, t: u16) -> Vec<usize> {
    (0..n_fluid).filter(|&i| types[i] == t).collect()
}

/// Mean of `f` over `idx` (NaN for no index).
pub fn mean_of<const D: usize>(idx: &[usize], f: impl Fn(usize) -> Vector<D>) -> Vector<D> {
    if idx.is_empty() {
        return Vector::<D>::repeat(f64::NAN);
    }
    idx.iter().map(|&i| f(i)).sum::<Vector<D>>() / idx.len() as f64
}

/// Area and perimeter of the reconstructed interface of a phase (see module doc).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Interface {
    /// Area enclosed by the 0.5 contour.
    pub area: f64,
    /// Length of the 0.5 contour.
    pub perimeter: f64,
}

impl Interface {
    /// `c = π d_a / P_b = 2 √(π A) / P_b` (NaN without a contour).
    pub fn circularity(&self) -> f64 {
        if self.perimeter <= 0.0 {
            return f64::NAN;
        }
        2.0 * (std::f64::consts::PI * self.area).sqrt() / self.perimeter
    }
}

/// The 0.5 contour of the colour field of the particles `inside` among all `points`, on a grid
/// of spacing `grid` (`l` is the particle spacing).
pub fn interface(points: &[Vector<2>], inside: &[bool], l: f64, grid: f64) -> Interface {
    let h = 2.0 * l;
    let (mut lo, mut hi) = (
        Vector::<2>::repeat(f64::INFINITY),
        Vector::<2>::repeat(f64::NEG_INFINITY),
    );
    for (p, _) in points.iter().zip(inside).filter(|(_, &a)| a) {
        lo = lo.inf(p);
        hi = hi.sup(p);
    }
    if !lo[0].is_finite() {
        return Interface {
            area: 0.0,
            perimeter: 0.0,
        };
    }
    lo -= Vector::<2>::repeat(2.0 * h);
    hi += Vector::<2>::repeat(2.0 * h);
    // Bucket the particles near the box into cells of size h.
    let nx = ((hi[0] - lo[0]) / h).ceil() as usize + 1;
    let ny = ((hi[1] - lo[1]) / h).ceil() as usize + 1;
    let mut buckets: Vec<Vec<usize>> = vec![Vec::new(); nx * ny];
    for (j, p) in points.iter().enumerate() {
        if p[0] >= lo[0] - h && p[0] <= hi[0] + h && p[1] >= lo[1] - h && p[1] <= hi[1] + h {
            let cx = (((p[0] - lo[0]) / h).floor().max(0.0) as usize).min(nx - 1);
            let cy = (((p[1] - lo[1]) / h).floor().max(0.0) as usize).min(ny - 1);
            buckets[cy * nx + cx].push(j);
        }
    }
    let gx = ((hi[0] - lo[0]) / grid).ceil() as usize + 1;
    let gy = ((hi[1] - lo[1]) / grid).ceil() as usize + 1;
    let colour = |x: Vector<2>| {
        let cx = ((x[0] - lo[0]) / h).floor() as isize;
        let cy = ((x[1] - lo[1]) / h).floor() as isize;
        let (mut num, mut den) = (0.0, 0.0);
        for by in (cy - 1).max(0)..=(cy + 1).min(ny as isize - 1) {
            for bx in (cx - 1).max(0)..=(cx + 1).min(nx as isize - 1) {
                for &j in &buckets[by as usize * nx + bx as usize] {
                    let r = (points[j] - x).norm();
                    if r < h {
                        let w = (1.0 - r / h).powi(2);
                        den += w;
                        if inside[j] {
                            num += w;
                        }
                    }
                }
            }
        }
        if den > 0.0 {
            num / den
        } else {
            0.0
        }
    };
    let field: Vec<f64> = (0..gy)
        .flat_map(|j| (0..gx).map(move |i| (i, j)))
        .map(|(i, j)| colour(lo + Vector::<2>::new(i as f64 * grid, j as f64 * grid)))
        .collect();
    // the same smoothing length on any grid: a pass diffuses by about one vertex spacing
    let passes = (SMOOTHING_PASSES as f64 * (l / grid).powi(2)).round() as usize;
    marching_squares_smoothed(&field, gx, gy, grid, 0.5, passes)
}

/// Area of `{field ≥ level}` and length of its boundary on a regular `gx × gy` grid of spacing
/// `grid` (origin at the first sample), by marching squares: the 0.5-contour's segments, each
/// oriented with the inside on its left, are joined into closed polygons, and each polygon is
/// smoothed with [`SMOOTHING_PASSES`] Taubin passes before its length and its shoelace area
/// are taken. The smoothing removes the ripple a particle lattice leaves on the contour, a
/// wave of about one spacing that adds 1–2.5 % to the length at every resolution (the
/// staircase of a pixelated curve), and keeps the enclosed area.
pub fn marching_squares(field: &[f64], gx: usize, gy: usize, grid: f64, level: f64) -> Interface {
    marching_squares_smoothed(field, gx, gy, grid, level, SMOOTHING_PASSES)
}

fn marching_squares_smoothed(
    field: &[f64],
    gx: usize,
    gy: usize,
    grid: f64,
    level: f64,
    passes: usize,
) -> Interface {
    let at = |i: usize, j: usize| field[j * gx + i] - level;
    // A crossing is named by its grid edge: (i, j, 0) from node (i, j) to (i+1, j),
    // (i, j, 1) from (i, j) to (i, j+1); its point lies where the field crosses the level.
    let point = |(i, j, dir): (usize, usize, usize)| {
        let (a, b) = if dir == 0 {
            (at(i, j), at(i + 1, j))
        } else {
            (at(i, j), at(i, j + 1))
        };
        let t = a / (a - b);
        if dir == 0 {
            [(i as f64 + t) * grid, j as f64 * grid]
        } else {
            [i as f64 * grid, (j as f64 + t) * grid]
        }
    };
    let mut next = std::collections::BTreeMap::new();
    for j in 0..gy.saturating_sub(1) {
        for i in 0..gx.saturating_sub(1) {
            // Corners counter-clockwise: (0,0), (1,0), (1,1), (0,1); edge e joins corner e to e+1.
            let c = [at(i, j), at(i + 1, j), at(i + 1, j + 1), at(i, j + 1)];
            let edges = [(i, j, 0), (i + 1, j, 1), (i, j + 1, 0), (i, j, 1)];
            // Crossings in counter-clockwise order, each with whether the walk leaves the
            // inside (≥ level) there.
            let crossings: Vec<_> = (0..4)
                .filter(|&e| (c[e] < 0.0) != (c[(e + 1) % 4] < 0.0))
                .map(|e| (edges[e], c[e] >= 0.0))
                .collect();
            // Two crossings: one segment; four (saddle): two, paired along the edges. Where the
            // walk leaves the inside at the first crossing, the inside lies on the left of the
            // segment from the first crossing to the second.
            for pair in crossings.chunks(2) {
                if let [(p, leaves), (q, _)] = pair {
                    let (from, to) = if *leaves { (*p, *q) } else { (*q, *p) };
                    next.insert(from, to);
                }
            }
        }
    }
    let (mut perimeter, mut area) = (0.0, 0.0);
    while let Some(&start) = next.keys().next() {
        let mut ring = vec![];
        let mut at_key = start;
        while let Some(to) = next.remove(&at_key) {
            ring.push(point(at_key));
            at_key = to;
        }
        taubin_smooth(&mut ring, passes);
        let (p, a) = polygon_length_and_area(&ring);
        perimeter += p;
        area += a;
    }
    Interface { area, perimeter }
}

/// Taubin λ|μ passes applied to the contour polygons of [`marching_squares`] on a grid of one
/// particle spacing ([`interface`] scales them with `(l / grid)²`). Chosen on particle sets
/// sampled from circles and ellipses (aspect ratios 1.5 and 3) at 12–40 particles per
/// diameter, on the lattice and jittered by 0.1 l: 40 passes keep every circularity within
/// 0.5 % below 1 for circles and within 0.9 % of the exact value for ellipses; 10 or 20 passes
/// leave the ellipses up to 1.3 % off, 80 passes do not do better.
pub const SMOOTHING_PASSES: usize = 40;

/// `passes` Taubin passes (λ = 0.5, μ = −0.53) on a closed polygon: a low-pass filter that
/// damps waves of a few vertices and, unlike plain Laplacian smoothing, does not shrink it.
fn taubin_smooth(ring: &mut [[f64; 2]], passes: usize) {
    let n = ring.len();
    if n < 3 {
        return;
    }
    let mut tmp = ring.to_vec();
    for _ in 0..passes {
        for factor in [0.5, -0.53] {
            for k in 0..n {
                let (a, b, c) = (ring[(k + n - 1) % n], ring[k], ring[(k + 1) % n]);
                for d in 0..2 {
                    tmp[k][d] = b[d] + factor * (0.5 * (a[d] + c[d]) - b[d]);
                }
            }
            ring.copy_from_slice(&tmp);
        }
    }
}

/// Length and signed (counter-clockwise positive) area of a closed polygon.
fn polygon_length_and_area(ring: &[[f64; 2]]) -> (f64, f64) {
    let n = ring.len();
    let (mut len, mut twice) = (0.0, 0.0);
    for k in 0..n {
        let (a, b) = (ring[k], ring[(k + 1) % n]);
        len += ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
        twice += a[0] * b[1] - b[0] * a[1];
    }
    (len, 0.5 * twice)
}

/// For each of the first `n` particles, the mean of `value` over itself and its neighbours
/// `j < n` within `radius`, weighted by `(1 − r/radius)²` (the shape of `w_v`, method.md §1.1).
pub fn neighbourhood_mean<const D: usize>(
    nl: &crate::particles::neighbours::NeighborLists<D>,
    n: usize,
    radius: f64,
    value: &[f64],
) -> Vec<f64> {
    (0..n)
        .map(|i| {
            let (mut sum, mut weight) = (value[i], 1.0);
            for e in nl.within(i, radius) {
                let j = e.j as usize;
                if j < n && j != i {
                    let w = (1.0 - e.r / radius).powi(2);
                    sum += w * value[j];
                    weight += w;
                }
            }
            sum / weight
        })
        .collect()
}

/// Averages of `value` over horizontal layers of width `l` centred at `y0 + (k + ½) l`,
/// k = 0..layers. Returns (layer centre, mean) for the non-empty layers.
pub fn layer_means(
    ys: impl Iterator<Item = (f64, f64)>,
    y0: f64,
    l: f64,
    layers: usize,
) -> Vec<(f64, f64)> {
    let mut sum = vec![(0.0, 0usize); layers];
    for (y, v) in ys {
        let k = ((y - y0) / l).floor();
        if k >= 0.0 && (k as usize) < layers {
            sum[k as usize].0 += v;
            sum[k as usize].1 += 1;
        }
    }
    sum.iter()
        .enumerate()
        .filter(|(_, s)| s.1 > 0)
        .map(|(k, s)| (y0 + (k as f64 + 0.5) * l, s.0 / s.1 as f64))
        .collect()
}

/// Couette start-up (validation.md §5.2): u(y, t)/U for a plate at y = L moving at U from
/// t = 0 over one at rest, ν the kinematic viscosity.
pub fn couette(y: f64, t: f64, length: f64, nu: f64) -> f64 {
    let mut u = y / length;
    for n in 1..2000 {
        let nf = n as f64;
        let decay = (-(nf * std::f64::consts::PI).powi(2) * nu * t / length.powi(2)).exp();
        if decay < 1e-17 && n > 5 {
            break;
        }
        let sign = if n % 2 == 0 { 1.0 } else { -1.0 };
        u += 2.0 / (nf * std::f64::consts::PI)
            * sign
            * (nf * std::f64::consts::PI * y / length).sin()
            * decay;
    }
    u
}

/// Body-force Poiseuille start-up (validation.md §5.1, Morris et al. 1997): u(y, t) between
/// plates at 0 and L, force per mass `f`, kinematic viscosity ν.
pub fn poiseuille(y: f64, t: f64, length: f64, nu: f64, f: f64) -> f64 {
    let pi = std::f64::consts::PI;
    let mut u = f / (2.0 * nu) * y * (length - y);
    for n in 0..2000 {
        let m = (2 * n + 1) as f64;
        let decay = (-(m * pi).powi(2) * nu * t / length.powi(2)).exp();
        if decay < 1e-17 && n > 5 {
            break;
        }
        u -= 4.0 * f * length.powi(2) / (nu * pi.powi(3) * m.powi(3))
            * (m * pi * y / length).sin()
            * decay;
    }
    u
}

/// 2D inviscid mode-n period of a drop (validation.md §4.2): ω² = (n³ − n) σ / ((ρ_in + ρ_out) R³).
pub fn drop_period_2d(n: u32, sigma: f64, rho_in: f64, rho_out: f64, radius: f64) -> f64 {
    let n = n as f64;
    let omega = ((n.powi(3) - n) * sigma / ((rho_in + rho_out) * radius.powi(3))).sqrt();
    2.0 * std::f64::consts::PI / omega
}

/// Linear interpolation of `(t, v)` samples at `t` (NaN outside their range).
pub fn interpolate(samples: &[(f64, f64)], t: f64) -> f64 {
    for w in samples.windows(2) {
        let ((t0, v0), (t1, v1)) = (w[0], w[1]);
        if t >= t0 && t <= t1 {
            return if t1 > t0 {
                v0 + (v1 - v0) * (t - t0) / (t1 - t0)
            } else {
                v0
            };
        }
    }
    f64::NAN
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    /// On a periodic lattice a row-alternating field keeps 5.9 % of its amplitude and a field
    /// that is linear in y is returned unchanged (the neighbourhood is symmetric).
    #[test]
    fn neighbourhood_mean_removes_the_row_alternating_mode() {
        use crate::particles::neighbours::{BoxGeometry, NeighborLists};
        let (l, n_side) = (0.1, 16);
        let geom = BoxGeometry::<2> {
            min: Vector::<2>::zeros(),
            max: Vector::<2>::new(l * n_side as f64, l * n_side as f64),
            periodic: [true, true],
        };
        let x: Vec<Vector<2>> = (0..n_side * n_side)
            .map(|k| {
                Vector::<2>::new(
                    ((k % n_side) as f64 + 0.5) * l,
                    ((k / n_side) as f64 + 0.5) * l,
                )
            })
            .collect();
        let mut nl = NeighborLists::<2>::default();
        nl.build(&geom, &x, 3.5 * l);
        let row = |i: usize| i / n_side;
        let alternating: Vec<f64> = (0..x.len())
            .map(|i| if row(i) % 2 == 0 { 1.0 } else { -1.0 })
            .collect();
        for (i, m) in neighbourhood_mean(&nl, x.len(), 3.5 * l, &alternating)
            .iter()
            .enumerate()
        {
            assert!((m.abs() - 0.0591).abs() < 1e-3, "particle {i}: {m}");
        }
        let mid: Vec<usize> = (0..x.len())
            .filter(|&i| (4..12).contains(&row(i)))
            .collect();
        let linear: Vec<f64> = x.iter().map(|p| p[1]).collect();
        let mean = neighbourhood_mean(&nl, x.len(), 3.5 * l, &linear);
        for i in mid {
            assert!((mean[i] - linear[i]).abs() < 1e-12, "particle {i}");
        }
    }

    /// The series reproduce validation.md's tabulated values (§5.1, §5.2, §4.2).
    #[test]
    fn analytical_references_match_validation_md() {
        let (l, nu) = (1e-3, 1e-6);
        let tau = |t: f64| t * l * l / nu;
        for (t, v) in [(0.05, 0.1138), (0.1, 0.2628), (0.2, 0.4116), (0.5, 0.4954)] {
            assert!((couette(l / 2.0, tau(t), l, nu) - v).abs() < 6e-4, "τ {t}");
        }
        for (t, v) in [(0.1, 0.0883), (0.2, 0.1876), (0.5, 0.2468)] {
            assert!((couette(l / 4.0, tau(t), l, nu) - v).abs() < 6e-4, "τ {t}");
        }
        let f = 2e-4;
        let umax = f * l * l / (8.0 * nu);
        for (t, v) in [
            (0.01, 0.0800),
            (0.02, 0.1592),
            (0.05, 0.3704),
            (0.1, 0.6154),
            (0.2, 0.8566),
            (0.5, 0.9926),
        ] {
            assert!(
                (poiseuille(l / 2.0, tau(t), l, nu, f) / umax - v).abs() < 6e-4,
                "τ {t}"
            );
        }
        assert!(couette(0.3 * l, 0.0, l, nu).abs() < 1e-3);
        assert!((drop_period_2d(2, 1.0, 1.0, 1e-3, 0.1) - 0.08116).abs() < 1e-4);
        assert!((drop_period_2d(2, 1.0, 1.0, 1.0, 0.2) - 0.3245).abs() < 1e-4);
    }

    #[test]
    fn marching_squares_measures_a_circle() {
        // Signed-distance-like field of a circle of radius 1 on a fine grid.
        let (gx, grid) = (201, 0.015);
        let field: Vec<f64> = (0..gx * gx)
            .map(|k| {
                let (i, j) = (k % gx, k / gx);
                let (x, y) = (i as f64 * grid - 1.5, j as f64 * grid - 1.5);
                1.0 - (x * x + y * y).sqrt()
            })
            .collect();
        let c = marching_squares(&field, gx, gx, grid, 0.0);
        assert!((c.perimeter - 2.0 * PI).abs() < 1e-3, "{c:?}");
        assert!((c.area - PI).abs() < 1e-3, "{c:?}");
        // an annulus: its inner boundary runs clockwise and takes the hole's area off
        let ring: Vec<f64> = field.iter().map(|f| f.min(0.5 - f)).collect();
        let r = marching_squares(&ring, gx, gx, grid, 0.0);
        assert!((r.area - 0.75 * PI).abs() < 2e-3, "{r:?}");
        assert!((r.perimeter - 3.0 * PI).abs() < 2e-3, "{r:?}");
    }

    /// Perimeter of the ellipse with semi-axes `a`, `b` (Ramanujan's second formula; its
    /// error is below 1e-9 relative at aspect ratio 3).
    fn ellipse_perimeter(a: f64, b: f64) -> f64 {
        let h = ((a - b) / (a + b)).powi(2);
        PI * (a + b) * (1.0 + 3.0 * h / (10.0 + (4.0 - 3.0 * h).sqrt()))
    }

    /// Lattice points of a box around an ellipse of area-equivalent diameter `n · l` and
    /// aspect ratio `aspect`, each moved by up to `jitter · l` per axis (a fixed xorshift
    /// sequence); returns `(points, inside, exact circularity)`.
    fn ellipse_particles(
        n: f64,
        aspect: f64,
        jitter: f64,
        seed: u64,
    ) -> (Vec<Vector<2>>, Vec<bool>, f64) {
        let l = 0.02;
        let r_eq = 0.5 * n * l;
        let (a, b) = (r_eq * aspect.sqrt(), r_eq / aspect.sqrt());
        let mut state = seed | 1;
        let mut uniform = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        };
        let m = ((a + 6.0 * l) / l).ceil() as i64;
        let (mut pts, mut inside) = (vec![], vec![]);
        for i in -m..=m {
            for j in -m..=m {
                let p = Vector::<2>::new(
                    (i as f64 + 0.5 + jitter * uniform()) * l,
                    (j as f64 + 0.5 + jitter * uniform()) * l,
                );
                inside.push((p[0] / a).powi(2) + (p[1] / b).powi(2) < 1.0);
                pts.push(p);
            }
        }
        let exact = 2.0 * (PI * PI * a * b).sqrt() / ellipse_perimeter(a, b);
        (pts, inside, exact)
    }

    #[test]
    fn circularity_of_sampled_circles_lies_in_0_995_to_1() {
        for n in [12.0, 16.0, 20.0, 25.0, 32.0, 40.0] {
            for (jitter, seed) in [(0.0, 1), (0.1, 7), (0.1, 99)] {
                let (pts, inside, _) = ellipse_particles(n, 1.0, jitter, seed);
                let c = interface(&pts, &inside, 0.02, 0.02).circularity();
                assert!(
                    (0.995..=1.0).contains(&c),
                    "{n} per diameter, jitter {jitter}: c = {c}"
                );
            }
        }
    }

    #[test]
    fn circularity_of_sampled_ellipses_is_exact_to_1_percent() {
        for aspect in [1.5, 3.0] {
            for n in [12.0, 16.0, 20.0, 25.0, 32.0, 40.0] {
                for (jitter, seed) in [(0.0, 3), (0.1, 11)] {
                    let (pts, inside, exact) = ellipse_particles(n, aspect, jitter, seed);
                    let c = interface(&pts, &inside, 0.02, 0.02).circularity();
                    assert!(
                        (c - exact).abs() <= 0.01 * exact,
                        "aspect {aspect}, {n} per diameter, jitter {jitter}: c = {c}, exact {exact}"
                    );
                }
            }
        }
    }

    #[test]
    fn interface_area_matches_the_particle_sets_own_area() {
        // a sampled shape's area is its particle count × l² (the sampling itself is up to 5 %
        // off the exact ellipse at 12 per diameter); the contour must reproduce that area
        for n in [12.0, 16.0, 25.0, 40.0] {
            for aspect in [1.0, 3.0] {
                let (pts, inside, _) = ellipse_particles(n, aspect, 0.1, 5);
                let area = interface(&pts, &inside, 0.02, 0.02).area;
                let count = inside.iter().filter(|&&a| a).count() as f64 * 0.02 * 0.02;
                assert!(
                    (area - count).abs() <= 0.006 * count,
                    "{n} per diameter, aspect {aspect}: {area} against {count}"
                );
            }
        }
    }

    #[test]
    fn layers_and_interpolation() {
        let m = layer_means(
            [(0.05, 1.0), (0.07, 3.0), (0.25, 5.0)].into_iter(),
            0.0,
            0.1,
            3,
        );
        assert_eq!(m, vec![(0.05, 2.0), (0.25, 5.0)]);
        let s = [(0.0, 0.0), (1.0, 2.0)];
        assert_eq!(interpolate(&s, 0.5), 1.0);
        assert!(interpolate(&s, 2.0).is_nan());
    }
}
