//! The numbers the friction laws and the plant's right-hand side are written over, so that
//! each is written once: `f64` for the hybrid model's values, forward-mode dual numbers for
//! the exact derivatives of the smooth model that `linearize` differentiates, and jets
//! (several directions at once) for the Jacobian RODAS4 factors.

use std::ops::{Add, Div, Mul, Neg, Sub};

use crate::math;

/// Field operations plus the few functions the friction laws use. Products and quotients
/// with a plain `f64` constant are operations of their own: in jets they scale the
/// derivatives (K multiplications) instead of multiplying out a constant's zero derivatives
/// (3 K operations), with the same values (x * c equals c * x in IEEE arithmetic).
pub trait Scalar:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Mul<f64, Output = Self>
    + Div<f64, Output = Self>
    + Neg<Output = Self>
{
    /// A constant.
    fn c(v: f64) -> Self;
    /// The value (without its derivative part).
    fn value(self) -> f64;
    fn exp(self) -> Self;
    fn powf(self, e: f64) -> Self;
    /// |x|; in the derivative parts the slope of the right side (+1) at 0, as a forward
    /// difference would give.
    fn abs(self) -> Self;
}

impl Scalar for f64 {
    fn c(v: f64) -> Self {
        v
    }
    fn value(self) -> f64 {
        self
    }
    fn exp(self) -> Self {
        math::exp(self)
    }
    fn powf(self, e: f64) -> Self {
        math::powf(self, e)
    }
    fn abs(self) -> Self {
        f64::abs(self)
    }
}

/// A forward-mode dual number re + du eps, eps^2 = 0: `du` carries the derivative along one
/// direction exactly (no truncation error, unlike a difference quotient).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dual {
    pub re: f64,
    pub du: f64,
}

impl Add for Dual {
    type Output = Dual;
    fn add(self, o: Dual) -> Dual {
        Dual {
            re: self.re + o.re,
            du: self.du + o.du,
        }
    }
}

impl Sub for Dual {
    type Output = Dual;
    fn sub(self, o: Dual) -> Dual {
        Dual {
            re: self.re - o.re,
            du: self.du - o.du,
        }
    }
}

impl Mul for Dual {
    type Output = Dual;
    fn mul(self, o: Dual) -> Dual {
        Dual {
            re: self.re * o.re,
            du: self.du * o.re + self.re * o.du,
        }
    }
}

impl Div for Dual {
    type Output = Dual;
    fn div(self, o: Dual) -> Dual {
        Dual {
            re: self.re / o.re,
            du: (self.du * o.re - self.re * o.du) / (o.re * o.re),
        }
    }
}

impl Mul<f64> for Dual {
    type Output = Dual;
    fn mul(self, c: f64) -> Dual {
        Dual {
            re: self.re * c,
            du: self.du * c,
        }
    }
}

impl Div<f64> for Dual {
    type Output = Dual;
    fn div(self, c: f64) -> Dual {
        Dual {
            re: self.re / c,
            du: self.du / c,
        }
    }
}

impl Neg for Dual {
    type Output = Dual;
    fn neg(self) -> Dual {
        Dual {
            re: -self.re,
            du: -self.du,
        }
    }
}

impl Scalar for Dual {
    fn c(v: f64) -> Self {
        Dual { re: v, du: 0.0 }
    }
    fn value(self) -> f64 {
        self.re
    }
    fn exp(self) -> Self {
        let e = math::exp(self.re);
        Dual {
            re: e,
            du: e * self.du,
        }
    }
    fn powf(self, e: f64) -> Self {
        // x^e at x = 0 (|v| at rest): slope 0 for e > 1, 1 for e = 1.
        let du = if self.re == 0.0 {
            if e > 1.0 { 0.0 } else { self.du }
        } else {
            e * math::powf(self.re, e - 1.0) * self.du
        };
        Dual {
            re: math::powf(self.re, e),
            du,
        }
    }
    fn abs(self) -> Self {
        if self.re < 0.0 { -self } else { self }
    }
}

/// A jet: a value and its derivatives along K directions at once, re + sum_k du[k] eps_k with
/// eps_j eps_k = 0. One evaluation of a function in jets gives K columns of its Jacobian
/// exactly; the value part is computed by the same f64 operations as in plain `f64`, so it
/// equals the plain evaluation bit for bit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Jet<const K: usize> {
    pub re: f64,
    pub du: [f64; K],
}

impl<const K: usize> Jet<K> {
    /// The independent variable of direction `k`: value `re`, derivative 1 along k.
    pub fn variable(re: f64, k: usize) -> Self {
        let mut du = [0.0; K];
        du[k] = 1.0;
        Jet { re, du }
    }

    /// Derivatives scaled by `f`: the chain rule through a function of slope f.
    fn scaled(self, re: f64, f: f64) -> Self {
        let mut du = self.du;
        for d in &mut du {
            *d *= f;
        }
        Jet { re, du }
    }
}

impl<const K: usize> Add for Jet<K> {
    type Output = Self;
    fn add(self, o: Self) -> Self {
        let mut du = self.du;
        for (d, od) in du.iter_mut().zip(o.du) {
            *d += od;
        }
        Jet {
            re: self.re + o.re,
            du,
        }
    }
}

impl<const K: usize> Sub for Jet<K> {
    type Output = Self;
    fn sub(self, o: Self) -> Self {
        let mut du = self.du;
        for (d, od) in du.iter_mut().zip(o.du) {
            *d -= od;
        }
        Jet {
            re: self.re - o.re,
            du,
        }
    }
}

impl<const K: usize> Mul for Jet<K> {
    type Output = Self;
    fn mul(self, o: Self) -> Self {
        let mut du = [0.0; K];
        for (k, d) in du.iter_mut().enumerate() {
            *d = self.du[k] * o.re + self.re * o.du[k];
        }
        Jet {
            re: self.re * o.re,
            du,
        }
    }
}

impl<const K: usize> Div for Jet<K> {
    type Output = Self;
    fn div(self, o: Self) -> Self {
        let q = self.re / o.re;
        let mut du = [0.0; K];
        for (k, d) in du.iter_mut().enumerate() {
            *d = (self.du[k] - q * o.du[k]) / o.re;
        }
        Jet { re: q, du }
    }
}

impl<const K: usize> Mul<f64> for Jet<K> {
    type Output = Self;
    fn mul(self, c: f64) -> Self {
        self.scaled(self.re * c, c)
    }
}

impl<const K: usize> Div<f64> for Jet<K> {
    type Output = Self;
    fn div(self, c: f64) -> Self {
        let mut du = self.du;
        for d in &mut du {
            *d /= c;
        }
        Jet {
            re: self.re / c,
            du,
        }
    }
}

impl<const K: usize> Neg for Jet<K> {
    type Output = Self;
    fn neg(self) -> Self {
        self.scaled(-self.re, -1.0)
    }
}

impl<const K: usize> Scalar for Jet<K> {
    fn c(v: f64) -> Self {
        Jet {
            re: v,
            du: [0.0; K],
        }
    }
    fn value(self) -> f64 {
        self.re
    }
    fn exp(self) -> Self {
        let e = math::exp(self.re);
        self.scaled(e, e)
    }
    fn powf(self, e: f64) -> Self {
        // As for `Dual`: at x = 0 slope 0 for e > 1, 1 for e = 1.
        let slope = if self.re == 0.0 {
            if e > 1.0 { 0.0 } else { 1.0 }
        } else {
            e * math::powf(self.re, e - 1.0)
        };
        self.scaled(math::powf(self.re, e), slope)
    }
    fn abs(self) -> Self {
        if self.re < 0.0 { -self } else { self }
    }
}
