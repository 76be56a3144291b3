//! The Jacobian RODAS4 factors and the stiffness test reads: exact columns from jets where
//! the right-hand side offers them, forward differences elsewhere, only over the states it
//! reads.

use crate::model::{Guards, N, State};
use crate::scalar::{Jet, Scalar};

use super::ode::*;

/// The most directions a Jacobian is taken in jets: the most arguments the plant's
/// right-hand side reads (v_M, v_m, both bristles and x_m, and the time; `Plant::reads`).
/// Beyond it, forward differences.
pub(super) const JET: usize = 6;

/// df/dy and df/dt at one point, by forward differences.
#[derive(Debug, Clone)]
pub(super) struct Linearization {
    /// The derivative f(t, y) there.
    pub(super) f0: State,
    /// df/dt.
    pub(super) ft: State,
    /// The states the right-hand side reads (`read[..n_read]`, ascending) and the others
    /// (`unread[..N - n_read]`): the columns of df/dy of the others are exactly zero.
    pub(super) read: [usize; N],
    pub(super) n_read: usize,
    pub(super) unread: [usize; N],
    /// df/dy [1/s per unit] in those coordinates: `jrr[a][b]` = df_read[a] / dy_read[b],
    /// `jur[c][b]` = df_unread[c] / dy_read[b].
    pub(super) jrr: [State; N],
    pub(super) jur: [State; N],
}

/// df/dy and df/dt at (t, y) into `lin`, and the evaluations spent: exact from one
/// evaluation in jets where the right-hand side offers it ([`linearize_in_jets`]), else by
/// forward differences (increments as in Hairer's codes: sqrt(eps max(1e-5, |x|))), one
/// evaluation for f(t, y) unless `f0` is it (the previous step's evaluation at its end) plus
/// one per argument the right-hand side reads. The other columns are exactly zero.
pub(super) fn linearize(
    ode: &impl Ode,
    t: f64,
    y: &State,
    f0: Option<State>,
    lin: &mut Linearization,
) -> u64 {
    let time = set_reads(ode, lin);
    if linearize_in_jets(ode, t, y, f0, time, lin).is_some() {
        return 1;
    }
    differences(ode, t, y, f0, time, lin)
}

/// [`linearize`] where f(t, y) is not at hand, with the guards at (t, y): (evaluations,
/// guards). The jets' value parts give both; else one plain evaluation does.
pub(super) fn linearize_with_guards(
    ode: &impl Ode,
    t: f64,
    y: &State,
    lin: &mut Linearization,
) -> (u64, Guards) {
    let time = set_reads(ode, lin);
    if let Some(g) = linearize_in_jets(ode, t, y, None, time, lin) {
        return (1, g);
    }
    let (f0, g) = ode.rhs_guards(t, y);
    (1 + differences(ode, t, y, Some(f0), time, lin), g)
}

/// The read and unread states of `lin` from `ode.reads()`; whether the time is read.
pub(super) fn set_reads(ode: &impl Ode, lin: &mut Linearization) -> bool {
    let reads = ode.reads();
    let (mut n_read, mut n_unread) = (0, 0);
    for j in 0..N {
        if reads.states[j] {
            lin.read[n_read] = j;
            n_read += 1;
        } else {
            lin.unread[n_unread] = j;
            n_unread += 1;
        }
    }
    lin.n_read = n_read;
    reads.time
}

/// [`linearize`] by forward differences (`lin`'s reads set): the evaluations spent.
pub(super) fn differences(
    ode: &impl Ode,
    t: f64,
    y: &State,
    f0: Option<State>,
    time: bool,
    lin: &mut Linearization,
) -> u64 {
    let n_read = lin.n_read;
    let mut evaluations = 0;
    lin.f0 = match f0 {
        Some(f0) => f0,
        None => {
            evaluations += 1;
            ode.rhs(t, y)
        }
    };
    let f0 = &lin.f0;
    // Column b of df/dy: row a of `jrr` is the read state read[a], row c of `jur` unread[c].
    for b in 0..n_read {
        let j = lin.read[b];
        evaluations += 1;
        let d = (EPS * y[j].abs().max(1e-5)).sqrt();
        let mut yp = *y;
        yp[j] += d;
        let d = yp[j] - y[j];
        let fp = ode.rhs(t, &yp);
        for a in 0..n_read {
            let i = lin.read[a];
            lin.jrr[a][b] = (fp[i] - f0[i]) / d;
        }
        for c in 0..N - n_read {
            let i = lin.unread[c];
            lin.jur[c][b] = (fp[i] - f0[i]) / d;
        }
    }
    lin.ft = [0.0; N];
    if time {
        evaluations += 1;
        let dt = (EPS * t.abs().max(1e-5)).sqrt();
        let tp = t + dt;
        let fp = ode.rhs(tp, y);
        for i in 0..N {
            lin.ft[i] = (fp[i] - f0[i]) / (tp - t);
        }
    }
    evaluations
}

/// [`linearize`] from one evaluation in jets (the read states' and the time's columns,
/// exact) when the right-hand side offers it and reads at most [`JET`] arguments: the
/// guards at (t, y), or `None` for the differences. `lin`'s read and unread states are set.
pub(super) fn linearize_in_jets(
    ode: &impl Ode,
    t: f64,
    y: &State,
    f0: Option<State>,
    time: bool,
    lin: &mut Linearization,
) -> Option<Guards> {
    // As many directions as arguments: a jet's cost grows with its length.
    match lin.n_read + usize::from(time) {
        0 | 1 => jets::<1>(ode, t, y, f0, time, lin),
        2 => jets::<2>(ode, t, y, f0, time, lin),
        3 => jets::<3>(ode, t, y, f0, time, lin),
        4 => jets::<4>(ode, t, y, f0, time, lin),
        5 => jets::<5>(ode, t, y, f0, time, lin),
        JET => jets::<JET>(ode, t, y, f0, time, lin),
        _ => None,
    }
}

/// [`linearize_in_jets`] in jets of K directions (K >= the read states plus the time).
pub(super) fn jets<const K: usize>(
    ode: &impl Ode,
    t: f64,
    y: &State,
    f0: Option<State>,
    time: bool,
    lin: &mut Linearization,
) -> Option<Guards> {
    let n_read = lin.n_read;
    let tj = if time {
        Jet::variable(t, n_read)
    } else {
        Jet::c(t)
    };
    let mut yj = y.map(Jet::<K>::c);
    for (b, &j) in lin.read[..n_read].iter().enumerate() {
        yj[j] = Jet::variable(y[j], b);
    }
    let mut fj = [Jet::<K>::c(0.0); N];
    let g = ode.rhs_jet(tj, &yj, &mut fj)?;
    // The value parts are the plain evaluation, bit for bit: the given f0 is the same.
    lin.f0 = f0.unwrap_or_else(|| fj.map(|x| x.re));
    // Rows of K entries (a fixed length: moves, not calls of memcpy); the entries from
    // `n_read` on are beyond the block that anything reads.
    for a in 0..n_read {
        lin.jrr[a][..K].copy_from_slice(&fj[lin.read[a]].du);
    }
    for c in 0..N - n_read {
        lin.jur[c][..K].copy_from_slice(&fj[lin.unread[c]].du);
    }
    for i in 0..N {
        lin.ft[i] = if time { fj[i].du[n_read] } else { 0.0 };
    }
    Some(g)
}

impl Linearization {
    pub(super) fn zero() -> Linearization {
        Linearization {
            f0: [0.0; N],
            ft: [0.0; N],
            read: [0; N],
            n_read: 0,
            unread: [0; N],
            jrr: [[0.0; N]; N],
            jur: [[0.0; N]; N],
        }
    }
}
