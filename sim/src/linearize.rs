//! Jacobian linearization (3.34)-(3.47) of the capsubot with the smooth sign (3.35).
//!
//! The hybrid model has no Jacobian at rest (sgn and the stick mode are not differentiable),
//! so, as in the thesis, sgn is replaced by sgn_k(x) = ((1+x)^k - (1-x)^k) / ((1+x)^k + (1-x)^k)
//! and |x| by x sgn_k(x) (3.36). The Jacobians are computed exactly by forward-mode automatic
//! differentiation (dual numbers) of that smooth model and reported with the largest
//! deviation from central differences.

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

use crate::bounds;
use crate::error::Result;
use crate::friction::Law;
use crate::math;
use crate::scalar::{Dual, Scalar};
pub use crate::spec::OperatingPoint;
use crate::spec::{self, FrictionPair, PlantSpec, default_sharpness};

/// What to linearize, and where.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct LinearizeSpec {
    pub plant: PlantSpec,
    pub friction: FrictionPair,
    /// Smooth-sign sharpness k [s/m] (the thesis's k = 30; its slope at 0). Default 30.
    #[serde(default = "default_sharpness")]
    pub sharpness: f64,
    #[serde(default)]
    pub operating_point: OperatingPoint,
}

impl LinearizeSpec {
    pub fn from_json(text: &str) -> Result<LinearizeSpec> {
        spec::parse_json(text)
    }

    pub fn normalize(mut self) -> Result<LinearizeSpec> {
        self.plant.normalize("plant")?;
        self.friction.normalize("friction")?;
        bounds::check("sharpness", self.sharpness, bounds::SHARPNESS)?;
        self.operating_point.check("operating_point")?;
        spec::check_linearizable(&self.friction, "friction")?;
        Ok(self)
    }
}

/// The linear model dx' = A dx + B du, y = C dx + D du, and its properties.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Linearization {
    /// State names in order: x_M, v_M, [z_g], x_m, v_m, [z_i] (bristles for LuGre contacts).
    pub state_names: Vec<String>,
    pub input_names: Vec<String>,
    /// Matrices as arrays of rows.
    pub a: Vec<Vec<f64>>,
    pub b: Vec<Vec<f64>>,
    pub c: Vec<Vec<f64>>,
    pub d: Vec<Vec<f64>>,
    /// Eigenvalues of A as [re, im] [1/s], sorted by real then imaginary part.
    pub eigenvalues: Vec<[f64; 2]>,
    /// Rank of [B, AB, ..., A^(n-1) B], computed as the dimension of the Krylov space of
    /// (A, B) by Arnoldi with re-orthogonalization: the monomial matrix itself is far too
    /// ill-conditioned here (entries from 1 to 1e15) for an SVD rank.
    pub controllability_rank: usize,
    pub controllable: bool,
    /// Largest |AD - CD| / max(1, |AD|) over the entries of A and B: automatic
    /// differentiation against central differences.
    pub finite_difference_deviation: f64,
}

/// The smooth sign (3.35) for |x| < 1, written as tanh(k artanh x) (the same function,
/// without overflowing powers); +-1 outside, where (3.35) itself falls back towards 0.
pub fn smooth_sign(x: f64, k: f64) -> f64 {
    if x >= 1.0 {
        1.0
    } else if x <= -1.0 {
        -1.0
    } else {
        math::tanh(k * math::atanh(x))
    }
}

/// (3.35) as printed, for checking `smooth_sign` (valid for |x| < 1).
pub fn smooth_sign_thesis(x: f64, k: f64) -> f64 {
    let (a, b) = (math::powf(1.0 + x, k), math::powf(1.0 - x, k));
    (a - b) / (a + b)
}

/// (3.37): d sgn_k / dx = 4k (1 - x^2)^(k-1) / ((1+x)^k + (1-x)^k)^2, for |x| < 1.
pub fn smooth_sign_slope(x: f64, k: f64) -> f64 {
    if x.abs() >= 1.0 {
        return 0.0;
    }
    // The same quantity as k (1 - s^2) / (1 - x^2) with s = sgn_k(x), which does not overflow.
    let s = smooth_sign(x, k);
    k * (1.0 - s * s) / (1.0 - x * x)
}

/// The smooth sign over the scalars the smooth model is written over.
trait SmoothSign: Scalar {
    fn sgn_k(self, k: f64) -> Self;
}

impl SmoothSign for f64 {
    fn sgn_k(self, k: f64) -> Self {
        smooth_sign(self, k)
    }
}

impl SmoothSign for Dual {
    fn sgn_k(self, k: f64) -> Self {
        Dual {
            re: smooth_sign(self.re, k),
            du: smooth_sign_slope(self.re, k) * self.du,
        }
    }
}

/// (force, dz/dt) of one contact at sliding velocity v and bristle z, smooth version: the
/// laws of `friction` with sgn_k(v) for the direction and v sgn_k(v) for |v| (3.36).
fn contact<T: SmoothSign>(law: &Law, v: T, z: T, k: f64) -> (T, T) {
    let dir = v.sgn_k(k);
    let speed = v * dir;
    match law {
        Law::Lugre { .. } => law.lugre_with(v, speed, z),
        _ => (law.sliding(v, speed, dir), T::c(0.0)),
    }
}

struct Smooth {
    shell_mass: f64,
    inner_mass: f64,
    ground: Law,
    inner: Law,
    k: f64,
}

impl Smooth {
    fn names(&self) -> Vec<String> {
        let mut n = vec!["x_M".to_string(), "v_M".to_string()];
        if self.ground.is_lugre() {
            n.push("z_g".into());
        }
        n.extend(["x_m".to_string(), "v_m".to_string()]);
        if self.inner.is_lugre() {
            n.push("z_i".into());
        }
        n
    }

    /// Right-hand side over the reduced state (only the bristles that exist).
    fn rhs<T: SmoothSign>(&self, x: &[T], u: T) -> Vec<T> {
        let lg = self.ground.is_lugre();
        let li = self.inner.is_lugre();
        let (vm_i, zg_i) = (1, 2);
        let xi_i = if lg { 3 } else { 2 };
        let (vi_i, zi_i) = (xi_i + 1, xi_i + 2);
        let zero = T::c(0.0);
        let vm = x[vm_i];
        let vi = x[vi_i];
        let zg = if lg { x[zg_i] } else { zero };
        let zi = if li { x[zi_i] } else { zero };
        let (fg, zgd) = contact(&self.ground, vm, zg, self.k);
        let (fi, zid) = contact(&self.inner, vi - vm, zi, self.k);
        let mut out = vec![zero; x.len()];
        out[0] = vm;
        out[vm_i] = (-u + fi - fg) / T::c(self.shell_mass);
        if lg {
            out[zg_i] = zgd;
        }
        out[xi_i] = vi;
        out[vi_i] = (u - fi) / T::c(self.inner_mass);
        if li {
            out[zi_i] = zid;
        }
        out
    }
}

/// Linearizes a normalized spec.
pub fn linearize(spec: &LinearizeSpec) -> Linearization {
    let p = &spec.plant;
    let sm = Smooth {
        shell_mass: p.capsule_mass,
        inner_mass: p.inner_mass,
        ground: Law::new(&spec.friction.ground, p.ground_normal_load()),
        inner: Law::new(&spec.friction.inner, p.inner_normal_load()),
        k: spec.sharpness,
    };
    let names = sm.names();
    let o = &spec.operating_point;
    let mut x0 = vec![o.capsule_position, o.capsule_velocity];
    if sm.ground.is_lugre() {
        x0.push(o.ground_bristle);
    }
    x0.extend([o.inner_position, o.inner_velocity]);
    if sm.inner.is_lugre() {
        x0.push(o.inner_bristle);
    }
    let n = x0.len();
    let mut a = vec![vec![0.0; n]; n];
    let mut b = vec![vec![0.0; 1]; n];
    let duals = |seed: Option<usize>| -> Vec<Dual> {
        x0.iter()
            .enumerate()
            .map(|(i, v)| Dual {
                re: *v,
                du: if Some(i) == seed { 1.0 } else { 0.0 },
            })
            .collect()
    };
    for j in 0..n {
        let col = sm.rhs(&duals(Some(j)), Dual::c(o.force));
        for i in 0..n {
            a[i][j] = col[i].du;
        }
    }
    let col = sm.rhs(
        &duals(None),
        Dual {
            re: o.force,
            du: 1.0,
        },
    );
    for i in 0..n {
        b[i][0] = col[i].du;
    }
    // Central differences of the f64 model, step scaled to each variable.
    let mut dev = 0.0f64;
    let fd = |i_var: Option<usize>| -> Vec<f64> {
        let (mut xp, mut xm) = (x0.clone(), x0.clone());
        let (mut up, mut um) = (o.force, o.force);
        let h = match i_var {
            Some(j) => {
                let h = 1e-7 * x0[j].abs().max(1e-3);
                xp[j] += h;
                xm[j] -= h;
                h
            }
            None => {
                let h = 1e-7 * o.force.abs().max(1.0);
                up += h;
                um -= h;
                h
            }
        };
        let (fp, fm) = (sm.rhs(&xp, up), sm.rhs(&xm, um));
        fp.iter()
            .zip(&fm)
            .map(|(p, m)| (p - m) / (2.0 * h))
            .collect()
    };
    for j in 0..n {
        let c = fd(Some(j));
        for i in 0..n {
            dev = dev.max((a[i][j] - c[i]).abs() / a[i][j].abs().max(1.0));
        }
    }
    let c = fd(None);
    for i in 0..n {
        dev = dev.max((b[i][0] - c[i]).abs() / b[i][0].abs().max(1.0));
    }

    let am = DMatrix::from_fn(n, n, |i, j| a[i][j]);
    let bm = DMatrix::from_fn(n, 1, |i, _| b[i][0]);
    let mut eig: Vec<[f64; 2]> = am
        .complex_eigenvalues()
        .iter()
        .map(|z| [z.re, z.im])
        .collect();
    eig.sort_by(|p, q| p[0].total_cmp(&q[0]).then(p[1].total_cmp(&q[1])));
    let rank = controllable_dimension(&am, &bm);
    let eye = (0..n)
        .map(|i| (0..n).map(|j| if i == j { 1.0 } else { 0.0 }).collect())
        .collect();
    Linearization {
        state_names: names,
        input_names: vec!["F".into()],
        a,
        b,
        c: eye,
        d: vec![vec![0.0]; n],
        eigenvalues: eig,
        controllability_rank: rank,
        controllable: rank == n,
        finite_difference_deviation: dev,
    }
}

/// Dimension of span{B, AB, A^2 B, ...}: Arnoldi with twice-applied Gram-Schmidt; a new
/// direction counts when its norm exceeds 1e-9 ||A||_F (relative to the unit vectors).
fn controllable_dimension(a: &DMatrix<f64>, b: &DMatrix<f64>) -> usize {
    let n = a.nrows();
    let bn = b.column(0).norm();
    if bn == 0.0 {
        return 0;
    }
    let tol = 1e-9 * a.norm().max(f64::MIN_POSITIVE);
    let mut q: Vec<nalgebra::DVector<f64>> = vec![b.column(0) / bn];
    while q.len() < n {
        let mut w = a * q.last().expect("q is never empty");
        for _ in 0..2 {
            for qi in &q {
                let c = qi.dot(&w);
                w -= qi * c;
            }
        }
        let wn = w.norm();
        if wn <= tol {
            break;
        }
        q.push(w / wn);
    }
    q.len()
}
