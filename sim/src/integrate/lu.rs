//! The LU factorization of RODAS4's W = I / (gamma h) - J over the states the right-hand
//! side reads (the unread columns are zero), and its solves.

use crate::model::{N, State};

use super::jacobian::*;

/// Column C of the LU factorization with partial pivoting of an M x M array (rows below
/// the pivot eliminated, the row swap recorded in `perm`, the pivot's reciprocal, which the
/// elimination needs anyway, in `inv_pivot` for the solves); false at a zero or non-finite
/// pivot. C is a constant so that the pivot search and the updates have fixed lengths and
/// unroll (as loops of run-time length they were half of the LU's instructions: 66 M of the
/// unscaled triangle's run, now 30 M). Nothing for C >= M.
#[inline(always)]
pub(super) fn eliminate<const M: usize, const C: usize>(
    lu: &mut [[f64; M]; M],
    perm: &mut [usize; M],
    inv_pivot: &mut [f64; M],
) -> bool {
    if C >= M {
        return true;
    }
    let c = C;
    // The largest magnitude so far is kept, not reloaded through its row index: each
    // comparison then waits for a compare, not for a load whose address the last one chose.
    let (mut p, mut largest) = (c, lu[c][c].abs());
    for a in c + 1..M {
        let v = lu[a][c].abs();
        if v > largest {
            (p, largest) = (a, v);
        }
    }
    if largest == 0.0 || !largest.is_finite() {
        return false;
    }
    lu.swap(c, p);
    perm.swap(c, p);
    let inv = 1.0 / lu[c][c];
    inv_pivot[c] = inv;
    for a in c + 1..M {
        let l = lu[a][c] * inv;
        lu[a][c] = l;
        for b in c + 1..M {
            lu[a][b] -= l * lu[c][b];
        }
    }
    true
}

/// W = I / (gamma h) - J factored for the RODAS4 stages. Only the read states need an LU:
/// their block W_RR couples them; a state nobody reads has a zero column in J, so its
/// component follows from the others, x_u = gamma h (b_u + J_uR x_R). For the ideal drive
/// that is 3 of the 8 states, for a force drive on two LuGre contacts 5.
#[derive(Debug, Clone)]
pub(super) struct Factored {
    /// LU factors of W_RR in place (unit lower triangle below the diagonal), rows permuted.
    pub(super) lu: [State; N],
    /// Row permutation of partial pivoting composed with the read states: row a of `lu` is
    /// the equation of state `src[a]` (one lookup a row in each solve instead of two).
    pub(super) src: [usize; N],
    /// 1 / U's diagonal: the back substitution multiplies (a chain of five divisions, at
    /// ~13 cycles each, was the latency of every RODAS4 stage's solve).
    pub(super) inv_pivot: [f64; N],
    /// gamma h [s].
    pub(super) gh: f64,
}

impl Factored {
    pub(super) fn zero() -> Factored {
        Factored {
            lu: [[0.0; N]; N],
            src: [0; N],
            inv_pivot: [0.0; N],
            gh: 0.0,
        }
    }

    #[cfg(test)]
    pub(super) fn new(lin: &Linearization, gh: f64) -> Option<Factored> {
        let mut w = Factored::zero();
        w.refactor(lin, gh).then_some(w)
    }

    /// Factors W = I / (gamma h) - J for `gh` = gamma h [s] in place; false when W_RR is
    /// singular (a zero pivot).
    pub(super) fn refactor(&mut self, lin: &Linearization, gh: f64) -> bool {
        self.gh = gh;
        match lin.n_read {
            0 => true,
            1 => self.factor::<1>(lin),
            2 => self.factor::<2>(lin),
            3 => self.factor::<3>(lin),
            4 => self.factor::<4>(lin),
            5 => self.factor::<5>(lin),
            6 => self.factor::<6>(lin),
            7 => self.factor::<7>(lin),
            _ => self.factor::<N>(lin),
        }
    }

    /// LU factors with partial pivoting of W_RR = I / gh - J_RR (the leading M x M block
    /// of `lin.jrr`) into `self`; false at a zero pivot. Worked on an M x M array: rows of
    /// length M swap and eliminate, not of length 8.
    pub(super) fn factor<const M: usize>(&mut self, lin: &Linearization) -> bool {
        let inv_gh = 1.0 / self.gh;
        let mut lu = [[0.0; M]; M];
        for a in 0..M {
            for b in 0..M {
                lu[a][b] = -lin.jrr[a][b];
            }
            lu[a][a] += inv_gh;
        }
        let mut perm = [0; M];
        for (a, p) in perm.iter_mut().enumerate() {
            *p = a;
        }
        let mut inv = [0.0; M];
        let pivots = eliminate::<M, 0>(&mut lu, &mut perm, &mut inv)
            && eliminate::<M, 1>(&mut lu, &mut perm, &mut inv)
            && eliminate::<M, 2>(&mut lu, &mut perm, &mut inv)
            && eliminate::<M, 3>(&mut lu, &mut perm, &mut inv)
            && eliminate::<M, 4>(&mut lu, &mut perm, &mut inv)
            && eliminate::<M, 5>(&mut lu, &mut perm, &mut inv)
            && eliminate::<M, 6>(&mut lu, &mut perm, &mut inv)
            && eliminate::<M, 7>(&mut lu, &mut perm, &mut inv);
        if !pivots {
            return false;
        }
        for a in 0..M {
            self.lu[a][..M].copy_from_slice(&lu[a]);
            self.src[a] = lin.read[perm[a]];
        }
        self.inv_pivot[..M].copy_from_slice(&inv);
        true
    }

    /// x with W x = b.
    pub(super) fn solve(&self, lin: &Linearization, b: &State) -> State {
        match lin.n_read {
            0 => self.solve_of::<0>(lin, b),
            1 => self.solve_of::<1>(lin, b),
            2 => self.solve_of::<2>(lin, b),
            3 => self.solve_of::<3>(lin, b),
            4 => self.solve_of::<4>(lin, b),
            5 => self.solve_of::<5>(lin, b),
            6 => self.solve_of::<6>(lin, b),
            7 => self.solve_of::<7>(lin, b),
            _ => self.solve_of::<N>(lin, b),
        }
    }

    /// [`Factored::solve`] with M = `lin.n_read` read states.
    pub(super) fn solve_of<const M: usize>(&self, lin: &Linearization, b: &State) -> State {
        let r = &lin.read;
        let mut z = [0.0; M];
        for a in 0..M {
            let mut acc = b[self.src[a]];
            for c in 0..a {
                acc -= self.lu[a][c] * z[c];
            }
            z[a] = acc;
        }
        // Each sum takes its terms in the order the unknowns become known, the newest last
        // (here from the bottom row up), so that a row waits for one product after the row
        // before it, not for a chain of all of them: the back substitution's latency is
        // then linear in M instead of quadratic.
        for a in (0..M).rev() {
            let mut acc = z[a];
            for c in (a + 1..M).rev() {
                acc -= self.lu[a][c] * z[c];
            }
            z[a] = acc * self.inv_pivot[a];
        }
        let mut x = [0.0; N];
        for a in 0..M {
            x[r[a]] = z[a];
        }
        for c in 0..N - M {
            let u = lin.unread[c];
            let mut acc = b[u];
            for a in (0..M).rev() {
                acc += lin.jur[c][a] * z[a];
            }
            x[u] = self.gh * acc;
        }
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// RODAS4's gamma (the factorization takes any gamma h).
    const GAMMA: f64 = 0.25;
    use crate::integrate::ode::uniform;

    /// The block solve over the read states equals a dense LU solve of the whole 8 x 8
    /// W = I / (gamma h) - J (nalgebra, an independent computation), for every count of read
    /// states, with the unread columns of J zero as `linearize` leaves them.
    #[test]
    fn the_block_solve_equals_a_dense_solve_of_w() {
        let h = 1e-3;
        let mut next = uniform(0x2545_f491_4f6c_dd1d);
        for n_read in 0..=N {
            // Read states: every other index first, so that the read set is not a prefix.
            let order = [1, 3, 5, 7, 0, 2, 4, 6];
            let mut read = [0; N];
            let mut unread = [0; N];
            let mut is_read = [false; N];
            for &i in &order[..n_read] {
                is_read[i] = true;
            }
            let (mut a, mut b) = (0, 0);
            for i in 0..N {
                if is_read[i] {
                    read[a] = i;
                    a += 1;
                } else {
                    unread[b] = i;
                    b += 1;
                }
            }
            let mut jy = [[0.0; N]; N];
            for row in &mut jy {
                for (j, v) in row.iter_mut().enumerate() {
                    if is_read[j] {
                        // Stiff and non-symmetric, as a sliding LuGre contact is.
                        *v = 1e4 * next();
                    }
                }
            }
            let (mut jrr, mut jur) = ([[0.0; N]; N], [[0.0; N]; N]);
            for (ra, &i) in read[..n_read].iter().enumerate() {
                for (rb, &j) in read[..n_read].iter().enumerate() {
                    jrr[ra][rb] = jy[i][j];
                }
            }
            for (c, &u) in unread[..N - n_read].iter().enumerate() {
                for (rb, &j) in read[..n_read].iter().enumerate() {
                    jur[c][rb] = jy[u][j];
                }
            }
            let lin = Linearization {
                f0: [0.0; N],
                ft: [0.0; N],
                read,
                n_read,
                unread,
                jrr,
                jur,
            };
            let rhs: State = std::array::from_fn(|_| next());
            let x = Factored::new(&lin, GAMMA * h).unwrap().solve(&lin, &rhs);
            let w = nalgebra::SMatrix::<f64, N, N>::from_fn(|i, j| {
                f64::from(u8::from(i == j)) / (GAMMA * h) - jy[i][j]
            });
            let dense = w.lu().solve(&nalgebra::SVector::from(rhs)).unwrap();
            for i in 0..N {
                let scale = dense[i].abs().max(1e-300);
                assert!(
                    (x[i] - dense[i]).abs() <= 1e-10 * scale.max(dense.amax()),
                    "{n_read} read states, component {i}: {} vs {}",
                    x[i],
                    dense[i]
                );
            }
        }
    }
}
