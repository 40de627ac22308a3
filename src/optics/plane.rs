//! Planes and lines in {C}.

use super::error::{InvalidInput, Result};
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// The plane `normal . x = offset_mm` in {C}, with a unit normal. For object planes the normal is
/// oriented with `normal.z >= 0` (OPTICS.md, "Focus"), so an object plane in front of the lens has
/// a negative offset.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    pub normal: Vector3<f64>,
    pub offset_mm: f64,
}

/// A plane as the API gives it: a point on it and a normal (any length, {C}).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PlaneSpec {
    /// A point of the plane ({C}, mm; within 1e7 mm when given in a request).
    pub point_mm: [f64; 3],
    /// Any length but zero.
    #[schemars(extend("contains" = {"not": {"const": 0}}))]
    pub normal: [f64; 3],
}

/// A line `point + t direction` in {C}; `direction` is a unit vector.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Line {
    pub point_mm: [f64; 3],
    pub direction: [f64; 3],
}

impl Plane {
    /// The API form: the point where the z axis of {C} meets the plane (or the foot of the
    /// perpendicular from the origin when the plane is parallel to z) and its unit normal.
    pub fn api_spec(&self) -> PlaneSpec {
        let point = if self.normal.z.abs() > 1e-9 {
            Vector3::new(0.0, 0.0, self.offset_mm / self.normal.z)
        } else {
            self.normal * self.offset_mm
        };
        PlaneSpec {
            point_mm: point.into(),
            normal: self.normal.into(),
        }
    }

    /// From a normal of any non-zero length and offset; orients `normal.z >= 0`.
    pub fn new(normal: Vector3<f64>, offset_mm: f64) -> Option<Plane> {
        let len = normal.norm();
        if !(len > 0.0) || !len.is_finite() || !offset_mm.is_finite() {
            return None;
        }
        let sign = if normal.z < 0.0 { -1.0 } else { 1.0 };
        Some(Plane {
            normal: normal * (sign / len),
            offset_mm: offset_mm * sign / len,
        })
    }

    pub fn through(point: &Vector3<f64>, normal: &Vector3<f64>) -> Option<Plane> {
        Plane::new(*normal, normal.dot(point))
    }

    /// Validated construction from the API form; errors name `field.point_mm` / `field.normal`.
    pub fn from_spec(spec: &PlaneSpec, field: &str) -> Result<Plane> {
        super::wire::point(&format!("{field}.point_mm"), &spec.point_mm)?;
        super::wire::point(&format!("{field}.normal"), &spec.normal)?;
        let n = Vector3::from(spec.normal);
        if spec.normal.iter().any(|v| !v.is_finite()) || n.norm() < 1e-12 {
            return Err(InvalidInput::new(
                format!("{field}.normal"),
                "must be three finite numbers, not all zero",
            ));
        }
        Plane::through(&Vector3::from(spec.point_mm), &n)
            .ok_or_else(|| InvalidInput::new(field, "is not a plane"))
    }

    /// Signed distance of `x` from the plane, positive on the side the normal points to (mm).
    pub fn signed_distance(&self, x: &Vector3<f64>) -> f64 {
        self.normal.dot(x) - self.offset_mm
    }

    /// The foot of the perpendicular from `x`.
    pub fn project(&self, x: &Vector3<f64>) -> Vector3<f64> {
        x - self.normal * self.signed_distance(x)
    }

    /// Intersection of the ray `origin + t dir` with the plane, if it is not parallel.
    pub fn intersect_ray(&self, origin: &Vector3<f64>, dir: &Vector3<f64>) -> Option<Vector3<f64>> {
        let den = self.normal.dot(dir);
        if den.abs() < 1e-300 {
            return None;
        }
        let t = (self.offset_mm - self.normal.dot(origin)) / den;
        Some(origin + dir * t)
    }

    /// The line where two planes meet; `None` when they are parallel (to 1e-12 rad).
    pub fn intersection(&self, other: &Plane) -> Option<Line> {
        let u = self.normal.cross(&other.normal);
        let uu = u.norm_squared();
        if uu < 1e-24 {
            return None;
        }
        // p = (d1 n2 - d2 n1) x u / |u|^2 satisfies both plane equations.
        let p = (other.normal * self.offset_mm - self.normal * other.offset_mm).cross(&u) / uu;
        let d = u / uu.sqrt();
        Some(Line {
            point_mm: p.into(),
            direction: d.into(),
        })
    }

    /// Angle between the two planes' normals (rad, 0..=pi/2).
    pub fn angle_to(&self, other: &Plane) -> f64 {
        self.normal.dot(&other.normal).abs().min(1.0).acos()
    }

    /// Two unit vectors that span the plane, orthogonal to each other and to the normal.
    pub fn basis(&self) -> (Vector3<f64>, Vector3<f64>) {
        let n = self.normal;
        let helper = if n.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        let u = (helper - n * n.dot(&helper)).normalize();
        let v = n.cross(&u);
        (u, v)
    }

    pub fn spec(&self, point: &Vector3<f64>) -> PlaneSpec {
        PlaneSpec {
            point_mm: self.project(point).into(),
            normal: self.normal.into(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intersection_lies_on_both_planes() {
        let a = Plane::new(Vector3::new(0.0, 0.3, 1.0), -500.0).unwrap();
        let b = Plane::new(Vector3::new(0.2, -0.1, 1.0), 20.0).unwrap();
        let l = a.intersection(&b).unwrap();
        for t in [-100.0, 0.0, 250.0] {
            let p = Vector3::from(l.point_mm) + Vector3::from(l.direction) * t;
            assert!(a.signed_distance(&p).abs() < 1e-9);
            assert!(b.signed_distance(&p).abs() < 1e-9);
        }
        assert!(a.intersection(&a).is_none());
    }

    #[test]
    fn spec_validation() {
        let bad = PlaneSpec {
            point_mm: [0.0, 0.0, -1.0],
            normal: [0.0, 0.0, 0.0],
        };
        assert_eq!(
            Plane::from_spec(&bad, "plane").unwrap_err().field,
            "plane.normal"
        );
        let bad = PlaneSpec {
            point_mm: [f64::NAN, 0.0, -1.0],
            normal: [0.0, 0.0, 1.0],
        };
        assert_eq!(
            Plane::from_spec(&bad, "plane").unwrap_err().field,
            "plane.point_mm[0]"
        );
    }
}
