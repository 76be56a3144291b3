//! Every transcendental function the core evaluates, from the pure-Rust `libm` crate (a port
//! of musl's), so that a result's bytes do not depend on the machine: `f64::exp` and its
//! siblings call the platform's C library, whose last bit differs between glibc versions,
//! macOS and Windows, and one ulp in a step-size controller moves every later step. +, -, *, /
//! and `sqrt` are correctly rounded by IEEE 754 and stay as they are. `sim/clippy.toml`
//! forbids the `f64` methods outside this module.
//!
//! The matrix exponential is here for the same reason: nalgebra's chooses its Padé degree
//! and scaling with the platform's `powf` and `log2`.

use nalgebra::DMatrix;

/// e^x.
pub fn exp(x: f64) -> f64 {
    libm::exp(x)
}

/// The natural logarithm.
pub fn ln(x: f64) -> f64 {
    libm::log(x)
}

/// x^e.
pub fn powf(x: f64, e: f64) -> f64 {
    libm::pow(x, e)
}

/// cos x, x in radians.
pub fn cos(x: f64) -> f64 {
    libm::cos(x)
}

/// tanh x.
pub fn tanh(x: f64) -> f64 {
    libm::tanh(x)
}

/// artanh x, for |x| < 1.
pub fn atanh(x: f64) -> f64 {
    libm::atanh(x)
}

/// The [13/13] Padé approximant's numerator coefficients (Higham 2005, "The scaling and
/// squaring method for the matrix exponential revisited", table 2.3 and eq. 2.10).
const PADE13: [f64; 14] = [
    64_764_752_532_480_000.0,
    32_382_376_266_240_000.0,
    7_771_770_303_897_600.0,
    1_187_353_796_428_800.0,
    129_060_195_264_000.0,
    10_559_470_521_600.0,
    670_442_572_800.0,
    33_522_128_640.0,
    1_323_241_920.0,
    40_840_800.0,
    960_960.0,
    16_380.0,
    182.0,
    1.0,
];

/// theta_13 (Higham 2005, table 2.3): up to this 1-norm the [13/13] approximant is exact to
/// the unit roundoff in backward error.
const THETA13: f64 = 5.371_920_351_148_152;

/// Diagonal powers of two d with D^-1 A D balanced (Parlett and Reinsch's iteration, as
/// LAPACK's gebal without permutations): row and column off-diagonal 1-norms within a factor
/// of two of each other. Multiplying by a power of two is exact, so e^A = D e^(D^-1 A D) D^-1
/// holds in floating point as in exact arithmetic, and the balanced matrix's far smaller norm
/// needs fewer squarings (the model's generators mix stiffnesses of 1e5 N/m with unit
/// couplings: unbalanced, their squarings lost four digits).
fn balance(a: &mut DMatrix<f64>) -> Vec<f64> {
    let n = a.nrows();
    let mut d = vec![1.0; n];
    let mut changed = true;
    while changed {
        changed = false;
        for i in 0..n {
            let c: f64 = (0..n).filter(|&k| k != i).map(|k| a[(k, i)].abs()).sum();
            let r: f64 = (0..n).filter(|&k| k != i).map(|k| a[(i, k)].abs()).sum();
            if c == 0.0 || r == 0.0 {
                continue;
            }
            let (mut f, mut cf, mut rf) = (1.0, c, r);
            while cf < rf * 0.5 {
                (f, cf, rf) = (f * 2.0, cf * 2.0, rf * 0.5);
            }
            while cf >= rf * 2.0 {
                (f, cf, rf) = (f * 0.5, cf * 0.5, rf * 2.0);
            }
            if (cf + rf) < 0.95 * (c + r) {
                changed = true;
                d[i] *= f;
                for k in 0..n {
                    a[(i, k)] /= f;
                    a[(k, i)] *= f;
                }
            }
        }
    }
    d
}

/// e^A of a square matrix: balanced (see [`balance`]), then scaling and squaring with the
/// [13/13] Padé approximant: halved until its 1-norm is at most theta_13 (halving is exact,
/// so the scaling needs no logarithm), the approximant solved for by LU, squared back, and
/// the balancing undone. One fixed degree costs a few more products than Higham's degree
/// choice on small norms; it serves propagators computed once per distinct step and reused.
pub fn expm(a: &DMatrix<f64>) -> DMatrix<f64> {
    let n = a.nrows();
    assert_eq!(n, a.ncols(), "expm of a square matrix");
    let mut a = a.clone();
    let d = balance(&mut a);
    let norm = (0..n)
        .map(|j| a.column(j).iter().map(|v| v.abs()).sum::<f64>())
        .fold(0.0, f64::max);
    let mut squarings = 0u32;
    let mut scale = 1.0;
    let mut scaled_norm = norm;
    while scaled_norm > THETA13 {
        scaled_norm *= 0.5;
        scale *= 0.5;
        squarings += 1;
    }
    let a1 = &a * scale;
    let ident = DMatrix::<f64>::identity(n, n);
    let a2 = &a1 * &a1;
    let a4 = &a2 * &a2;
    let a6 = &a4 * &a2;
    let b = &PADE13;
    let u_inner = &a6 * (&a6 * b[13] + &a4 * b[11] + &a2 * b[9])
        + &a6 * b[7]
        + &a4 * b[5]
        + &a2 * b[3]
        + &ident * b[1];
    let u = &a1 * u_inner;
    let v = &a6 * (&a6 * b[12] + &a4 * b[10] + &a2 * b[8])
        + &a6 * b[6]
        + &a4 * b[4]
        + &a2 * b[2]
        + &ident * b[0];
    let p = &v + &u;
    let q = &v - &u;
    let mut r = q
        .lu()
        .solve(&p)
        .expect("the [13/13] Pade denominator is nonsingular for 1-norms up to theta_13");
    for _ in 0..squarings {
        r = &r * &r;
    }
    for i in 0..n {
        for j in 0..n {
            r[(i, j)] *= d[i] / d[j];
        }
    }
    r
}

#[cfg(test)]
#[allow(clippy::disallowed_methods)] // the platform's functions are the reference here
mod tests {
    use super::*;

    /// e^A of a rotation generator is the rotation: cos and sin in closed form, over norms
    /// that take 0 to 6 squarings.
    #[test]
    fn the_exponential_of_a_rotation_generator_is_the_rotation() {
        for w in [1e-6, 0.3, 2.0, 5.0, 11.0, 40.0, 300.0] {
            let a = DMatrix::from_row_slice(2, 2, &[0.0, w, -w, 0.0]);
            let e = expm(&a);
            let (c, s) = (w.cos(), w.sin());
            let want = DMatrix::from_row_slice(2, 2, &[c, s, -s, c]);
            let err = (&e - &want).abs().max();
            assert!(
                err <= 64.0 * f64::EPSILON * w.max(1.0),
                "w = {w}: error {err:e}"
            );
        }
    }

    /// A nilpotent matrix (a chain of integrators): e^(A h) is the finite Taylor sum, whose
    /// entries h^k / k! are known exactly; a diagonal one gives e^(d_i).
    #[test]
    fn nilpotent_and_diagonal_matrices_match_their_closed_forms() {
        for h in [0.01, 1.0, 7.5, 30.0] {
            let mut a = DMatrix::<f64>::zeros(4, 4);
            for i in 0..3 {
                a[(i, i + 1)] = h;
            }
            let e = expm(&a);
            for i in 0..4 {
                for j in 0..4 {
                    let want = if j < i {
                        0.0
                    } else {
                        let k = (j - i) as i32;
                        h.powi(k) / (1..=k).product::<i32>() as f64
                    };
                    let err = (e[(i, j)] - want).abs();
                    assert!(
                        err <= 1e-13 * want.abs().max(1.0),
                        "h = {h} ({i}, {j}): {err:e}"
                    );
                }
            }
        }
        let d = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(vec![-20.0, -1.0, 0.5, 3.0]));
        let e = expm(&d);
        for i in 0..4 {
            let want = d[(i, i)].exp();
            // e^-20 is e^-5 squared twice: its relative error is four times that of e^-5.
            assert!((e[(i, i)] - want).abs() <= 1e-13 * want, "{i}");
        }
    }

    /// A stiff damped oscillator x'' = -k x - c x' (the shape of the model's contacts: 4e4
    /// N/m per kg against unit couplings), in closed form: e^(-c h / 2) times a rotation in
    /// the oscillator's own coordinates. Without balancing its eight squarings lost four digits
    /// (error 1.3e-10 at h = 0.02 s).
    #[test]
    fn a_stiff_damped_oscillator_matches_its_closed_form() {
        let (k, c) = (4.0e4, 300.0);
        let a = DMatrix::from_row_slice(2, 2, &[0.0, 1.0, -k, -c]);
        let w = (k - c * c / 4.0f64).sqrt();
        for h in [1e-5, 1e-3, 0.02, 0.05, 0.3] {
            let (e, s, co) = ((-c * h / 2.0).exp(), (w * h).sin(), (w * h).cos());
            let want = DMatrix::from_row_slice(
                2,
                2,
                &[
                    e * (co + c / (2.0 * w) * s),
                    e * s / w,
                    -k * e * s / w,
                    e * (co - c / (2.0 * w) * s),
                ],
            );
            let err = (expm(&(&a * h)) - &want).abs().max();
            let scale = want.abs().max();
            assert!(
                err <= 1e-14 * scale.max(1e-3),
                "h = {h}: {err:e} of {scale:e}"
            );
        }
    }

    /// The libm functions agree with the platform's to an ulp or two on ordinary arguments
    /// (they are the same functions; the point of them is the last bit being the same
    /// everywhere, not a different value).
    #[test]
    fn the_portable_functions_are_the_usual_functions() {
        let close = |a: f64, b: f64| (a - b).abs() <= 2.0 * f64::EPSILON * a.abs().max(b.abs());
        for i in 1..2000 {
            let x = i as f64 / 137.0 - 7.0;
            assert!(close(exp(x), x.exp()), "exp {x}");
            assert!(close(cos(x), x.cos()), "cos {x}");
            assert!(close(tanh(x), x.tanh()), "tanh {x}");
            let p = i as f64 / 50.0;
            assert!(close(ln(p), p.ln()), "ln {p}");
            assert!(close(powf(p, 1.7), p.powf(1.7)), "powf {p}");
            let y = x / 7.7;
            // musl's atanh is within a few ulps near +-1 (0.5 log1p(2x / (1 - x))).
            let (ours, theirs) = (atanh(y), y.atanh());
            assert!(
                (ours - theirs).abs() <= 8.0 * f64::EPSILON * theirs.abs(),
                "atanh {y}"
            );
        }
    }
}
