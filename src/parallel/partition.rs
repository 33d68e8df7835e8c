//! Spatial decomposition of the particles over ranks: each rank owns one axis-aligned region of
//! the box, and needs as ghosts the particles of other ranks within `R_max` of its region
//! (method.md §2 step 6: every pair term reaches at most `R_max`).
//!
//! Regions are half-open, `[min, max)` per axis, except that a region touching the box's upper
//! face owns that face too, so every position inside the box has exactly one owner. Ghost
//! distances use the periodic minimum image, as the neighbour search does.
//!
//! A better partitioner (graph-based, or weighted by neighbour counts) replaces
//! [`CellBisection`] by implementing [`Partitioner`]; the rest of the parallel step sees only
//! the [`Decomposition`] it returns.

use crate::particles::neighbours::BoxGeometry;
use crate::Vector;

/// Relative imbalance `max / mean − 1` of the per-rank particle counts above which a run
/// rebalances (issue 17: "for example by more than 10 %").
pub const REBALANCE_IMBALANCE: f64 = 0.10;

/// One rank's part of the box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Region<const D: usize> {
    /// Lower corner (owned).
    pub min: Vector<D>,
    /// Upper corner (owned only where it is the box's upper face).
    pub max: Vector<D>,
}

impl<const D: usize> Region<D> {
    /// Volume (area in 2D).
    pub fn volume(&self) -> f64 {
        (0..D).map(|k| self.max[k] - self.min[k]).product()
    }
}

/// A way to split the box into one region per rank.
pub trait Partitioner<const D: usize> {
    /// Name for logs (`cell-bisection`).
    fn name(&self) -> &'static str;
    /// `ranks` regions tiling `geometry`'s box, holding about equal numbers of `points`.
    fn partition(
        &self,
        geometry: &BoxGeometry<D>,
        points: &[Vector<D>],
        ranks: usize,
    ) -> Decomposition<D>;
}

/// The regions of every rank, in rank order.
#[derive(Debug, Clone)]
pub struct Decomposition<const D: usize> {
    /// The box the regions tile.
    pub geometry: BoxGeometry<D>,
    /// Region of rank `r` at index `r`.
    pub regions: Vec<Region<D>>,
}

impl<const D: usize> Decomposition<D> {
    /// Whether region `r` owns `x` (half-open, closed at the box's upper faces; an empty
    /// region owns nothing).
    pub fn owns(&self, r: usize, x: &Vector<D>) -> bool {
        let (g, reg) = (&self.geometry, &self.regions[r]);
        (0..D).all(|k| {
            let below_max = x[k] < reg.max[k] || (reg.max[k] >= g.max[k] && x[k] <= g.max[k]);
            reg.min[k] < reg.max[k] && x[k] >= reg.min[k] && below_max
        })
    }

    /// The rank owning `x`; `None` outside the box.
    pub fn owner(&self, x: &Vector<D>) -> Option<usize> {
        (0..self.regions.len()).find(|&r| self.owns(r, x))
    }

    /// Particles per rank (points outside the box are not counted).
    pub fn counts(&self, points: &[Vector<D>]) -> Vec<usize> {
        let mut c = vec![0; self.regions.len()];
        for x in points {
            if let Some(r) = self.owner(x) {
                c[r] += 1;
            }
        }
        c
    }

    /// Distance from `x` to region `r`, with the minimum image on periodic axes (0 inside).
    pub fn distance(&self, r: usize, x: &Vector<D>) -> f64 {
        let (g, reg) = (&self.geometry, &self.regions[r]);
        let axis = |k: usize| {
            let gap = |y: f64| (reg.min[k] - y).max(y - reg.max[k]).max(0.0);
            if g.periodic[k] {
                let w = g.max[k] - g.min[k];
                gap(x[k]).min(gap(x[k] - w)).min(gap(x[k] + w))
            } else {
                gap(x[k])
            }
        };
        (0..D).map(|k| axis(k).powi(2)).sum::<f64>().sqrt()
    }

    /// The ghosts of rank `r`: indices of the points other ranks own that lie within `reach`
    /// of its region, in index order. Every point a pair term of an owned particle can reach is
    /// among them.
    pub fn ghosts(&self, r: usize, points: &[Vector<D>], reach: f64) -> Vec<usize> {
        (0..points.len())
            .filter(|&j| !self.owns(r, &points[j]) && self.distance(r, &points[j]) <= reach)
            .collect()
    }
}

/// `max / mean − 1` of per-rank counts (0 for no particles).
pub fn imbalance(counts: &[usize]) -> f64 {
    let total: usize = counts.iter().sum();
    if total == 0 {
        return 0.0;
    }
    imbalance_of_max(*counts.iter().max().unwrap_or(&0), counts.len(), total)
}

/// [`imbalance`] of `ranks` counts summing to `total` whose largest is `max`.
pub fn imbalance_of_max(max: usize, ranks: usize, total: usize) -> f64 {
    if total == 0 {
        return 0.0;
    }
    // (max · n − total) / total: an exact integer numerator, so 110 against 90 is 0.1 exactly
    (max * ranks).saturating_sub(total) as f64 / total as f64
}

/// Whether counts have drifted apart by more than [`REBALANCE_IMBALANCE`].
pub fn needs_rebalance(counts: &[usize]) -> bool {
    imbalance(counts) > REBALANCE_IMBALANCE
}

/// Recursive coordinate bisection along the cell grid: the rank set is halved (the larger half
/// first for odd counts), the region is cut across its longest axis at the cell boundary that
/// splits its particles closest to the ranks' proportion, and each side recurses. Cuts lie on
/// the grid `min + k · cell` of the whole box, so a region is a block of whole cells of the
/// neighbour search (cell = `R_max`) and ghosts come from whole neighbouring cells. Each side
/// of a cut keeps at least one cell layer where the region has two.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CellBisection {
    /// Cell edge length (`R_max`).
    pub cell: f64,
}

impl<const D: usize> Partitioner<D> for CellBisection {
    fn name(&self) -> &'static str {
        "cell-bisection"
    }

    fn partition(
        &self,
        geometry: &BoxGeometry<D>,
        points: &[Vector<D>],
        ranks: usize,
    ) -> Decomposition<D> {
        assert!(ranks >= 1, "a decomposition needs at least one rank");
        assert!(self.cell > 0.0, "the cell length must be positive");
        let whole = Region {
            min: geometry.min,
            max: geometry.max,
        };
        let inside: Vec<Vector<D>> = points
            .iter()
            .filter(|x| geometry.contains(x))
            .copied()
            .collect();
        let mut regions = Vec::with_capacity(ranks);
        self.bisect(geometry, whole, inside, ranks, &mut regions);
        Decomposition {
            geometry: *geometry,
            regions,
        }
    }
}

impl CellBisection {
    /// Cells of the whole box's grid inside `[lo, hi)` along axis `k`: their lower edges.
    fn edges<const D: usize>(&self, g: &BoxGeometry<D>, k: usize, lo: f64, hi: f64) -> Vec<f64> {
        let first = ((lo - g.min[k]) / self.cell).round() as i64;
        let mut e = vec![];
        let mut c = first;
        loop {
            let x = g.min[k] + c as f64 * self.cell;
            if x >= hi - 1e-12 * self.cell {
                break;
            }
            e.push(x.max(lo));
            c += 1;
        }
        e
    }

    fn bisect<const D: usize>(
        &self,
        g: &BoxGeometry<D>,
        region: Region<D>,
        points: Vec<Vector<D>>,
        ranks: usize,
        out: &mut Vec<Region<D>>,
    ) {
        if ranks == 1 {
            out.push(region);
            return;
        }
        let left_ranks = ranks.div_ceil(2);
        // the longest axis in whole cells that can still be cut
        let cells = |k: usize| self.edges(g, k, region.min[k], region.max[k]);
        let axis = (0..D).filter(|&k| cells(k).len() >= 2).max_by(|&a, &b| {
            let (wa, wb) = (region.max[a] - region.min[a], region.max[b] - region.min[b]);
            wa.total_cmp(&wb).then(b.cmp(&a))
        });
        let Some(k) = axis else {
            // a single cell: the ranks beyond the first get empty regions at its upper face
            out.push(region);
            for _ in 1..ranks {
                let mut empty = region;
                empty.min = region.max;
                out.push(empty);
            }
            return;
        };
        let edges = cells(k);
        let mut per_cell = vec![0usize; edges.len()];
        for x in &points {
            let c = edges.partition_point(|&e| e <= x[k]).saturating_sub(1);
            per_cell[c] += 1;
        }
        let target = points.len() as f64 * left_ranks as f64 / ranks as f64;
        // cut at edge index `c` (1..len): cells [0, c) go left
        let (mut best, mut best_err, mut below) = (1, f64::INFINITY, 0usize);
        for c in 1..edges.len() {
            below += per_cell[c - 1];
            let err = (below as f64 - target).abs();
            if err < best_err {
                (best, best_err) = (c, err);
            }
        }
        let cut = edges[best];
        let (mut left, mut right) = (region, region);
        left.max[k] = cut;
        right.min[k] = cut;
        let (lp, rp): (Vec<_>, Vec<_>) = points.into_iter().partition(|x| x[k] < cut);
        self.bisect(g, left, lp, left_ranks, out);
        self.bisect(g, right, rp, ranks - left_ranks, out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn unit_box<const D: usize>(periodic: [bool; D]) -> BoxGeometry<D> {
        BoxGeometry {
            min: Vector::<D>::zeros(),
            max: Vector::<D>::from_element(1.0),
            periodic,
        }
    }

    /// A square lattice of spacing `l` filling the box (cell centres).
    fn lattice2(l: f64) -> Vec<Vector<2>> {
        let n = (1.0 / l).round() as usize;
        (0..n * n)
            .map(|i| Vector::<2>::new(((i % n) as f64 + 0.5) * l, ((i / n) as f64 + 0.5) * l))
            .collect()
    }

    /// Pairs within `reach` under the minimum image, by brute force.
    fn neighbours_of_region<const D: usize>(
        d: &Decomposition<D>,
        r: usize,
        x: &[Vector<D>],
        reach: f64,
    ) -> Vec<usize> {
        let owned: Vec<usize> = (0..x.len()).filter(|&i| d.owns(r, &x[i])).collect();
        (0..x.len())
            .filter(|&j| {
                !d.owns(r, &x[j])
                    && owned
                        .iter()
                        .any(|&i| d.geometry.min_image(x[i] - x[j]).norm() < reach)
            })
            .collect()
    }

    #[test]
    fn a_lattice_splits_evenly_and_every_particle_has_one_owner() {
        let x = lattice2(0.01); // 10,000 particles
        let g = unit_box([false, false]);
        let p = CellBisection { cell: 0.05 };
        for ranks in [1, 2, 3, 4, 7, 8] {
            let d = p.partition(&g, &x, ranks);
            assert_eq!(d.regions.len(), ranks);
            for xi in &x {
                let owners = (0..ranks).filter(|&r| d.owns(r, xi)).count();
                assert_eq!(owners, 1, "{xi:?} with {ranks} ranks");
            }
            let volume: f64 = d.regions.iter().map(Region::volume).sum();
            assert!(
                (volume - 1.0).abs() < 1e-12,
                "{ranks} ranks: regions cover {volume}"
            );
            // cuts are on the cell grid: a count misses its share by less than one cell layer
            // of the box (5 rows of 100 particles)
            let c = d.counts(&x);
            let share = x.len() as f64 / ranks as f64;
            for &n in &c {
                assert!((n as f64 - share).abs() < 500.0, "{ranks} ranks: {c:?}");
            }
            assert_eq!(c.iter().sum::<usize>(), x.len());
            for r in &d.regions {
                for k in 0..2 {
                    for v in [r.min[k], r.max[k]] {
                        let cells = v / 0.05;
                        assert!((cells - cells.round()).abs() < 1e-9, "cut {v} off the grid");
                    }
                }
            }
        }
    }

    #[test]
    fn a_column_of_liquid_is_cut_where_the_particles_are() {
        // the left 40 % of the box holds every particle: two ranks split that, not the box
        let x: Vec<Vector<2>> = lattice2(0.01).into_iter().filter(|p| p[0] < 0.4).collect();
        let d = CellBisection { cell: 0.05 }.partition(&unit_box([false, false]), &x, 2);
        assert!((d.regions[0].max[0] - 0.2).abs() < 1e-12, "{:?}", d.regions);
        let c = d.counts(&x);
        assert_eq!(c, vec![2000, 2000], "{:?}", d.regions);
        assert!(imbalance(&c).abs() < 1e-12);
    }

    #[test]
    fn imbalance_and_the_rebalance_threshold() {
        assert_eq!(imbalance(&[100, 100]), 0.0);
        assert!((imbalance(&[110, 90]) - 0.10).abs() < 1e-12);
        assert!(!needs_rebalance(&[110, 90]));
        assert!(needs_rebalance(&[111, 89]));
        assert_eq!(imbalance(&[0, 0, 0]), 0.0);
        assert!((imbalance(&[3, 0, 0]) - 2.0).abs() < 1e-12);
    }

    #[test]
    fn ghosts_wrap_around_a_periodic_axis() {
        let g = unit_box([true, false]);
        let d = CellBisection { cell: 0.1 }.partition(&g, &lattice2(0.05), 2);
        // rank 0 owns x < 0.5; a point at x = 0.97 is 0.03 from its left face through the wrap
        let x = vec![Vector::<2>::new(0.97, 0.5), Vector::<2>::new(0.6, 0.5)];
        assert_eq!(d.regions[0].max[0], 0.5);
        assert!((d.distance(0, &x[0]) - 0.03).abs() < 1e-12);
        assert_eq!(d.ghosts(0, &x, 0.05), vec![0]);
        let closed = Decomposition {
            geometry: unit_box([false, false]),
            regions: d.regions.clone(),
        };
        assert!((closed.distance(0, &x[0]) - 0.47).abs() < 1e-12);
        assert!(closed.ghosts(0, &x, 0.05).is_empty());
    }

    #[test]
    fn more_ranks_than_cells_leave_the_extra_ranks_empty() {
        let g = unit_box([false, false]);
        let x = lattice2(0.1);
        let d = CellBisection { cell: 0.5 }.partition(&g, &x, 6);
        assert_eq!(d.regions.len(), 6);
        for xi in &x {
            assert_eq!((0..6).filter(|&r| d.owns(r, xi)).count(), 1);
        }
        assert_eq!(d.counts(&x).iter().sum::<usize>(), x.len());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]

        /// Random particles in a 3D box, periodic or not: one owner each, and every particle
        /// within `reach` of an owned one (minimum image) is a ghost.
        #[test]
        fn ghosts_hold_every_neighbour_of_the_owned_particles(
            coords in prop::collection::vec((0.0..1.0f64, 0.0..1.0f64, 0.0..1.0f64), 1..300),
            ranks in 1usize..6,
            periodic in prop::array::uniform3(any::<bool>()),
            reach in 0.05..0.3f64,
        ) {
            let g = unit_box(periodic);
            let x: Vec<Vector<3>> = coords.iter().map(|&(a, b, c)| Vector::<3>::new(a, b, c)).collect();
            let d = CellBisection { cell: reach }.partition(&g, &x, ranks);
            prop_assert_eq!(d.regions.len(), ranks);
            for xi in &x {
                prop_assert_eq!((0..ranks).filter(|&r| d.owns(r, xi)).count(), 1);
            }
            for r in 0..ranks {
                let ghosts = d.ghosts(r, &x, reach);
                for j in neighbours_of_region(&d, r, &x, reach) {
                    prop_assert!(ghosts.binary_search(&j).is_ok(), "rank {} misses ghost {}", r, j);
                }
                for &j in &ghosts {
                    prop_assert!(!d.owns(r, &x[j]) && d.distance(r, &x[j]) <= reach);
                }
            }
        }
    }
}
