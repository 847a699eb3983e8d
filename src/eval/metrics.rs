//! Disparity error metrics on the pixels with ground truth `> 0` (see the module docs of
//! [`crate::eval`] for the exact definitions and how they relate to the official code).

use crate::bail;
use crate::error::Result;

/// The five metrics. `pe1`..`pe3` are percentages (0..100) of pixels whose absolute error is
/// strictly greater than 1, 2, 3 px; `mae` and `rmse` are in px.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MetricSet {
    pub mae: f64,
    pub pe1: f64,
    pub pe2: f64,
    pub pe3: f64,
    pub rmse: f64,
}

impl MetricSet {
    /// JSON object `{mae, 1pe, 2pe, 3pe, rmse}`.
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "mae": self.mae,
            "1pe": self.pe1,
            "2pe": self.pe2,
            "3pe": self.pe3,
            "rmse": self.rmse,
        })
    }
}

/// Sums over a set of valid pixels, from which the metrics follow. Sums are in f64; errors are
/// `|pred - gt|` computed in f32 (exact for PNG-derived values, which are multiples of 1/256).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ErrorSums {
    pub n_valid: u64,
    pub sum_abs: f64,
    pub sum_sq: f64,
    pub over1: u64,
    pub over2: u64,
    pub over3: u64,
}

impl ErrorSums {
    pub fn add(&mut self, other: &ErrorSums) {
        self.n_valid += other.n_valid;
        self.sum_abs += other.sum_abs;
        self.sum_sq += other.sum_sq;
        self.over1 += other.over1;
        self.over2 += other.over2;
        self.over3 += other.over3;
    }

    /// The metrics of these pixels taken together; `None` when there are none.
    pub fn metrics(&self) -> Option<MetricSet> {
        if self.n_valid == 0 {
            return None;
        }
        let n = self.n_valid as f64;
        Some(MetricSet {
            mae: self.sum_abs / n,
            pe1: 100.0 * self.over1 as f64 / n,
            pe2: 100.0 * self.over2 as f64 / n,
            pe3: 100.0 * self.over3 as f64 / n,
            rmse: (self.sum_sq / n).sqrt(),
        })
    }
}

/// Error sums of one prediction against its ground truth over the pixels with `gt > 0`.
/// `what` names the pair in errors. A non-finite prediction or ground truth at a valid pixel is
/// an error (never a silent NaN); so are buffers of different lengths.
pub fn image_error_sums(pred: &[f32], gt: &[f32], what: &str) -> Result<ErrorSums> {
    if pred.len() != gt.len() {
        bail!(
            "{what}: prediction has {} pixels, ground truth {}",
            pred.len(),
            gt.len()
        );
    }
    let mut s = ErrorSums::default();
    for (i, (&p, &g)) in pred.iter().zip(gt).enumerate() {
        if !(g > 0.0) {
            continue;
        }
        if !g.is_finite() || !p.is_finite() {
            bail!("{what}: non-finite value at pixel {i} (prediction {p}, ground truth {g})");
        }
        let e = (p - g).abs();
        s.n_valid += 1;
        s.sum_abs += e as f64;
        s.sum_sq += (e as f64) * (e as f64);
        s.over1 += (e > 1.0) as u64;
        s.over2 += (e > 2.0) as u64;
        s.over3 += (e > 3.0) as u64;
    }
    Ok(s)
}

/// Both averages over a set of images.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Summary {
    /// Images that had at least one valid pixel.
    pub n_images: usize,
    pub n_valid_pixels: u64,
    /// Mean over images of the per-image metrics (official `average_by='image'`).
    pub mean_over_images: MetricSet,
    /// Metrics of all valid pixels pooled (official `average_by='pixel'`; RMSE = sqrt of the
    /// pooled mean squared error).
    pub mean_over_pixels: MetricSet,
}

impl Summary {
    /// Summarise per-image sums; images with no valid pixel are left out. `None` when no image
    /// has a valid pixel.
    pub fn from_images<'a>(images: impl IntoIterator<Item = &'a ErrorSums>) -> Option<Summary> {
        let mut pooled = ErrorSums::default();
        let mut n_images = 0usize;
        let mut acc = [0.0f64; 5];
        for s in images {
            let Some(m) = s.metrics() else { continue };
            n_images += 1;
            pooled.add(s);
            for (a, v) in acc.iter_mut().zip([m.mae, m.pe1, m.pe2, m.pe3, m.rmse]) {
                *a += v;
            }
        }
        let over_pixels = pooled.metrics()?;
        let k = n_images as f64;
        Some(Summary {
            n_images,
            n_valid_pixels: pooled.n_valid,
            mean_over_images: MetricSet {
                mae: acc[0] / k,
                pe1: acc[1] / k,
                pe2: acc[2] / k,
                pe3: acc[3] / k,
                rmse: acc[4] / k,
            },
            mean_over_pixels: over_pixels,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-12 * b.abs().max(1.0)
    }

    #[test]
    fn one_image_by_hand() {
        // gt 0 = invalid; errors on the 4 valid pixels: 0.5, 1.0, 2.5, 3.25
        let gt = [10.0, 0.0, 20.0, 30.0, 40.0, 0.0];
        let pred = [10.5, 99.0, 19.0, 32.5, 43.25, -7.0];
        let s = image_error_sums(&pred, &gt, "t").unwrap();
        assert_eq!(s.n_valid, 4);
        let m = s.metrics().unwrap();
        assert!(close(m.mae, (0.5 + 1.0 + 2.5 + 3.25) / 4.0));
        assert!(close(m.pe1, 50.0)); // 1.0 is not > 1
        assert!(close(m.pe2, 50.0));
        assert!(close(m.pe3, 25.0));
        let rmse = ((0.25 + 1.0 + 6.25 + 10.5625) / 4.0f64).sqrt();
        assert!(close(m.rmse, rmse));
    }

    #[test]
    fn averaging_modes_differ() {
        // Image A: 2 valid pixels, errors 0 and 4. Image B: 4 valid pixels, errors 0.5 each.
        let a = image_error_sums(&[1.0, 9.0], &[1.0, 5.0], "a").unwrap();
        let b = image_error_sums(&[1.5, 2.5, 3.5, 4.5], &[1.0, 2.0, 3.0, 4.0], "b").unwrap();
        let empty = image_error_sums(&[3.0], &[0.0], "c").unwrap();
        let s = Summary::from_images([&a, &b, &empty]).unwrap();
        assert_eq!((s.n_images, s.n_valid_pixels), (2, 6));
        let i = s.mean_over_images;
        assert!(close(i.mae, (2.0 + 0.5) / 2.0));
        assert!(close(i.pe1, (50.0 + 0.0) / 2.0));
        assert!(close(i.pe3, 25.0));
        assert!(close(i.rmse, (8.0f64.sqrt() + 0.5) / 2.0));
        let p = s.mean_over_pixels;
        assert!(close(p.mae, 6.0 / 6.0));
        assert!(close(p.pe1, 100.0 / 6.0));
        assert!(close(p.rmse, (17.0f64 / 6.0).sqrt()));
        assert!(Summary::from_images([&empty]).is_none());
    }

    #[test]
    fn non_finite_prediction_is_an_error() {
        let e = image_error_sums(&[f32::NAN, 1.0], &[2.0, 1.0], "p.png vs g.png").unwrap_err();
        assert!(
            e.0.contains("p.png vs g.png") && e.0.contains("pixel 0"),
            "{e}"
        );
        // NaN where gt is invalid is ignored.
        assert!(image_error_sums(&[f32::NAN], &[0.0], "x").is_ok());
        assert!(image_error_sums(&[1.0], &[1.0, 2.0], "x").is_err());
    }
}
