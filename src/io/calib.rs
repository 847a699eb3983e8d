//! DSEC `cam_to_cam.yaml`: intrinsics of the raw and rectified cameras, the rectifying
//! rotations, the inter-camera transforms and the disparity-to-depth matrices (Q).
//!
//! Parsed with `yaml-rust2`; every key the pipeline uses is required and checked for shape
//! (`camera_matrix` = `[fx, fy, cx, cy]`, `resolution` = `[w, h]`, 3x3 `R_rect*`, 4x4 `T_*`
//! and `cams_*`). Camera roles: cam0/camRect0 left event camera, cam1/camRect1 left frame
//! camera, cam2/camRect2 right frame camera, cam3/camRect3 right event camera.

use crate::bail;
use crate::error::{Context, Result};
use std::path::Path;
use yaml_rust2::{Yaml, YamlLoader};

pub type Mat3 = [[f64; 3]; 3];
pub type Mat4 = [[f64; 4]; 4];

/// Pinhole intrinsics `[fx, fy, cx, cy]` and resolution.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
}

impl Intrinsics {
    /// `K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`.
    pub fn k(&self) -> Mat3 {
        [
            [self.fx, 0.0, self.cx],
            [0.0, self.fy, self.cy],
            [0.0, 0.0, 1.0],
        ]
    }
}

/// The parts of `cam_to_cam.yaml` the pipeline uses.
#[derive(Clone, Debug, PartialEq)]
pub struct Calibration {
    /// camRect0..3.
    pub cam_rect: [Intrinsics; 4],
    /// R_rect0..3.
    pub r_rect: [Mat3; 4],
    pub t_10: Mat4,
    pub t_21: Option<Mat4>,
    pub t_32: Option<Mat4>,
    /// disparity_to_depth.cams_03 (event pair) and cams_12 (frame pair).
    pub q_03: Mat4,
    pub q_12: Option<Mat4>,
}

fn get<'a>(y: &'a Yaml, path: &[&str], name: &str) -> Result<&'a Yaml> {
    let mut cur = y;
    for (i, k) in path.iter().enumerate() {
        cur = &cur[*k];
        if cur.is_badvalue() {
            bail!("{name}: key {} is missing", path[..=i].join("."));
        }
    }
    Ok(cur)
}

fn num(v: &Yaml) -> Option<f64> {
    match v {
        Yaml::Real(_) => v.as_f64(),
        Yaml::Integer(i) => Some(*i as f64),
        _ => None,
    }
}

fn vector(y: &Yaml, path: &[&str], n: usize, name: &str) -> Result<Vec<f64>> {
    let v = get(y, path, name)?;
    let key = path.join(".");
    let arr = v
        .as_vec()
        .with_context(|| format!("{name}: {key} is not a list"))?;
    if arr.len() != n {
        bail!("{name}: {key} has {} values, expected {n}", arr.len());
    }
    arr.iter()
        .map(|e| num(e).with_context(|| format!("{name}: {key} holds a non-number ({e:?})")))
        .collect()
}

fn matrix<const N: usize>(y: &Yaml, path: &[&str], name: &str) -> Result<[[f64; N]; N]> {
    let v = get(y, path, name)?;
    let key = path.join(".");
    let rows = v
        .as_vec()
        .with_context(|| format!("{name}: {key} is not a list of rows"))?;
    if rows.len() != N {
        bail!(
            "{name}: {key} has {} rows, expected a {N}x{N} matrix",
            rows.len()
        );
    }
    let mut m = [[0.0; N]; N];
    for (i, r) in rows.iter().enumerate() {
        let r = r
            .as_vec()
            .with_context(|| format!("{name}: {key} row {i} is not a list"))?;
        if r.len() != N {
            bail!("{name}: {key} row {i} has {} values, expected {N}", r.len());
        }
        for (j, e) in r.iter().enumerate() {
            m[i][j] = num(e).with_context(|| format!("{name}: {key}[{i}][{j}] is not a number"))?;
        }
    }
    Ok(m)
}

fn intrinsics(y: &Yaml, cam: &str, name: &str) -> Result<Intrinsics> {
    let k = vector(y, &["intrinsics", cam, "camera_matrix"], 4, name)?;
    let r = vector(y, &["intrinsics", cam, "resolution"], 2, name)?;
    if r.iter()
        .any(|&v| v < 1.0 || v.fract() != 0.0 || v > 65536.0)
    {
        bail!("{name}: intrinsics.{cam}.resolution {r:?} is not a positive integer size");
    }
    if k[0] == 0.0 || k[1] == 0.0 {
        bail!("{name}: intrinsics.{cam}.camera_matrix has a zero focal length");
    }
    Ok(Intrinsics {
        fx: k[0],
        fy: k[1],
        cx: k[2],
        cy: k[3],
        width: r[0] as u32,
        height: r[1] as u32,
    })
}

/// Parse `cam_to_cam.yaml` text (`name` is used in messages).
pub fn parse_cam_to_cam(text: &str, name: &str) -> Result<Calibration> {
    let docs =
        YamlLoader::load_from_str(text).map_err(|e| crate::err!("{name}: not valid YAML: {e}"))?;
    let y = docs
        .first()
        .with_context(|| format!("{name}: empty YAML file"))?;
    let opt4 = |path: &[&str]| -> Result<Option<Mat4>> {
        if get(y, path, name).is_err() {
            return Ok(None);
        }
        matrix::<4>(y, path, name).map(Some)
    };
    Ok(Calibration {
        cam_rect: [
            intrinsics(y, "camRect0", name)?,
            intrinsics(y, "camRect1", name)?,
            intrinsics(y, "camRect2", name)?,
            intrinsics(y, "camRect3", name)?,
        ],
        r_rect: [
            matrix::<3>(y, &["extrinsics", "R_rect0"], name)?,
            matrix::<3>(y, &["extrinsics", "R_rect1"], name)?,
            matrix::<3>(y, &["extrinsics", "R_rect2"], name)?,
            matrix::<3>(y, &["extrinsics", "R_rect3"], name)?,
        ],
        t_10: matrix::<4>(y, &["extrinsics", "T_10"], name)?,
        t_21: opt4(&["extrinsics", "T_21"])?,
        t_32: opt4(&["extrinsics", "T_32"])?,
        q_03: matrix::<4>(y, &["disparity_to_depth", "cams_03"], name)?,
        q_12: opt4(&["disparity_to_depth", "cams_12"])?,
    })
}

/// Load a DSEC `cam_to_cam.yaml`.
pub fn load_cam_to_cam(path: &Path) -> Result<Calibration> {
    let name = path.display().to_string();
    let text = std::fs::read_to_string(path).with_context(|| format!("{name}: cannot read"))?;
    parse_cam_to_cam(&text, &name)
}

/// `a · b` with plain sequential sums (k = 0, 1, 2).
pub fn matmul3(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut c = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            let mut s = 0.0;
            for k in 0..3 {
                s += a[i][k] * b[k][j];
            }
            c[i][j] = s;
        }
    }
    c
}

/// Inverse by LU with partial pivoting (LAPACK `getrf`/`getrs` order of operations).
pub fn inv3(a: &Mat3) -> Result<Mat3> {
    let mut lu = *a;
    let mut piv = [0usize, 1, 2];
    for k in 0..3 {
        let p = (k..3)
            .max_by(|&i, &j| lu[i][k].abs().total_cmp(&lu[j][k].abs()))
            .unwrap_or(k);
        if lu[p][k] == 0.0 {
            bail!("singular 3x3 matrix");
        }
        lu.swap(k, p);
        piv.swap(k, p);
        for i in k + 1..3 {
            lu[i][k] /= lu[k][k];
            for j in k + 1..3 {
                lu[i][j] -= lu[i][k] * lu[k][j];
            }
        }
    }
    let mut inv = [[0.0; 3]; 3];
    for col in 0..3 {
        // Permuted identity column.
        let mut x = [0.0; 3];
        for i in 0..3 {
            x[i] = if piv[i] == col { 1.0 } else { 0.0 };
        }
        for i in 0..3 {
            for j in 0..i {
                x[i] -= lu[i][j] * x[j];
            }
        }
        for i in (0..3).rev() {
            for j in i + 1..3 {
                x[i] -= lu[i][j] * x[j];
            }
            x[i] /= lu[i][i];
        }
        for i in 0..3 {
            inv[i][col] = x[i];
        }
    }
    Ok(inv)
}

impl Calibration {
    /// Rotation-only homography from camRect0 (left event camera) pixels to camRect1 (left
    /// frame camera) pixels, as the official `image/dataset.py`:
    /// `K_rect1 · R_rect1 · T_10[:3,:3] · inv(R_rect0) · inv(K_rect0)` (float64).
    pub fn h_left(&self) -> Result<Mat3> {
        let r10 = [
            [self.t_10[0][0], self.t_10[0][1], self.t_10[0][2]],
            [self.t_10[1][0], self.t_10[1][1], self.t_10[1][2]],
            [self.t_10[2][0], self.t_10[2][1], self.t_10[2][2]],
        ];
        let m1 = matmul3(&self.cam_rect[1].k(), &self.r_rect[1]);
        let m2 = matmul3(&m1, &r10);
        let m3 = matmul3(&m2, &inv3(&self.r_rect[0]).context("R_rect0 is singular")?);
        Ok(matmul3(
            &m3,
            &inv3(&self.cam_rect[0].k()).context("K_rect0 is singular")?,
        ))
    }

    /// Q matrix of the event pair (camRect0/camRect3): `[x, y, d, 1] -> [X, Y, Z, W]`.
    pub fn q_03(&self) -> Mat4 {
        self.q_03
    }

    /// Intrinsics of camRect0, the view disparity and depth are expressed in.
    pub fn cam_rect0(&self) -> Intrinsics {
        self.cam_rect[0]
    }

    /// Baseline of the event pair from Q (`Q[3][2] = 1/baseline`), metres.
    pub fn event_baseline(&self) -> Option<f64> {
        let b = self.q_03[3][2];
        (b != 0.0).then(|| 1.0 / b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_and_malformed_keys_are_named() {
        let e = parse_cam_to_cam("intrinsics: {}\n", "c.yaml").unwrap_err();
        assert!(e.0.contains("intrinsics.camRect0"), "{e}");
        let e = parse_cam_to_cam("a: [1, 2\n", "c.yaml").unwrap_err();
        assert!(e.0.contains("not valid YAML"), "{e}");
    }

    #[test]
    fn inverse_is_inverse() {
        let a = [[2.0, 1.0, 0.5], [0.1, 3.0, -1.0], [0.3, 0.2, 1.5]];
        let i = inv3(&a).unwrap();
        let p = matmul3(&a, &i);
        for r in 0..3 {
            for c in 0..3 {
                assert!((p[r][c] - if r == c { 1.0 } else { 0.0 }).abs() < 1e-14);
            }
        }
        assert!(inv3(&[[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 0.0, 1.0]]).is_err());
    }
}
