//! Mesh check for exact back-face culling: closed, consistently oriented,
//! outward-facing surfaces.

use dks_geom::Mesh;

/// True when back-face culling is exact for `mesh`: after welding vertices with
/// bit-identical positions (texture seams duplicate them), every directed edge occurs
/// exactly once and its reverse exactly once (a closed, consistently oriented
/// surface), and every connected component encloses a positive signed volume
/// (outward-facing). For such a surface every camera ray that hits it enters through
/// a front face first, and the front faces' projections tile the silhouette (shared
/// edges are drawn once by the tie rule), so skipping the back faces changes neither
/// the silhouette nor the visible surface. Self-intersecting surfaces are not
/// detected. Cost: one sort of the 3·F directed edges.
pub fn is_closed_outward(mesh: &Mesh) -> bool {
    let nv = mesh.vertices.len();
    if mesh.faces.is_empty() || nv > u32::MAX as usize {
        return false;
    }
    // Weld: canonical index = first vertex with the same position bits.
    let mut by_pos: Vec<(u32, [u32; 3])> = mesh
        .vertices
        .iter()
        .enumerate()
        .map(|(i, p)| (i as u32, p.map(|c| if c == 0.0 { 0 } else { c.to_bits() })))
        .collect();
    by_pos.sort_unstable_by_key(|&(i, b)| (b, i));
    let mut canon = vec![0u32; nv];
    let mut first = 0usize;
    for j in 0..by_pos.len() {
        if by_pos[j].1 != by_pos[first].1 {
            first = j;
        }
        canon[by_pos[j].0 as usize] = by_pos[first].0;
    }
    // Undirected edge `(lo, hi)` with its direction bit (1: drawn lo → hi).
    let mut edges: Vec<(u32, u32, bool)> = Vec::with_capacity(3 * mesh.faces.len());
    for f in &mesh.faces {
        if f.iter().any(|&i| i as usize >= nv) {
            return false;
        }
        let [a, b, c] = f.map(|i| canon[i as usize]);
        if a == b || b == c || c == a {
            return false;
        }
        for (p, q) in [(a, b), (b, c), (c, a)] {
            edges.push((p.min(q), p.max(q), p < q));
        }
    }
    edges.sort_unstable();
    // Each undirected edge exactly twice, once in each direction.
    if !edges.len().is_multiple_of(2)
        || edges.chunks_exact(2).any(|e| (e[0].0, e[0].1) != (e[1].0, e[1].1) || e[0].2 == e[1].2)
    {
        return false;
    }
    // Connected components (union-find over welded vertices) and their volumes.
    let mut parent: Vec<u32> = (0..nv as u32).collect();
    fn root(parent: &mut [u32], mut x: u32) -> u32 {
        while parent[x as usize] != x {
            let g = parent[parent[x as usize] as usize];
            parent[x as usize] = g;
            x = g;
        }
        x
    }
    for &(a, b, _) in edges.iter().step_by(2) {
        let (ra, rb) = (root(&mut parent, a), root(&mut parent, b));
        if ra != rb {
            parent[ra.max(rb) as usize] = ra.min(rb);
        }
    }
    // Six times the signed volume per component root (`None`: no face there).
    let mut volume: Vec<Option<f64>> = vec![None; nv];
    let v = |i: u32| dks_geom::v3(&mesh.vertices[i as usize]);
    for f in &mesh.faces {
        let [a, b, c] = f.map(|i| canon[i as usize]);
        let r = root(&mut parent, a) as usize;
        *volume[r].get_or_insert(0.0) += v(a).dot(&v(b).cross(&v(c)));
    }
    volume.iter().all(|vol| vol.is_none_or(|x| x > 0.0))
}
