//! KITTI calib files: `KEY: v1 v2 ...` lines.

use crate::error::parse_f64;
use crate::{Error, Result};
use geometry::{Calib, Mat34};
use nalgebra::Matrix3;
use std::collections::HashMap;
use std::path::Path;

pub fn read_calib(path: &Path) -> Result<Calib> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::file(path, format!("cannot read calib: {e}")))?;
    parse_calib(&text, path)
}

pub fn parse_calib(text: &str, path: &Path) -> Result<Calib> {
    // key -> (line number, values)
    let mut rows: HashMap<String, (usize, Vec<f64>)> = HashMap::new();
    for (i, line) in text.lines().enumerate() {
        let ln = i + 1;
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let Some((key, rest)) = line.split_once(':') else {
            return Err(Error::line(path, ln, format!("expected 'KEY: values', got '{line}'")));
        };
        let key = key.trim();
        let vals = rest
            .split_whitespace()
            .enumerate()
            .map(|(k, t)| parse_f64(t, &format!("{key} value {}", k + 1), path, ln))
            .collect::<Result<Vec<_>>>()?;
        // A second row of a key would silently replace the first.
        if let Some((first, _)) = rows.insert(key.to_string(), (ln, vals)) {
            return Err(Error::line(path, ln, format!("{key} appears twice (first on line {first})")));
        }
    }
    let get = |key: &str, n: usize, required: bool| -> Result<Option<Vec<f64>>> {
        // Old KITTI files name R0_rect "R_rect" and Tr_velo_to_cam "Tr_velo_cam".
        let alias = match key {
            "R0_rect" => "R_rect",
            "Tr_velo_to_cam" => "Tr_velo_cam",
            "Tr_imu_to_velo" => "Tr_imu_velo",
            _ => key,
        };
        match rows.get(key).or_else(|| rows.get(alias)) {
            None if required => Err(Error::file(path, format!("missing {key}"))),
            None => Ok(None),
            Some((ln, v)) if v.len() != n => {
                Err(Error::line(path, *ln, format!("{key} has {} values, expected {n}", v.len())))
            }
            Some((_, v)) => Ok(Some(v.clone())),
        }
    };
    let m34 = |v: Vec<f64>| Mat34::from_row_slice(&v);
    let mut p = [Mat34::zeros(); 4];
    for (k, pk) in p.iter_mut().enumerate() {
        *pk = m34(get(&format!("P{k}"), 12, true)?.unwrap_or_default());
    }
    let r0 = Matrix3::from_row_slice(&get("R0_rect", 9, true)?.unwrap_or_default());
    let tr = m34(get("Tr_velo_to_cam", 12, true)?.unwrap_or_default());
    let imu = get("Tr_imu_to_velo", 12, false)?.map(m34);
    let calib =
        Calib::new(p, r0, tr, imu).ok_or_else(|| Error::file(path, "R0_rect * Tr_velo_to_cam is not invertible"))?;
    // Finite values can still overflow in the products (1e300) or give an inverse that is not
    // finite (a nearly singular R0_rect * Tr_velo_to_cam): every later projection would be NaN.
    use geometry::View;
    use nalgebra::Vector3;
    let inverse_cols = [Vector3::x(), Vector3::y(), Vector3::z()].map(|e| calib.rect_dir_to_lidar(e));
    let finite = calib.lidar_to_rect_matrix().iter().all(|v| v.is_finite())
        && [View::Left, View::Right].iter().all(|&v| calib.lidar_to_image(v).iter().all(|x| x.is_finite()))
        && calib.rect_to_lidar(Vector3::zeros()).iter().all(|v| v.is_finite())
        && inverse_cols.iter().all(|c| c.iter().all(|v| v.is_finite()));
    if !finite {
        return Err(Error::file(path, "the transforms overflow (values too large, or R0_rect * Tr_velo_to_cam nearly singular)"));
    }
    Ok(calib)
}
