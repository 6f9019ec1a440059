//! point-sampling (under construction)

/// Farthest point sampling: greedily picks `k` indices of `points` (m), starting at
/// `start`, each maximising its distance to those already picked. Returns fewer than
/// `k` when `points` has fewer elements.
pub fn farthest_point_sampling(points: &[[f32; 3]], k: usize, start: usize) -> Vec<usize> {
    let n = points.len();
    if n == 0 || k == 0 {
        return Vec::new();
    }
    let mut picked = vec![start.min(n - 1)];
    let d2 = |a: &[f32; 3], b: &[f32; 3]| (0..3).map(|i| (a[i] - b[i]) * (a[i] - b[i])).sum::<f32>();
    let mut dist: Vec<f32> = points.iter().map(|p| d2(p, &points[picked[0]])).collect();
    while picked.len() < k.min(n) {
        let (best, _) = dist
            .iter()
            .enumerate()
            .fold((0usize, f32::NEG_INFINITY), |acc, (i, &d)| if d > acc.1 { (i, d) } else { acc });
        picked.push(best);
        for (i, p) in points.iter().enumerate() {
            dist[i] = dist[i].min(d2(p, &points[best]));
        }
    }
    picked
}
