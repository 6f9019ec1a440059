//! Dynamic keypoint selection (DKS) of DKS-Net.
//!
//! The network's per-point feature map (N points × C channels) is reduced to a set of
//! "dynamic keypoints": every channel votes for the point where it is largest, and the
//! points with the most votes are selected. During training, the selected foreground
//! points get a larger loss weight ([`loss_weights`]). No I/O.

use serde::{Deserialize, Serialize};

/// Parameters of dynamic keypoint selection and of its loss weight map.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DksConfig {
    /// Number of points to select (paper: 25).
    pub k: usize,
    /// Loss weight of selected foreground points (paper: 2.0).
    pub w_selected: f32,
    /// Loss weight of background points, selected or not (paper: 0.0).
    pub w_background: f32,
    /// Loss weight of the other foreground points (paper: 1.0).
    pub w_foreground: f32,
}

impl Default for DksConfig {
    fn default() -> Self {
        DksConfig { k: 25, w_selected: 2.0, w_background: 0.0, w_foreground: 1.0 }
    }
}

/// Input errors of [`select_keypoints`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum DksError {
    /// `features.len()` is not `n_points · n_channels`.
    #[error("features hold {got} values, expected {n_points} points × {n_channels} channels")]
    FeatureLength { got: usize, n_points: usize, n_channels: usize },
    /// `candidates.len()` is not `n_points`.
    #[error("candidate mask has {got} entries, expected {expected} (one per point)")]
    CandidateLength { got: usize, expected: usize },
}

fn check_inputs(
    features: &[f32],
    n_points: usize,
    n_channels: usize,
    candidates: Option<&[bool]>,
) -> Result<(), DksError> {
    if n_points.checked_mul(n_channels) != Some(features.len()) {
        return Err(DksError::FeatureLength { got: features.len(), n_points, n_channels });
    }
    if let Some(c) = candidates {
        if c.len() != n_points {
            return Err(DksError::CandidateLength { got: c.len(), expected: n_points });
        }
    }
    Ok(())
}

/// The winning point of every channel: `out[c]` is the candidate point `p` maximising
/// `features[p·n_channels + c]` (point-major N×C layout). Ties go to the smallest point
/// index and NaN never wins; `None` when a channel has no candidate with a non-NaN
/// value. `candidates` (length N) restricts the points; `None` means all points.
pub fn channel_winners(
    features: &[f32],
    n_points: usize,
    n_channels: usize,
    candidates: Option<&[bool]>,
) -> Result<Vec<Option<usize>>, DksError> {
    check_inputs(features, n_points, n_channels, candidates)?;
    let mut best: Vec<Option<(usize, f32)>> = vec![None; n_channels];
    if n_channels == 0 {
        return Ok(Vec::new());
    }
    // Point-major scan: one contiguous row per point, cache friendly.
    for (p, row) in features.chunks_exact(n_channels).enumerate() {
        if candidates.is_some_and(|c| !c[p]) {
            continue;
        }
        for (b, &v) in best.iter_mut().zip(row) {
            if v.is_nan() {
                continue;
            }
            // Strict `>`: an equal later value never replaces the earlier point.
            if b.is_none_or(|(_, bv)| v > bv) {
                *b = Some((p, v));
            }
        }
    }
    Ok(best.into_iter().map(|b| b.map(|(p, _)| p)).collect())
}

/// Dynamic keypoint selection.
///
/// `features` is point-major N×C (`features[p·n_channels + c]`). Each channel votes for
/// its argmax over the candidate points (see [`channel_winners`]: ties → smallest index,
/// NaN never wins). Returns the (at most `k`) points with at least one vote, ordered by
/// descending vote count, ties by ascending point index; hence at most `min(k, C)`
/// distinct indices, all candidates. Empty when no point is a candidate, `k = 0` or
/// `C = 0`.
///
/// Errors when `features.len() != n_points·n_channels` or
/// `candidates.len() != n_points`.
pub fn select_keypoints(
    features: &[f32],
    n_points: usize,
    n_channels: usize,
    candidates: Option<&[bool]>,
    k: usize,
) -> Result<Vec<usize>, DksError> {
    let winners = channel_winners(features, n_points, n_channels, candidates)?;
    let mut wins: Vec<(usize, usize)> = Vec::new(); // (point, count)
    let mut sorted: Vec<usize> = winners.into_iter().flatten().collect();
    sorted.sort_unstable();
    for p in sorted {
        match wins.last_mut() {
            Some((q, n)) if *q == p => *n += 1,
            _ => wins.push((p, 1)),
        }
    }
    wins.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
    Ok(wins.into_iter().take(k).map(|(p, _)| p).collect())
}

/// Per-point loss weights (length `n_points`): background points get
/// `cfg.w_background` (even when selected), selected foreground points
/// `cfg.w_selected`, other foreground points `cfg.w_foreground`.
///
/// `foreground[p]` marks point `p` as foreground; points beyond `foreground.len()` count
/// as background. Selected indices `≥ n_points` are ignored.
pub fn loss_weights(
    n_points: usize,
    selected: &[usize],
    foreground: &[bool],
    cfg: &DksConfig,
) -> Vec<f32> {
    let mut w: Vec<f32> = (0..n_points)
        .map(|p| {
            if foreground.get(p).copied().unwrap_or(false) {
                cfg.w_foreground
            } else {
                cfg.w_background
            }
        })
        .collect();
    for &p in selected {
        if p < n_points && foreground.get(p).copied().unwrap_or(false) {
            w[p] = cfg.w_selected;
        }
    }
    w
}

/// The FPS8 baseline of the paper's Table 4: for each target keypoint (camera frame, m)
/// of a group (an object instance), the point of that group nearest to it.
///
/// `points` are the N sampled points (camera frame, m), `group[p]` the instance of point
/// `p` (`None` = background), `targets` pairs of (instance, keypoint position). A target
/// whose instance owns no point selects nothing. Ties go to the lower point index. The
/// result holds each selected point once, in target order; use it with
/// [`loss_weights`] like DKS's selection.
pub fn nearest_points(
    points: &[[f32; 3]],
    group: &[Option<usize>],
    targets: &[(usize, [f32; 3])],
) -> Vec<usize> {
    let mut out: Vec<usize> = Vec::with_capacity(targets.len());
    for &(g, t) in targets {
        let mut best: Option<(f32, usize)> = None;
        for (p, (x, gp)) in points.iter().zip(group).enumerate() {
            if *gp != Some(g) {
                continue;
            }
            let d = (0..3).map(|i| (x[i] - t[i]) * (x[i] - t[i])).sum::<f32>();
            if best.is_none_or(|(bd, _)| d < bd) {
                best = Some((d, p));
            }
        }
        if let Some((_, p)) = best {
            if !out.contains(&p) {
                out.push(p);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn nearest_points_per_instance() {
        let pts = [[0.0, 0.0, 1.0], [0.1, 0.0, 1.0], [0.2, 0.0, 1.0], [0.3, 0.0, 1.0]];
        let group = [Some(0), Some(0), Some(1), None];
        // Keypoint of instance 0 near point 2 (instance 1) must pick point 1, not 2;
        // the instance-1 keypoint near background point 3 picks point 2; a keypoint
        // of instance 5 (no points) picks nothing; duplicates are kept once.
        let targets =
            [(0, [0.19, 0.0, 1.0]), (1, [0.31, 0.0, 1.0]), (5, [0.0; 3]), (0, [0.12, 0.0, 1.0])];
        assert_eq!(nearest_points(&pts, &group, &targets), vec![1, 2]);
        let fg = [true, true, true, false];
        let w =
            loss_weights(4, &nearest_points(&pts, &group, &targets), &fg, &DksConfig::default());
        assert_eq!(w, vec![1.0, 2.0, 2.0, 0.0]);
    }

    #[test]
    fn hand_made_winners() {
        // 4 points × 5 channels, point-major.
        #[rustfmt::skip]
        let f = [
            0.0, 9.0, 0.0, 0.0, 1.0, // p0 wins c1
            5.0, 0.0, 0.0, 7.0, 0.0, // p1 wins c0, c3
            1.0, 1.0, 3.0, 1.0, 0.0, // p2 wins c2
            0.0, 0.0, 0.0, 2.0, 4.0, // p3 wins c4
        ];
        assert_eq!(
            channel_winners(&f, 4, 5, None).unwrap(),
            vec![Some(1), Some(0), Some(2), Some(1), Some(3)]
        );
        assert_eq!(select_keypoints(&f, 4, 5, None, 10).unwrap(), vec![1, 0, 2, 3]);
        assert_eq!(select_keypoints(&f, 4, 5, None, 2).unwrap(), vec![1, 0]);
        assert!(select_keypoints(&f, 4, 5, None, 0).unwrap().is_empty());
        // Without p1, c0 goes to p2 and c3 to p3.
        let cand = [true, false, true, true];
        assert_eq!(select_keypoints(&f, 4, 5, Some(&cand), 10).unwrap(), vec![2, 3, 0]);
        assert!(select_keypoints(&f, 4, 5, Some(&[false; 4]), 10).unwrap().is_empty());
    }

    #[test]
    fn tie_and_nan_rules() {
        // Channel 0: p1 and p2 tie at 3 → p1. Channel 1: p0 is NaN, p2 wins with -1.
        #[rustfmt::skip]
        let f = [
            1.0, f32::NAN,
            3.0, -2.0,
            3.0, -1.0,
        ];
        assert_eq!(channel_winners(&f, 3, 2, None).unwrap(), vec![Some(1), Some(2)]);
        // One win each → ascending index.
        assert_eq!(select_keypoints(&f, 3, 2, None, 5).unwrap(), vec![1, 2]);
        // All-NaN channel has no winner.
        let g = [f32::NAN, 1.0, f32::NAN, 0.0];
        assert_eq!(channel_winners(&g, 2, 2, None).unwrap(), vec![None, Some(0)]);
        assert_eq!(select_keypoints(&g, 2, 2, None, 5).unwrap(), vec![0]);
        // -inf still beats nothing.
        assert_eq!(channel_winners(&[f32::NEG_INFINITY], 1, 1, None).unwrap(), vec![Some(0)]);
    }

    #[test]
    fn count_ties_break_by_index() {
        // c0→p2, c1→p0, c2→p1, c3→p2, c4→p0: p0 and p2 have two votes, p1 one.
        #[rustfmt::skip]
        let f = [
            0.0, 5.0, 0.0, 0.0, 5.0,
            0.0, 0.0, 5.0, 0.0, 0.0,
            5.0, 0.0, 0.0, 5.0, 0.0,
        ];
        assert_eq!(select_keypoints(&f, 3, 5, None, 3).unwrap(), vec![0, 2, 1]);
        assert_eq!(select_keypoints(&f, 3, 5, None, 1).unwrap(), vec![0]);
    }

    #[test]
    fn length_errors() {
        assert_eq!(
            select_keypoints(&[0.0; 5], 2, 3, None, 1),
            Err(DksError::FeatureLength { got: 5, n_points: 2, n_channels: 3 })
        );
        assert_eq!(
            select_keypoints(&[0.0; 6], 2, 3, Some(&[true]), 1),
            Err(DksError::CandidateLength { got: 1, expected: 2 })
        );
        assert!(select_keypoints(&[], usize::MAX, 2, None, 1).is_err());
        assert!(select_keypoints(&[], 0, 4, None, 3).unwrap().is_empty());
    }

    #[test]
    fn weights_follow_the_2_0_1_rule() {
        let cfg = DksConfig::default();
        let fg = [true, true, false, true, false];
        let w = loss_weights(6, &[1, 2, 9], &fg, &cfg);
        assert_eq!(w, vec![1.0, 2.0, 0.0, 1.0, 0.0, 0.0]);
        let custom = DksConfig { k: 3, w_selected: 5.0, w_background: 0.1, w_foreground: 0.5 };
        assert_eq!(loss_weights(3, &[0], &[true, false, true], &custom), vec![5.0, 0.1, 0.5]);
    }

    #[test]
    fn config_default_and_serde_roundtrip() {
        let cfg = DksConfig::default();
        assert_eq!(
            (cfg.k, cfg.w_selected, cfg.w_background, cfg.w_foreground),
            (25, 2.0, 0.0, 1.0)
        );
        let s = serde_json::to_string(&cfg).unwrap();
        assert_eq!(serde_json::from_str::<DksConfig>(&s).unwrap(), cfg);
    }

    fn brute_winner(f: &[f32], n: usize, c: usize, ch: usize, cand: &[bool]) -> Option<usize> {
        let mut best: Option<usize> = None;
        for p in 0..n {
            let v = f[p * c + ch];
            if cand[p] && !v.is_nan() && best.is_none_or(|b| v > f[b * c + ch]) {
                best = Some(p);
            }
        }
        best
    }

    proptest! {
        #[test]
        fn selection_properties(
            n in 0usize..40, c in 0usize..30, k in 0usize..40,
            seed_vals in prop::collection::vec(prop_oneof![9 => (0u8..6).prop_map(f32::from), 1 => Just(f32::NAN)], 1200),
            seed_cand in prop::collection::vec(any::<bool>(), 40),
        ) {
            let f = &seed_vals[..n * c];
            let cand = &seed_cand[..n];
            let sel = select_keypoints(f, n, c, Some(cand), k).unwrap();
            prop_assert!(sel.len() <= k.min(c));
            let mut u = sel.clone();
            u.sort_unstable();
            u.dedup();
            prop_assert_eq!(u.len(), sel.len());
            for &p in &sel {
                prop_assert!(p < n && cand[p]);
            }
            // Vote counts against a brute-force argmax.
            let counts: Vec<usize> = (0..n)
                .map(|p| (0..c).filter(|&ch| brute_winner(f, n, c, ch, cand) == Some(p)).count())
                .collect();
            for w in sel.windows(2) {
                prop_assert!(counts[w[0]] > counts[w[1]] || (counts[w[0]] == counts[w[1]] && w[0] < w[1]));
            }
            for &p in &sel {
                prop_assert!(counts[p] >= 1);
            }
            // Every point left out has no more votes than the last selected one (or none).
            let n_voted = counts.iter().filter(|&&x| x > 0).count();
            prop_assert_eq!(sel.len(), n_voted.min(k));
            if let Some(&last) = sel.last() {
                for p in (0..n).filter(|p| !sel.contains(p)) {
                    prop_assert!(counts[p] < counts[last] || (counts[p] == counts[last] && p > last));
                }
            }
        }
    }
}
