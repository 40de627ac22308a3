//! Forward-mode derivatives (Ceres's "jets"): a number with its gradient along `N` parameters.
//!
//! The calibration model is written once, generic over [`Real`]; evaluated on `f64` it is the
//! projection, on `Jet<N>` it is the projection and its exact Jacobian row with respect to the
//! `N` parameters a corner depends on (the rig's and its view's). Exact to rounding, unlike
//! finite differences, and with no hand-derived chain rule to get wrong: what the issue calls an
//! analytic Jacobian.

use std::ops::{Add, Div, Mul, Neg, Sub};

/// The arithmetic the model uses.
pub trait Real:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + Add<f64, Output = Self>
    + Sub<f64, Output = Self>
    + Mul<f64, Output = Self>
    + Div<f64, Output = Self>
{
    fn cst(v: f64) -> Self;
    /// The value, without derivatives.
    fn re(&self) -> f64;
    fn sin(self) -> Self;
    fn cos(self) -> Self;
    fn sqrt(self) -> Self;
}

impl Real for f64 {
    fn cst(v: f64) -> f64 {
        v
    }
    fn re(&self) -> f64 {
        *self
    }
    fn sin(self) -> f64 {
        f64::sin(self)
    }
    fn cos(self) -> f64 {
        f64::cos(self)
    }
    fn sqrt(self) -> f64 {
        f64::sqrt(self)
    }
}

/// A value and its derivatives along `N` parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Jet<const N: usize> {
    pub v: f64,
    pub d: [f64; N],
}

impl<const N: usize> Jet<N> {
    /// Parameter `k` of the `N`, at value `v`.
    pub fn var(v: f64, k: usize) -> Jet<N> {
        let mut d = [0.0; N];
        d[k] = 1.0;
        Jet { v, d }
    }

    /// `a * x + b * y` on the derivatives, `v` for the value (in place: a jet is a few
    /// hundred bytes, and building a new array per operation was most of the solver's time).
    #[inline]
    fn chain(v: f64, a: f64, x: &Jet<N>, b: f64, y: &Jet<N>) -> Jet<N> {
        let mut r = *x;
        r.v = v;
        for (rk, yk) in r.d.iter_mut().zip(&y.d) {
            *rk = a * *rk + b * yk;
        }
        r
    }

    #[inline]
    fn scaled(v: f64, a: f64, x: &Jet<N>) -> Jet<N> {
        let mut r = *x;
        r.v = v;
        for dk in &mut r.d {
            *dk *= a;
        }
        r
    }
}

impl<const N: usize> Add for Jet<N> {
    type Output = Jet<N>;
    fn add(self, o: Jet<N>) -> Jet<N> {
        Jet::chain(self.v + o.v, 1.0, &self, 1.0, &o)
    }
}

impl<const N: usize> Sub for Jet<N> {
    type Output = Jet<N>;
    fn sub(self, o: Jet<N>) -> Jet<N> {
        Jet::chain(self.v - o.v, 1.0, &self, -1.0, &o)
    }
}

impl<const N: usize> Mul for Jet<N> {
    type Output = Jet<N>;
    fn mul(self, o: Jet<N>) -> Jet<N> {
        Jet::chain(self.v * o.v, o.v, &self, self.v, &o)
    }
}

impl<const N: usize> Div for Jet<N> {
    type Output = Jet<N>;
    fn div(self, o: Jet<N>) -> Jet<N> {
        let q = self.v / o.v;
        Jet::chain(q, 1.0 / o.v, &self, -q / o.v, &o)
    }
}

impl<const N: usize> Neg for Jet<N> {
    type Output = Jet<N>;
    fn neg(self) -> Jet<N> {
        Jet::scaled(-self.v, -1.0, &self)
    }
}

impl<const N: usize> Add<f64> for Jet<N> {
    type Output = Jet<N>;
    fn add(self, o: f64) -> Jet<N> {
        Jet {
            v: self.v + o,
            d: self.d,
        }
    }
}

impl<const N: usize> Sub<f64> for Jet<N> {
    type Output = Jet<N>;
    fn sub(self, o: f64) -> Jet<N> {
        Jet {
            v: self.v - o,
            d: self.d,
        }
    }
}

impl<const N: usize> Mul<f64> for Jet<N> {
    type Output = Jet<N>;
    fn mul(self, o: f64) -> Jet<N> {
        Jet::scaled(self.v * o, o, &self)
    }
}

impl<const N: usize> Div<f64> for Jet<N> {
    type Output = Jet<N>;
    fn div(self, o: f64) -> Jet<N> {
        Jet::scaled(self.v / o, 1.0 / o, &self)
    }
}

impl<const N: usize> Real for Jet<N> {
    fn cst(v: f64) -> Jet<N> {
        Jet { v, d: [0.0; N] }
    }
    fn re(&self) -> f64 {
        self.v
    }
    fn sin(self) -> Jet<N> {
        let (s, c) = self.v.sin_cos();
        Jet::scaled(s, c, &self)
    }
    fn cos(self) -> Jet<N> {
        let (s, c) = self.v.sin_cos();
        Jet::scaled(c, -s, &self)
    }
    fn sqrt(self) -> Jet<N> {
        let r = self.v.sqrt();
        Jet::scaled(r, 0.5 / r, &self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A function of two variables written once, evaluated on jets, against central
    /// differences of its f64 form.
    fn f<T: Real>(x: T, y: T) -> T {
        (x * y + x.sin() / (y + 2.0)).sqrt() - (y * 3.0).cos() * x
    }

    #[test]
    fn jets_differentiate_like_finite_differences() {
        let (x, y) = (0.7, 1.3);
        let j = f(Jet::<2>::var(x, 0), Jet::<2>::var(y, 1));
        assert!((j.v - f(x, y)).abs() < 1e-15);
        let h = 1e-6;
        let dx = (f(x + h, y) - f(x - h, y)) / (2.0 * h);
        let dy = (f(x, y + h) - f(x, y - h)) / (2.0 * h);
        assert!((j.d[0] - dx).abs() < 1e-8, "{} vs {dx}", j.d[0]);
        assert!((j.d[1] - dy).abs() < 1e-8, "{} vs {dy}", j.d[1]);
    }
}
