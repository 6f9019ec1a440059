//! FFB6D / PVN3D per-object text files: `<obj>_8_kps.txt`, `<obj>_corners.txt`,
//! `farthest*.txt` (rows of `x y z`, metres, model frame). `radius.txt` is read by
//! [`crate::ycb::read_radius_txt`].

use std::path::Path;

use crate::{atomic_write, read_bytes, IoError, Result};

/// Reads rows of `x y z` (metres, model frame), whitespace separated; blank lines
/// and lines starting with `#` are skipped. Every row must hold 3 finite numbers.
pub fn read_keypoints_txt(path: &Path) -> Result<Vec<[f64; 3]>> {
    let bytes = read_bytes(path)?;
    let text = std::str::from_utf8(&bytes)
        .map_err(|_| IoError::parse(path, "keypoint file is not valid UTF-8 text"))?;
    let mut out = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let vals: Vec<&str> = line.split_whitespace().collect();
        if vals.len() != 3 {
            return Err(IoError::parse(
                path,
                format!("line {}: has {} values, expected 3 (x y z)", ln + 1, vals.len()),
            ));
        }
        let mut p = [0.0; 3];
        for (k, s) in vals.iter().enumerate() {
            p[k] = match s.parse::<f64>() {
                Ok(v) if v.is_finite() => v,
                _ => {
                    return Err(IoError::parse(
                        path,
                        format!("line {}: \"{s}\" is not a finite number", ln + 1),
                    ))
                }
            };
        }
        out.push(p);
    }
    if out.is_empty() {
        return Err(IoError::invalid(path, "keypoint file holds no points (empty)"));
    }
    Ok(out)
}

fn read_exact(path: &Path, n: usize, what: &str) -> Result<Vec<[f64; 3]>> {
    let p = read_keypoints_txt(path)?;
    if p.len() != n {
        return Err(IoError::invalid(
            path,
            format!("{what} file has {} points, expected {n}", p.len()),
        ));
    }
    Ok(p)
}

/// Reads `<obj>_corners.txt`: exactly the 8 corners of the model bounding box.
pub fn read_corners_txt(path: &Path) -> Result<Vec<[f64; 3]>> {
    read_exact(path, 8, "corners")
}

/// Reads `<obj>_8_kps.txt`: exactly 8 keypoints.
pub fn read_kps8_txt(path: &Path) -> Result<Vec<[f64; 3]>> {
    read_exact(path, 8, "8-keypoint")
}

/// Reads PVN3D's `farthest.txt` (8 points) or `farthestN.txt` (N points, the number
/// taken from the file name) of FPS keypoints.
pub fn read_farthest_txt(path: &Path) -> Result<Vec<[f64; 3]>> {
    let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
    let digits: String = stem
        .trim_start_matches(|c: char| !c.is_ascii_digit())
        .chars()
        .take_while(char::is_ascii_digit)
        .collect();
    match digits.parse::<usize>() {
        Ok(n) if n > 0 => read_exact(path, n, "farthest-point"),
        _ if stem == "farthest" => read_exact(path, 8, "farthest-point"),
        _ => read_keypoints_txt(path),
    }
}

/// Writes rows of `x y z` (metres) with full (round-trip) precision, atomically.
pub fn write_keypoints_txt(path: &Path, kps: &[[f64; 3]]) -> Result<()> {
    let mut s = String::new();
    for p in kps {
        if !p.iter().all(|v| v.is_finite()) {
            return Err(IoError::invalid(path, "refusing to write a non-finite keypoint"));
        }
        s.push_str(&format!("{:?} {:?} {:?}\n", p[0], p[1], p[2]));
    }
    atomic_write(path, s.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn comments_blank_lines_and_tabs() {
        let d = std::env::temp_dir().join(format!("rgbd-io-kps-unit-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let p = d.join("k.txt");
        std::fs::write(&p, "# header\n\n1e-3\t2 -3.5\n  4 5 6  \n").unwrap();
        assert_eq!(read_keypoints_txt(&p).unwrap(), vec![[1e-3, 2.0, -3.5], [4.0, 5.0, 6.0]]);
        assert!(write_keypoints_txt(&p, &[[f64::NAN, 0.0, 0.0]]).is_err());
        std::fs::remove_file(&p).unwrap();
    }
}
