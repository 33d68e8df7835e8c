//! What one rank sends each step, decided from its own particles alone (issue 17). Two lists
//! come out, each as `(destination rank, local indices)` in ascending rank order:
//!
//! 1. **Migration** ([`migrations`]): the particles that left the rank's region go to their new
//!    owners.
//! 2. **Ghosts** ([`ghost_sends`]), after migration: every owned particle within `reach` of
//!    another rank's region goes there as a ghost.
//!
//! The owner decides both, and needs only the [`Decomposition`], which every rank holds. So no
//! rank has to ask another which particles it needs. What a rank receives as ghosts is exactly
//! [`Decomposition::ghosts`] of the whole particle set (the tests check this). These lists are
//! the graph a PetscSF (or an all-to-all exchange) carries.

use super::partition::Decomposition;
use crate::Vector;

/// Local indices per destination rank, ascending by rank; ranks with nothing are left out.
pub type SendLists = Vec<(usize, Vec<usize>)>;

/// A particle this rank holds that lies outside the box: no rank owns it (the step reports it
/// as having left the domain before any exchange).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("particle {index} at {position} is outside the box: no rank owns it")]
pub struct Unowned {
    /// Its local index.
    pub index: usize,
    /// Its position.
    pub position: String,
}

/// Groups `(rank, index)` pairs into [`SendLists`].
fn grouped(mut pairs: Vec<(usize, usize)>) -> SendLists {
    pairs.sort_unstable();
    let mut out: SendLists = vec![];
    for (r, i) in pairs {
        match out.last_mut() {
            Some((last, list)) if *last == r => list.push(i),
            _ => out.push((r, vec![i])),
        }
    }
    out
}

/// The particles of rank `rank` (positions `x`) that another rank now owns, by new owner.
pub fn migrations<const D: usize>(
    d: &Decomposition<D>,
    rank: usize,
    x: &[Vector<D>],
) -> Result<SendLists, Unowned> {
    let mut pairs = vec![];
    for (i, xi) in x.iter().enumerate() {
        match d.owner(xi) {
            Some(o) if o == rank => {}
            Some(o) => pairs.push((o, i)),
            None => {
                return Err(Unowned {
                    index: i,
                    position: format!("{:?}", xi.as_slice()),
                })
            }
        }
    }
    Ok(grouped(pairs))
}

/// The owned particles of rank `rank` (positions `x`, after migration) that lie within `reach`
/// of another rank's region, by that rank.
pub fn ghost_sends<const D: usize>(
    d: &Decomposition<D>,
    rank: usize,
    x: &[Vector<D>],
    reach: f64,
) -> SendLists {
    let mut pairs = vec![];
    for (i, xi) in x.iter().enumerate() {
        for r in (0..d.regions.len()).filter(|&r| r != rank) {
            if d.distance(r, xi) <= reach {
                pairs.push((r, i));
            }
        }
    }
    grouped(pairs)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::parallel::partition::{CellBisection, Partitioner};
    use crate::particles::neighbours::BoxGeometry;
    use proptest::prelude::*;

    #[test]
    fn send_lists_are_grouped_by_rank_in_order() {
        assert_eq!(
            grouped(vec![(2, 5), (0, 1), (2, 3), (0, 0)]),
            vec![(0, vec![0, 1]), (2, vec![3, 5])]
        );
        assert!(grouped(vec![]).is_empty());
    }

    #[test]
    fn a_particle_outside_the_box_is_named() {
        let g = BoxGeometry::<2> {
            min: Vector::<2>::zeros(),
            max: Vector::<2>::from_element(1.0),
            periodic: [false; 2],
        };
        let d = CellBisection { cell: 0.25 }.partition(&g, &[], 2);
        let x = [Vector::<2>::new(0.1, 0.1), Vector::<2>::new(1.5, 0.1)];
        let e = migrations(&d, 0, &x).unwrap_err();
        assert_eq!(e.index, 1);
        assert!(e.to_string().contains("outside the box"), "{e}");
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(32))]

        /// Particles held by the ranks of an old decomposition: after migration each rank
        /// holds exactly what the new one gives it, and the ghosts it receives are exactly
        /// `Decomposition::ghosts` of all particles.
        #[test]
        fn migration_then_ghosts_give_every_rank_its_share_and_its_halo(
            coords in prop::collection::vec((0.0..1.0f64, 0.0..1.0f64), 1..250),
            moved in prop::collection::vec((0.0..1.0f64, 0.0..1.0f64), 1..250),
            ranks in 1usize..6,
            periodic in prop::array::uniform2(any::<bool>()),
            reach in 0.05..0.3f64,
        ) {
            let g = BoxGeometry::<2> {
                min: Vector::<2>::zeros(),
                max: Vector::<2>::from_element(1.0),
                periodic,
            };
            let before: Vec<Vector<2>> = coords.iter().map(|&(a, b)| Vector::<2>::new(a, b)).collect();
            let part = CellBisection { cell: reach };
            let old = part.partition(&g, &before, ranks);
            // the particles move (as many as there are new positions), then the box is cut anew
            let mut now = before.clone();
            for (k, &(a, b)) in moved.iter().enumerate().take(now.len()) {
                now[k] = Vector::<2>::new(a, b);
            }
            let new = part.partition(&g, &now, ranks);
            // rank r holds global ids old-owned by r; it sends the migrants to their owners
            let mut held: Vec<Vec<usize>> = (0..ranks)
                .map(|r| (0..now.len()).filter(|&j| old.owns(r, &before[j])).collect())
                .collect();
            let mut arriving: Vec<Vec<usize>> = vec![vec![]; ranks];
            for (r, mine) in held.iter_mut().enumerate() {
                let x: Vec<Vector<2>> = mine.iter().map(|&j| now[j]).collect();
                let mut leaving = vec![];
                for (dest, list) in migrations(&new, r, &x).unwrap() {
                    prop_assert!(dest != r);
                    for i in list {
                        arriving[dest].push(mine[i]);
                        leaving.push(mine[i]);
                    }
                }
                mine.retain(|j| !leaving.contains(j));
            }
            for (r, (mine, mut came)) in held.iter_mut().zip(arriving).enumerate() {
                mine.append(&mut came);
                mine.sort_unstable();
                let owned: Vec<usize> = (0..now.len()).filter(|&j| new.owns(r, &now[j])).collect();
                prop_assert_eq!(&*mine, &owned);
            }
            // each owner sends its ghosts; rank r receives exactly its halo
            let mut received: Vec<Vec<usize>> = vec![vec![]; ranks];
            for (s, mine) in held.iter().enumerate() {
                let x: Vec<Vector<2>> = mine.iter().map(|&j| now[j]).collect();
                for (dest, list) in ghost_sends(&new, s, &x, reach) {
                    prop_assert!(dest != s);
                    received[dest].extend(list.iter().map(|&i| mine[i]));
                }
            }
            for (r, got) in received.iter_mut().enumerate() {
                got.sort_unstable();
                prop_assert_eq!(&*got, &new.ghosts(r, &now, reach));
            }
        }
    }
}
