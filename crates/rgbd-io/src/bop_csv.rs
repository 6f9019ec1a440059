//! The BOP challenge results CSV: `scene_id,im_id,obj_id,score,R,t,time`.
//!
//! `R` is the model→camera rotation as 9 row-major numbers separated by spaces,
//! `t` the translation in **millimetres** (3 numbers, spaces), `time` the run time
//! in seconds of the whole image (−1 when unknown). Inside, poses are in metres.

use std::path::Path;

use dks_geom::Pose;
use nalgebra::{Matrix3, Vector3};

use crate::json::rotation;
use crate::{atomic_write, read_bytes, IoError, Result};

/// The header line of a BOP results file.
pub const BOP_CSV_HEADER: &str = "scene_id,im_id,obj_id,score,R,t,time";

/// One estimate of a BOP results file.
#[derive(Debug, Clone, PartialEq)]
pub struct BopResult {
    pub scene_id: u32,
    pub im_id: u32,
    pub obj_id: u32,
    /// Confidence (higher is better).
    pub score: f64,
    /// Model→camera pose, metres.
    pub pose: Pose,
    /// Seconds spent on the image (−1 when unknown).
    pub time_s: f64,
}

fn fmt_num(v: f64) -> String {
    // `{:?}` prints the shortest text that parses back to the same f64.
    format!("{v:?}")
}

/// Parses the `k`-th field of `line` as a number list of `n` finite values.
fn nums(path: &Path, ln: usize, name: &str, s: &str, n: usize) -> Result<Vec<f64>> {
    let vals: Vec<&str> = s.split_whitespace().collect();
    if vals.len() != n {
        return Err(IoError::parse(
            path,
            format!("line {ln}: {name} has {} numbers, expected {n}", vals.len()),
        ));
    }
    vals.iter()
        .map(|v| match v.parse::<f64>() {
            Ok(x) if x.is_finite() => Ok(x),
            _ => Err(IoError::parse(
                path,
                format!("line {ln}: {name} value \"{v}\" is not a finite number"),
            )),
        })
        .collect()
}

fn id(path: &Path, ln: usize, name: &str, s: &str) -> Result<u32> {
    s.trim().parse::<u32>().map_err(|_| {
        IoError::parse(
            path,
            format!("line {ln}: {name} \"{}\" is not a non-negative integer", s.trim()),
        )
    })
}

/// Reads a BOP results CSV. The header line is required; blank lines are skipped.
/// Rotations are checked and re-orthonormalised; `t` is converted mm → m.
pub fn read_results_csv(path: &Path) -> Result<Vec<BopResult>> {
    let bytes = read_bytes(path)?;
    let text = std::str::from_utf8(&bytes)
        .map_err(|_| IoError::parse(path, "results CSV is not valid UTF-8 text"))?;
    parse_results_csv(path, text)
}

/// [`read_results_csv`] on text already in memory (`path` names it in errors).
pub fn parse_results_csv(path: &Path, text: &str) -> Result<Vec<BopResult>> {
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
    match lines.next() {
        Some((_, h)) if h.trim().replace(' ', "") == BOP_CSV_HEADER => {}
        Some((_, h)) => {
            return Err(IoError::parse(
                path,
                format!("line 1: header is \"{}\", expected \"{BOP_CSV_HEADER}\"", h.trim()),
            ))
        }
        None => return Err(IoError::parse(path, "empty results CSV (no header line)")),
    }
    let mut out = Vec::new();
    for (i, line) in lines {
        let ln = i + 1;
        let f: Vec<&str> = line.trim().split(',').collect();
        if f.len() != 7 {
            return Err(IoError::parse(
                path,
                format!("line {ln}: {} comma-separated fields, expected 7", f.len()),
            ));
        }
        let scene_id = id(path, ln, "scene_id", f[0])?;
        let im_id = id(path, ln, "im_id", f[1])?;
        let obj_id = id(path, ln, "obj_id", f[2])?;
        let score = nums(path, ln, "score", f[3], 1)?[0];
        let r = nums(path, ln, "R", f[4], 9)?;
        let t = nums(path, ln, "t", f[5], 3)?;
        let time_s = nums(path, ln, "time", f[6], 1)?[0];
        let raw = Matrix3::from_row_slice(&r);
        let r = rotation(path, &r, &format!("line {ln}: "), "R")?;
        // A rotation already exact to rounding is kept bit for bit, so that
        // read → write → read is the identity on files this crate wrote.
        let exact = (raw.transpose() * raw - Matrix3::identity()).abs().max() < 1e-12
            && (raw.determinant() - 1.0).abs() < 1e-12;
        let r = if exact { raw } else { r };
        let t = Vector3::new(t[0], t[1], t[2]) / 1000.0;
        out.push(BopResult { scene_id, im_id, obj_id, score, pose: Pose::new(r, t), time_s });
    }
    Ok(out)
}

/// Formats results as a BOP CSV (header and one line per result; numbers with
/// round-trip precision, `t` in mm). Refuses non-finite values and non-rotations.
pub fn format_results_csv(path: &Path, results: &[BopResult]) -> Result<String> {
    let mut s = String::with_capacity(64 + results.len() * 160);
    s.push_str(BOP_CSV_HEADER);
    s.push('\n');
    for (i, r) in results.iter().enumerate() {
        if !r.pose.is_valid(1e-3) || !r.score.is_finite() || !r.time_s.is_finite() {
            return Err(IoError::invalid(
                path,
                format!(
                    "result {i} (scene {}, image {}, obj {}): refusing to write a non-finite \
                     score/time or a pose that is not a rotation",
                    r.scene_id, r.im_id, r.obj_id
                ),
            ));
        }
        let m: &Matrix3<f64> = &r.pose.r;
        let rs: Vec<String> = (0..3)
            .flat_map(|a| (0..3).map(move |b| (a, b)))
            .map(|(a, b)| fmt_num(m[(a, b)]))
            .collect();
        let ts: Vec<String> = r.pose.t.iter().map(|v| fmt_num(v * 1000.0)).collect();
        s.push_str(&format!(
            "{},{},{},{},{},{},{}\n",
            r.scene_id,
            r.im_id,
            r.obj_id,
            fmt_num(r.score),
            rs.join(" "),
            ts.join(" "),
            fmt_num(r.time_s)
        ));
    }
    Ok(s)
}

/// Writes a BOP results CSV atomically (see [`format_results_csv`]).
pub fn write_results_csv(path: &Path, results: &[BopResult]) -> Result<()> {
    let s = format_results_csv(path, results)?;
    atomic_write(path, s.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        /// Any rotation and translation survive format → parse (t through mm).
        #[test]
        fn random_poses_round_trip(
            ax in -3.2f64..3.2, ay in -1.6f64..1.6, az in -3.2f64..3.2,
            tx in -2.0f64..2.0, ty in -2.0f64..2.0, tz in 0.05f64..5.0,
            score in -1e6f64..1e6, ids in (0u32..1000, 0u32..100_000, 1u32..100),
        ) {
            let q = nalgebra::UnitQuaternion::from_euler_angles(ax, ay, az);
            let pose = Pose::from_quat(&q, Vector3::new(tx, ty, tz));
            let r = BopResult { scene_id: ids.0, im_id: ids.1, obj_id: ids.2, score, pose, time_s: -1.0 };
            let p = Path::new("p.csv");
            let back = parse_results_csv(p, &format_results_csv(p, std::slice::from_ref(&r)).unwrap()).unwrap();
            prop_assert_eq!(back.len(), 1);
            let b = &back[0];
            prop_assert_eq!((b.scene_id, b.im_id, b.obj_id, b.score), (r.scene_id, r.im_id, r.obj_id, r.score));
            prop_assert!((b.pose.r - r.pose.r).abs().max() < 1e-14);
            prop_assert!((b.pose.t - r.pose.t).abs().max() < 1e-15);
        }
    }

    #[test]
    fn header_and_units() {
        let p = Path::new("r.csv");
        let txt = "scene_id,im_id,obj_id,score,R,t,time\n\
                   2,3,5,0.9,1 0 0 0 1 0 0 0 1,10 -20 800,-1\n";
        let r = parse_results_csv(p, txt).unwrap();
        assert_eq!(r.len(), 1);
        assert_eq!((r[0].scene_id, r[0].im_id, r[0].obj_id), (2, 3, 5));
        assert!((r[0].pose.t.z - 0.8).abs() < 1e-15 && (r[0].pose.t.y + 0.02).abs() < 1e-15);
        assert_eq!(r[0].time_s, -1.0);
        let s = format_results_csv(p, &r).unwrap();
        assert!(
            s.starts_with("scene_id,im_id,obj_id,score,R,t,time\n2,3,5,0.9,1.0 0.0 0.0"),
            "{s}"
        );
        assert!(s.contains(",-1.0\n"), "{s}");
        assert_eq!(parse_results_csv(p, &s).unwrap(), r);
    }
}
