//! The pupil-centric thick-lens model (seed 000 §3.3-3.5, OPTICS.md "Conventions").
//!
//! A lens is described by what the imaging equation needs: focal length, pupil magnification and
//! the positions of the two pupils along the lens axis measured from the lens pivot. The
//! principal planes follow from these (OPTICS.md: `z_H = d_e + f(1 - 1/m_p)`,
//! `z_H' = d'_e + f(m_p - 1)`).

use super::error::{finite, positive, InvalidInput, Result};
use serde::{Deserialize, Serialize};

/// An ideal (aberration-free) thick lens with a real stop, in the pupil-centric description.
/// All lengths in mm along the lens axis from the lens pivot; positive towards the sensor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Lens {
    /// Focal length f (mm).
    #[schemars(range(min = super::wire::MIN_FOCAL_MM, max = super::wire::MAX_FOCAL_MM))]
    pub focal_length_mm: f64,
    /// Pupil magnification m_p = exit / entrance pupil diameter.
    #[schemars(range(
        min = super::wire::MIN_PUPIL_MAGNIFICATION,
        max = super::wire::MAX_PUPIL_MAGNIFICATION
    ))]
    pub pupil_magnification: f64,
    /// d_e: entrance pupil position from the pivot along the lens axis (mm).
    #[schemars(range(min = -super::wire::MAX_PUPIL_OFFSET_MM, max = super::wire::MAX_PUPIL_OFFSET_MM))]
    pub entrance_pupil_mm: f64,
    /// d'_e: exit pupil position from the pivot along the lens axis (mm).
    #[schemars(range(min = -super::wire::MAX_PUPIL_OFFSET_MM, max = super::wire::MAX_PUPIL_OFFSET_MM))]
    pub exit_pupil_mm: f64,
    /// F-number N for an object at infinity.
    #[schemars(range(min = super::wire::MIN_F_NUMBER, max = super::wire::MAX_F_NUMBER))]
    pub f_number: f64,
}

/// The distances a lens data sheet gives (seed 001, Fig. 10): pupils relative to the principal
/// planes, and where the front principal plane sits relative to the pivot.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct LensDatasheet {
    pub focal_length_mm: f64,
    pub f_number: f64,
    /// Entrance pupil position from the lens pivot along the axis (mm).
    pub entrance_pupil_mm: f64,
    /// a_n: directed distance from the entrance pupil to the front principal point H (mm).
    pub entrance_pupil_to_front_principal_mm: f64,
    /// a_x: directed distance from the exit pupil to the rear principal point H' (mm).
    pub exit_pupil_to_rear_principal_mm: f64,
    /// Directed distance from H to H' (mm); negative for many retrofocus designs.
    pub principal_plane_separation_mm: f64,
}

/// How far the two data-sheet distances may disagree about the pupil magnification, expressed as
/// the error in a_n (mm) that the magnification taken from a_x predicts. Data sheets round to
/// 0.1 mm.
pub const DATASHEET_TOLERANCE_MM: f64 = 0.05;

impl Lens {
    /// Checks every field; the error names the first bad one (`lens.<field>`).
    pub fn validate(&self) -> Result<()> {
        use super::wire::*;
        within(
            "lens.focal_length_mm",
            self.focal_length_mm,
            MIN_FOCAL_MM,
            MAX_FOCAL_MM,
        )?;
        within(
            "lens.pupil_magnification",
            self.pupil_magnification,
            MIN_PUPIL_MAGNIFICATION,
            MAX_PUPIL_MAGNIFICATION,
        )?;
        let d = MAX_PUPIL_OFFSET_MM;
        within("lens.entrance_pupil_mm", self.entrance_pupil_mm, -d, d)?;
        within("lens.exit_pupil_mm", self.exit_pupil_mm, -d, d)?;
        within("lens.f_number", self.f_number, MIN_F_NUMBER, MAX_F_NUMBER)?;
        Ok(())
    }

    /// z_H: front principal point along the axis from the pivot (OPTICS.md).
    pub fn front_principal_mm(&self) -> f64 {
        let f = self.focal_length_mm;
        self.entrance_pupil_mm + f * (1.0 - 1.0 / self.pupil_magnification)
    }

    /// z_H': rear principal point along the axis from the pivot (OPTICS.md).
    pub fn rear_principal_mm(&self) -> f64 {
        let f = self.focal_length_mm;
        self.exit_pupil_mm + f * (self.pupil_magnification - 1.0)
    }

    /// Entrance pupil diameter f / N (mm).
    pub fn entrance_pupil_diameter_mm(&self) -> f64 {
        self.focal_length_mm / self.f_number
    }

    /// Exit pupil diameter m_p f / N (mm) (OPTICS.md, Depth of field).
    pub fn exit_pupil_diameter_mm(&self) -> f64 {
        self.pupil_magnification * self.entrance_pupil_diameter_mm()
    }

    /// Builds the pupil-centric description from a data sheet. m_p is taken from the exit side,
    /// `a_x = f (m_p - 1)`, and must agree with the entrance side, `a_n = f (1 - 1/m_p)`, within
    /// [`DATASHEET_TOLERANCE_MM`].
    pub fn from_datasheet(d: &LensDatasheet) -> Result<Lens> {
        let f = positive("lens.focal_length_mm", d.focal_length_mm)?;
        positive("lens.f_number", d.f_number)?;
        let d_e = finite("lens.entrance_pupil_mm", d.entrance_pupil_mm)?;
        let a_n = finite(
            "lens.entrance_pupil_to_front_principal_mm",
            d.entrance_pupil_to_front_principal_mm,
        )?;
        let a_x = finite(
            "lens.exit_pupil_to_rear_principal_mm",
            d.exit_pupil_to_rear_principal_mm,
        )?;
        let hh = finite(
            "lens.principal_plane_separation_mm",
            d.principal_plane_separation_mm,
        )?;
        let m_p = 1.0 + a_x / f;
        if m_p <= 0.0 {
            return Err(InvalidInput::new(
                "lens.exit_pupil_to_rear_principal_mm",
                format!("implies a pupil magnification of {m_p:.4}, which must be > 0"),
            ));
        }
        let a_n_predicted = f * (1.0 - 1.0 / m_p);
        if (a_n_predicted - a_n).abs() > DATASHEET_TOLERANCE_MM {
            return Err(InvalidInput::new(
                "lens.entrance_pupil_to_front_principal_mm",
                format!(
                    "disagrees with exit_pupil_to_rear_principal_mm: the pupil magnification \
                     {m_p:.4} that a_x gives predicts a_n = {a_n_predicted:.3} mm, not {a_n} mm"
                ),
            ));
        }
        let z_h = d_e + a_n;
        let z_h_rear = z_h + hh;
        let lens = Lens {
            focal_length_mm: f,
            pupil_magnification: m_p,
            entrance_pupil_mm: d_e,
            exit_pupil_mm: z_h_rear - a_x,
            f_number: d.f_number,
        };
        lens.validate()?;
        Ok(lens)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cinegon_datasheet_gives_pupil_magnification_4_83() {
        // Seed 001: Cinegon 1.4/8.2 mm, a_n = 6.5 mm, a_x = 31.4 mm.
        let d = LensDatasheet {
            focal_length_mm: 8.2,
            f_number: 1.4,
            entrance_pupil_mm: 0.0,
            entrance_pupil_to_front_principal_mm: 6.5,
            exit_pupil_to_rear_principal_mm: 31.4,
            principal_plane_separation_mm: -3.0,
        };
        let lens = Lens::from_datasheet(&d).unwrap();
        assert!((lens.pupil_magnification - 4.83).abs() < 0.005);
        // m_p from the entrance side alone, 1 / (1 - a_n / f), agrees to 0.01.
        let from_entrance = 1.0 / (1.0 - 6.5 / 8.2);
        assert!((from_entrance - lens.pupil_magnification).abs() < 0.01);
        // The derived principal planes give back the data sheet's distances.
        assert!((lens.front_principal_mm() - lens.entrance_pupil_mm - 6.5).abs() < 0.01);
        assert!((lens.rear_principal_mm() - lens.exit_pupil_mm - 31.4).abs() < 1e-12);
        assert!((lens.rear_principal_mm() - lens.front_principal_mm() + 3.0).abs() < 0.01);
    }

    #[test]
    fn inconsistent_datasheet_names_the_field() {
        let d = LensDatasheet {
            focal_length_mm: 8.2,
            f_number: 1.4,
            entrance_pupil_mm: 0.0,
            entrance_pupil_to_front_principal_mm: 2.0,
            exit_pupil_to_rear_principal_mm: 31.4,
            principal_plane_separation_mm: 0.0,
        };
        let e = Lens::from_datasheet(&d).unwrap_err();
        assert_eq!(e.field, "lens.entrance_pupil_to_front_principal_mm");
    }

    #[test]
    fn validation_names_each_bad_field() {
        let good = Lens {
            focal_length_mm: 50.0,
            pupil_magnification: 1.2,
            entrance_pupil_mm: 0.0,
            exit_pupil_mm: 10.0,
            f_number: 4.0,
        };
        assert!(good.validate().is_ok());
        let cases: [(Lens, &str); 5] = [
            (
                Lens {
                    focal_length_mm: 0.0,
                    ..good
                },
                "lens.focal_length_mm",
            ),
            (
                Lens {
                    pupil_magnification: -1.0,
                    ..good
                },
                "lens.pupil_magnification",
            ),
            (
                Lens {
                    entrance_pupil_mm: f64::NAN,
                    ..good
                },
                "lens.entrance_pupil_mm",
            ),
            (
                Lens {
                    exit_pupil_mm: f64::INFINITY,
                    ..good
                },
                "lens.exit_pupil_mm",
            ),
            (
                Lens {
                    f_number: 0.0,
                    ..good
                },
                "lens.f_number",
            ),
        ];
        for (lens, field) in cases {
            assert_eq!(lens.validate().unwrap_err().field, field);
        }
    }
}
