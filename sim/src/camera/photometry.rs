//! What the simulated sensor makes of the light the renderers give it: EMVA 1288's linear
//! camera model (signal and dark electrons, each Poisson; saturation; read noise; the
//! conversion gain; the black level; quantisation), as digital numbers.

use serde::{Deserialize, Serialize};

/// Exposure and the sensor's electronics. Fields left out of a JSON document take their
/// defaults.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Photometry {
    pub exposure_us: f64,
    /// Analog gain (1 = unity: full well maps to full scale).
    pub gain: f64,
    /// Electrons per second at radiance 1.
    pub electrons_per_second: f64,
    pub full_well_e: f64,
    pub read_noise_e: f64,
    pub bit_depth: u8,
    pub seed: u64,
    /// Shot, dark and read noise; false gives the noiseless expected signal (for checks of
    /// geometry, or as the mean a noise measurement is taken against).
    pub noise: bool,
    /// The offset added to every pixel (DN at the output's bit depth), so that read noise is
    /// not clipped at zero in the dark; none: 1/64 of full scale (4 DN at 8 bit, 1024 at 16),
    /// as sensors ship.
    pub black_level_dn: Option<f64>,
    /// Thermal electrons per second per pixel (Poisson, like the signal's).
    pub dark_current_e_per_s: f64,
}

impl Default for Photometry {
    fn default() -> Self {
        Photometry {
            exposure_us: 10_000.0,
            gain: 1.0,
            electrons_per_second: 800_000.0,
            full_well_e: 10_000.0,
            read_noise_e: 2.0,
            bit_depth: 8,
            seed: 1,
            noise: true,
            black_level_dn: None,
            dark_current_e_per_s: 1.0,
        }
    }
}

impl Photometry {
    /// Full scale (DN) at the bit depth.
    pub fn max_dn(&self) -> f64 {
        ((1u32 << self.bit_depth.clamp(1, 16)) - 1) as f64
    }

    /// The black level in DN.
    pub fn black_dn(&self) -> f64 {
        self.black_level_dn.unwrap_or((self.max_dn() + 1.0) / 64.0)
    }

    /// The conversion gain K (DN per electron).
    pub fn dn_per_e(&self) -> f64 {
        self.max_dn() / self.full_well_e * self.gain
    }
}

/// A Poisson draw of mean `mean`: exact (by inversion of the cumulative sum) below 30, where
/// the normal approximation's skew and its negative values would show in a dark frame; a
/// normal of the same mean and variance above.
fn poisson(mean: f64, uniform: &mut impl FnMut() -> f64, gauss: &mut impl FnMut() -> f64) -> f64 {
    if mean <= 0.0 {
        return 0.0;
    }
    if mean >= 30.0 {
        return mean + mean.sqrt() * gauss();
    }
    let u = uniform();
    let mut k = 0u32;
    let mut p = (-mean).exp();
    let mut cumulative = p;
    while u > cumulative && k < 200 {
        k += 1;
        p *= mean / k as f64;
        cumulative += p;
    }
    k as f64
}

/// Pixels per block of noise: the frame's noise is drawn block by block, each from its own
/// seeded streams, so it is the same however many threads draw it.
const NOISE_BLOCK: usize = 1 << 15;

/// Radiance to digital numbers (EMVA 1288's linear camera model): signal and dark electrons,
/// each Poisson; saturation at the full well; read noise; the conversion gain; the black level;
/// quantisation and clipping to the bit depth. Frames of a camera's size are drawn on
/// every core, in blocks of [`NOISE_BLOCK`].
pub fn to_digital(radiance: &[f32], ph: &Photometry) -> Vec<u16> {
    let mut out = vec![0u16; radiance.len()];
    let threads = super::render::pass_threads(radiance.len());
    let per_thread = (radiance.len().div_ceil(NOISE_BLOCK).div_ceil(threads) * NOISE_BLOCK).max(1);
    std::thread::scope(|scope| {
        for (t, (src, dst)) in radiance
            .chunks(per_thread)
            .zip(out.chunks_mut(per_thread))
            .enumerate()
        {
            let first = t * per_thread / NOISE_BLOCK;
            let mut work = move || {
                for (k, (s, d)) in src
                    .chunks(NOISE_BLOCK)
                    .zip(dst.chunks_mut(NOISE_BLOCK))
                    .enumerate()
                {
                    digitise_block(s, ph, first + k, d);
                }
            };
            if threads == 1 {
                work();
            } else {
                scope.spawn(work);
            }
        }
    });
    out
}

/// [`to_digital`] for one block of pixels, the `block`-th of its frame.
fn digitise_block(radiance: &[f32], ph: &Photometry, block: usize, out: &mut [u16]) {
    // Each block its own streams, from the frame's seed and the block's place.
    let seed = ph.seed ^ (block as u64 + 1).wrapping_mul(0xD1B5_4A32_D192_ED03);
    let mut rng = crate::stage::serve::Rng::new(seed);
    let mut spare: Option<f64> = None;
    let mut gauss_rng = crate::stage::serve::Rng::new(seed ^ 0x9E37_79B9_7F4A_7C15);
    let mut gauss = move || {
        // Marsaglia's polar method: exact normals in pairs, one log and no trigonometry.
        if let Some(z) = spare.take() {
            return z;
        }
        let uniform = |rng: &mut crate::stage::serve::Rng| {
            (rng.next_u64() >> 11) as f64 * (2.0 / (1u64 << 53) as f64) - 1.0
        };
        loop {
            let (u, v) = (uniform(&mut gauss_rng), uniform(&mut gauss_rng));
            let s = u * u + v * v;
            if s > 0.0 && s < 1.0 {
                let f = (-2.0 * s.ln() / s).sqrt();
                spare = Some(v * f);
                return u * f;
            }
        }
    };
    let mut uniform = move || (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
    let max_dn = ph.max_dn();
    let dn_per_e = ph.dn_per_e();
    let black = ph.black_dn();
    let exposure_s = ph.exposure_us * 1e-6;
    let e_per_radiance = ph.electrons_per_second * exposure_s;
    let dark_e = ph.dark_current_e_per_s.max(0.0) * exposure_s;
    for (&r, out) in radiance.iter().zip(out.iter_mut()) {
        *out = {
            let mean = (r as f64).max(0.0) * e_per_radiance + dark_e;
            let e = if ph.noise {
                // Photon and dark electrons are one Poisson count; the well then saturates,
                // and the read noise is added at the readout.
                poisson(mean, &mut uniform, &mut gauss).min(ph.full_well_e)
                    + ph.read_noise_e * gauss()
            } else {
                mean.min(ph.full_well_e)
            };
            let dn = e * dn_per_e + black;
            (dn + 0.5).clamp(0.0, max_dn) as u16
        };
    }
}

#[cfg(test)]
mod photometry_tests {
    use super::Photometry;

    #[test]
    fn a_partial_photometry_document_takes_the_defaults_for_the_rest() {
        let p: Photometry = serde_json::from_str(r#"{"exposure_us": 2500.0, "bit_depth": 16}"#)
            .expect("a partial document parses");
        assert_eq!(p.exposure_us, 2500.0);
        assert_eq!(p.bit_depth, 16);
        assert_eq!(p.full_well_e, Photometry::default().full_well_e);
        assert!(serde_json::from_str::<Photometry>(r#"{"exposure": 1.0}"#).is_err());
    }

    #[test]
    fn without_noise_the_signal_is_the_expected_one_and_with_it_scatters_by_its_variance() {
        use super::to_digital;
        let quiet = Photometry {
            noise: false,
            ..Photometry::default()
        };
        let flat = vec![0.5f32; 10_000];
        // 0.5 x 8000 e- of 10000 full well at 8 bit (0.0255 DN/e-): 102 DN over the black level
        // of 4 DN (dark current adds 0.01 e-).
        assert!(to_digital(&flat, &quiet).iter().all(|&d| d == 106));
        let noisy = to_digital(&flat, &Photometry::default());
        let (mean, var) = mean_var(&noisy);
        // Shot noise of 4000 e- plus 2 e- read noise, in DN, plus quantisation.
        let want = (4000.0 + 4.0) * 0.0255f64.powi(2) + 1.0 / 12.0;
        assert!((mean - 106.0).abs() < 0.1, "{mean}");
        assert!((var / want - 1.0).abs() < 0.1, "{var} vs {want}");
    }

    fn mean_var(v: &[u16]) -> (f64, f64) {
        let n = v.len() as f64;
        let mean = v.iter().map(|&d| d as f64).sum::<f64>() / n;
        let var = v.iter().map(|&d| (d as f64 - mean).powi(2)).sum::<f64>() / n;
        (mean, var)
    }

    /// EMVA 1288's photon transfer method on 16-bit frames: the temporal variance of pairs of
    /// frames against the mean over the dark level is a line whose slope is the conversion gain
    /// K and whose intercept is the read noise; the dark frame gives the read noise directly
    /// (which a camera without a black level would clip to 1.17 e- for a setting of 2).
    #[test]
    fn the_photon_transfer_curve_gives_back_the_gain_and_the_read_noise() {
        use super::to_digital;
        let ph = Photometry {
            bit_depth: 16,
            dark_current_e_per_s: 0.0,
            ..Photometry::default()
        };
        let k = ph.dn_per_e();
        let n = 200_000;
        // Variance of the difference of two frames, halved: the temporal noise, free of any
        // fixed pattern (the simulator has none, but the method does not assume it).
        let temporal = |radiance: f32, seed: u64| {
            let flat = vec![radiance; n];
            let a = to_digital(&flat, &Photometry { seed, ..ph });
            let b = to_digital(
                &flat,
                &Photometry {
                    seed: seed + 1000,
                    ..ph
                },
            );
            let mean = (mean_var(&a).0 + mean_var(&b).0) / 2.0;
            let diff: Vec<f64> = a
                .iter()
                .zip(&b)
                .map(|(&x, &y)| x as f64 - y as f64)
                .collect();
            let dm = diff.iter().sum::<f64>() / n as f64;
            let var = diff.iter().map(|d| (d - dm).powi(2)).sum::<f64>() / n as f64 / 2.0;
            (mean, var)
        };
        let (dark_mean, dark_var) = temporal(0.0, 1);
        assert!((dark_mean - ph.black_dn()).abs() < 0.1, "{dark_mean}");
        let read_e = (dark_var - 1.0 / 12.0).sqrt() / k;
        assert!(
            (read_e - ph.read_noise_e).abs() < 0.05,
            "dark-frame read noise {read_e} e-"
        );
        // A least-squares line through the curve from 5 % to 80 % of the well.
        let points: Vec<(f64, f64)> = [0.05f32, 0.2, 0.4, 0.6, 0.8]
            .iter()
            .zip(10u64..)
            .map(|(&r, seed)| {
                let (m, v) = temporal(r * 1.25, seed * 7);
                (m - dark_mean, v - dark_var)
            })
            .collect();
        let np = points.len() as f64;
        let (sx, sy) = points
            .iter()
            .fold((0.0, 0.0), |(a, b), p| (a + p.0, b + p.1));
        let (sxx, sxy) = points
            .iter()
            .fold((0.0, 0.0), |(a, b), p| (a + p.0 * p.0, b + p.0 * p.1));
        let slope = (np * sxy - sx * sy) / (np * sxx - sx * sx);
        assert!((slope / k - 1.0).abs() < 0.02, "K {slope} vs {k} DN/e-");
    }

    /// Where the signal is bright, far from the well, the read noise still adds its variance
    /// to the shot noise's: with 60 e- of it against 4000 e- of shot noise, each of the two is
    /// near half of what a frame scatters by (the photon transfer curve's intercept cannot
    /// tell, its read noise is a few e-).
    #[test]
    fn the_read_noise_adds_to_the_shot_noise_of_a_bright_pixel() {
        use super::to_digital;
        let ph = Photometry {
            bit_depth: 16,
            read_noise_e: 60.0,
            dark_current_e_per_s: 0.0,
            ..Photometry::default()
        };
        let k = ph.dn_per_e();
        let flat = vec![0.5f32; 200_000];
        let (mean, var) = mean_var(&to_digital(&flat, &ph));
        let want = (4000.0 + 3600.0) * k * k + 1.0 / 12.0;
        assert!(
            (mean - ph.black_dn() - 4000.0 * k).abs() < 0.1 * k * 60.0,
            "{mean}"
        );
        assert!((var / want - 1.0).abs() < 0.03, "{var} vs {want}");
    }

    #[test]
    fn dark_current_adds_its_electrons_and_their_shot_noise() {
        use super::to_digital;
        let ph = Photometry {
            bit_depth: 16,
            exposure_us: 1e6,
            dark_current_e_per_s: 50.0,
            read_noise_e: 0.0,
            ..Photometry::default()
        };
        let k = ph.dn_per_e();
        let (mean, var) = mean_var(&to_digital(&vec![0.0f32; 100_000], &ph));
        // 50 e- in a second: Poisson, so its variance is its mean (in e-).
        let (e_mean, e_var) = ((mean - ph.black_dn()) / k, (var - 1.0 / 12.0) / (k * k));
        assert!((e_mean - 50.0).abs() < 0.2, "{e_mean}");
        assert!((e_var / 50.0 - 1.0).abs() < 0.03, "{e_var}");
        // At a mean of a few electrons the counts are whole electrons (Poisson, not a normal).
        let few = Photometry {
            dark_current_e_per_s: 3.0,
            ..ph
        };
        let counts = to_digital(&vec![0.0f32; 10_000], &few);
        let black = few.black_dn();
        assert!(counts
            .iter()
            .all(|&d| (((d as f64 - black) / k).round() * k + black - d as f64).abs() <= 0.5));
        let zeros = counts
            .iter()
            .filter(|&&d| (d as f64 - black).abs() < 0.5)
            .count();
        // P(0) = e^-3 = 5.0 %.
        assert!((zeros as f64 / 10_000.0 - 0.0498).abs() < 0.01, "{zeros}");
    }
}
