//! The numbers the friction laws are written over, so that each law is written once: `f64`
//! for the hybrid model's values, and forward-mode dual numbers for the exact derivatives of
//! the smooth model that `linearize` differentiates.

use std::ops::{Add, Div, Mul, Neg, Sub};

/// Field operations plus the few functions the friction laws use.
pub trait Scalar:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
{
    /// A constant.
    fn c(v: f64) -> Self;
    /// The value (without its derivative part).
    fn value(self) -> f64;
    fn exp(self) -> Self;
    fn powf(self, e: f64) -> Self;
}

impl Scalar for f64 {
    fn c(v: f64) -> Self {
        v
    }
    fn value(self) -> f64 {
        self
    }
    fn exp(self) -> Self {
        f64::exp(self)
    }
    fn powf(self, e: f64) -> Self {
        f64::powf(self, e)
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
        let e = self.re.exp();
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
            e * self.re.powf(e - 1.0) * self.du
        };
        Dual {
            re: self.re.powf(e),
            du,
        }
    }
}
