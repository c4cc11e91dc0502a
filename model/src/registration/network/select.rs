//! The Rust steps between and after the graphs: coarse selection and fine correspondence
//! extraction (CONTRACT.md §3 "Selection" and "Correspondences").

use super::inputs::IndexMatrix;
use super::NetworkError;

/// How one registration picks and reads the network's matches (the manifest's
/// `preprocessing` values, or a request's overrides of them).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Selection {
    /// Coarse patch pairs the fine graph refines, before clipping to the pairs available.
    pub coarse_matches: usize,
    /// At most this many of the selected patch pairs share a source superpoint, and at most
    /// this many a target superpoint; `None` = no limit (plain top-k).
    pub per_superpoint: Option<usize>,
    /// A fine correspondence needs a match probability above this.
    pub match_probability: f32,
}

/// The `k` coarse matches with the largest `scores` (row-major rows × cols: source ×
/// target superpoints) such that no row and no column is used more than `per_superpoint`
/// times, largest first, as (row, col) pairs. Greedy in descending score order, ties by the
/// lower row-major index: an entry is taken when its row and its column are both still under
/// the limit. `None` takes the plain top-k; `k` is clipped to what is available. Non-finite
/// scores sort as `f32::total_cmp` orders them.
///
/// Why a limit: the dual-normalised scores of a CPU-trained model concentrate on a few
/// distinctive superpoints, and plain top-k spends many of its `k` patch pairs on the same
/// ones, so one wrong superpoint can fill the budget; with a limit of 1 (a greedy one-to-one
/// assignment) the patch pairs spread over the overlap (`model/weights/README.md`).
pub fn select_coarse(
    scores: &[f32],
    rows: usize,
    cols: usize,
    k: usize,
    per_superpoint: Option<usize>,
) -> Result<Vec<(usize, usize)>, NetworkError> {
    if rows.checked_mul(cols) != Some(scores.len()) {
        return Err(NetworkError::Output(format!(
            "coarse_scores has {} values, expected {rows} × {cols}",
            scores.len()
        )));
    }
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    // No limit: every entry passes, so the walk is the plain top-k.
    let limit = per_superpoint.unwrap_or(usize::MAX);
    let (mut in_row, mut in_col) = (vec![0usize; rows], vec![0usize; cols]);
    let mut picked = Vec::with_capacity(k.min(scores.len()));
    for i in order {
        if picked.len() == k {
            break;
        }
        let (r, c) = (i / cols, i % cols);
        if in_row[r] < limit && in_col[c] < limit {
            in_row[r] += 1;
            in_col[c] += 1;
            picked.push((r, c));
        }
    }
    Ok(picked)
}

/// Rows `which` of `patches`, as the (Kc, P) matrix the `fine` graph takes.
pub fn gather_patches(patches: &IndexMatrix, which: &[usize]) -> Result<IndexMatrix, NetworkError> {
    let mut data = Vec::with_capacity(which.len() * patches.cols);
    for &r in which {
        if r >= patches.rows {
            return Err(NetworkError::Output(format!(
                "selected superpoint {r} of {}",
                patches.rows
            )));
        }
        data.extend_from_slice(patches.row(r));
    }
    Ok(IndexMatrix {
        rows: which.len(),
        cols: patches.cols,
        data,
    })
}

/// A point correspondence found by the fine stage: point indices into the source and target
/// clouds the graphs saw, the match probability in (threshold, 1], and the coarse patch pair
/// (row of the fine graph's batch) it was found in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointMatch {
    pub source: usize,
    pub target: usize,
    pub probability: f32,
    pub patch: usize,
}

/// Mutual-argmax matches of the (Kc, SP + 1, TP + 1) `log_assignment` (row SP, column TP are
/// dustbins): in block k keep (p, q) when q is p's row argmax, p is q's column argmax (first
/// maximum on ties) and exp(log_assignment) > `threshold`. A point pair found in several blocks
/// keeps its highest probability (and that block as its `patch`). Sorted by descending
/// probability, ties in (k, p) order.
pub fn fine_matches(
    log_assignment: &[f32],
    src_patches: &IndexMatrix,
    tgt_patches: &IndexMatrix,
    threshold: f32,
) -> Result<Vec<PointMatch>, NetworkError> {
    let (kc, sp, tp) = (src_patches.rows, src_patches.cols, tgt_patches.cols);
    if tgt_patches.rows != kc || log_assignment.len() != kc * (sp + 1) * (tp + 1) {
        return Err(NetworkError::Output(format!(
            "log_assignment has {} values, expected {kc} × {} × {}",
            log_assignment.len(),
            sp + 1,
            tp + 1
        )));
    }
    let mut found = Vec::new();
    for k in 0..kc {
        let block = &log_assignment[k * (sp + 1) * (tp + 1)..(k + 1) * (sp + 1) * (tp + 1)];
        // Argmaxes over the log-assignment itself (exp is monotonic): one exp per kept match
        // instead of four per entry (≈ 2 M per registration at 128 patch pairs of 64 points).
        let log = |p: usize, q: usize| block[p * (tp + 1) + q];
        let mut col_best = vec![0usize; tp];
        for p in 1..sp {
            for (q, best) in col_best.iter_mut().enumerate() {
                if log(p, q) > log(*best, q) {
                    *best = p;
                }
            }
        }
        for p in 0..sp {
            let mut q_best = 0;
            for q in 1..tp {
                if log(p, q) > log(p, q_best) {
                    q_best = q;
                }
            }
            let score = log(p, q_best).exp();
            if tp > 0 && col_best[q_best] == p && score > threshold {
                let to_index = |v: i64, what: &str| {
                    usize::try_from(v)
                        .map_err(|_| NetworkError::Output(format!("negative {what} index {v}")))
                };
                found.push(PointMatch {
                    source: to_index(src_patches.row(k)[p], "source")?,
                    target: to_index(tgt_patches.row(k)[q_best], "target")?,
                    probability: score,
                    patch: k,
                });
            }
        }
    }
    found.sort_by(|a, b| b.probability.total_cmp(&a.probability));
    let mut seen = std::collections::HashSet::new();
    found.retain(|m| seen.insert((m.source, m.target)));
    Ok(found)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn top_k_ties_by_row_major_index() {
        let s = [0.5, 0.9, 0.9, 0.1];
        assert_eq!(
            select_coarse(&s, 2, 2, 3, None).expect("ok"),
            vec![(0, 1), (1, 0), (0, 0)]
        );
        assert_eq!(select_coarse(&s, 2, 2, 10, None).expect("ok").len(), 4);
        assert!(select_coarse(&s, 3, 2, 1, None).is_err());
        assert!(select_coarse(&s, 3, 2, 1, Some(1)).is_err());
    }

    #[test]
    fn a_limit_per_superpoint_spreads_the_selection() {
        // Source superpoint 0 is the best match of every target superpoint (a "hub").
        #[rustfmt::skip]
        let s = [
            0.9, 0.8, 0.7,
            0.6, 0.1, 0.2,
            0.3, 0.5, 0.4,
        ];
        assert_eq!(
            select_coarse(&s, 3, 3, 3, None).expect("ok"),
            vec![(0, 0), (0, 1), (0, 2)]
        );
        // Greedy one-to-one: (0,0), then (1,*) and (2,*) skip row 0 and column 0.
        assert_eq!(
            select_coarse(&s, 3, 3, 3, Some(1)).expect("ok"),
            vec![(0, 0), (2, 1), (1, 2)]
        );
        // Two per superpoint: (0,0), (0,1), then (0,2) is refused (row 0 full), (1,0) taken.
        assert_eq!(
            select_coarse(&s, 3, 3, 3, Some(2)).expect("ok"),
            vec![(0, 0), (0, 1), (1, 0)]
        );
        // One-to-one on a 3 × 3 matrix cannot give more than 3 pairs, whatever k asks.
        assert_eq!(select_coarse(&s, 3, 3, 9, Some(1)).expect("ok").len(), 3);
        // A limit no row or column reaches is the plain top-k.
        assert_eq!(
            select_coarse(&s, 3, 3, 5, Some(5)).expect("ok"),
            select_coarse(&s, 3, 3, 5, None).expect("ok")
        );
    }

    #[test]
    fn mutual_argmax_above_threshold() {
        // One block, SP = TP = 2 (+ dustbins): (0,0) mutual and strong, (1,1) mutual but weak.
        let p = [[0.9f32, 0.05, 0.05], [0.05, 0.02, 0.93], [0.05, 0.93, 0.02]];
        let la: Vec<f32> = p.iter().flatten().map(|x| x.ln()).collect();
        let sp = IndexMatrix {
            rows: 1,
            cols: 2,
            data: vec![10, 11],
        };
        let tp = IndexMatrix {
            rows: 1,
            cols: 2,
            data: vec![20, 21],
        };
        let m = fine_matches(&la, &sp, &tp, 0.05).expect("ok");
        assert_eq!(m.len(), 1);
        assert_eq!((m[0].source, m[0].target), (10, 20));
        assert!((m[0].probability - 0.9).abs() < 1e-6);
        assert_eq!(m[0].patch, 0);
        assert!(fine_matches(&la[1..], &sp, &tp, 0.05).is_err());
    }
}
