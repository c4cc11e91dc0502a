//! Local refinement of a registration by ICP.
//!
//! Method: Gauss–Newton on a point-to-plane objective, linearised about the centroid of the
//! matched (transformed) source points, with a scale parameter in Sim(3) mode:
//!
//! `x' ↦ c + e^σ·R(ω)·(x' − c) + δ`, residual `n·(x' − q)` with Jacobian `[(a×n), n, n·a]`
//! for `a = x' − c` (the σ column only in Sim(3)).
//!
//! Point-to-plane converges in a few iterations on structured scenes (SfM maps are dominated
//! by facades and ground), where point-to-point ICP crawls along the surfaces. Its normal
//! equations are rank deficient along directions no plane constrains (sliding along a single
//! facade, or scale for a single plane); a small point-to-point term
//! ([`IcpOptions::point_to_point_weight`]) keeps them well posed without biasing the
//! well-constrained directions. Correspondences are the nearest target points within
//! [`IcpOptions::max_correspondence_distance`], trimmed to the closest
//! [`IcpOptions::trim_fraction`]. Rotating and scaling about the matched centroid (instead of the
//! frame origin) decouples the parameters, which makes the scale estimate converge reliably.
//!
//! Frames and units: `source` in the normalised source frame, `target` and its normals in the
//! normalised target frame; distances are in target normalised units; the result maps source
//! into target.
//!
//! Determinism: matching runs in parallel but its results are collected in source order, and the
//! normal equations are summed over fixed chunks in order, so results do not depend on threads.

use nalgebra::{Point3, SMatrix, SVector, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::dof::{Dof, ScaleRange};
use super::EstimateError;
use crate::geometry::spatial::KdIndex;
use crate::geometry::transform::{Mode, Sim3};

/// Options of [`icp`]. Distances are in target normalised units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IcpOptions {
    /// When false, [`icp`] only evaluates the initial transform (fitness, RMSE) and returns it.
    pub enabled: bool,
    /// Source points farther than this from their nearest target point are not matched
    /// (default 0.15: matches the RANSAC threshold so ICP can pull in a coarse estimate).
    pub max_correspondence_distance: f64,
    /// Fraction in (0, 1] of the matched pairs kept each iteration, the closest ones
    /// (default 0.9).
    pub trim_fraction: f64,
    /// Gauss–Newton iterations at most (default 30).
    pub max_iterations: usize,
    /// Converged when an update's rotation (rad), translation (target units) and log-scale are
    /// all below this (default 1e-5, i.e. about 0.0006°).
    pub tolerance: f64,
    /// Weight of the point-to-point regulariser relative to point-to-plane (default 0.05). With
    /// no target normals, ICP is point-to-point only.
    pub point_to_point_weight: f64,
    /// Use at most this many source points, an evenly strided subset (default 2000; 0 = all),
    /// for the iterations and for the final fitness and RMSE (a subset of 2000 estimates the
    /// fitness to within about ±2 %), which bounds ICP's cost on large maps.
    pub max_source_points: usize,
    /// After the iterations at `max_correspondence_distance`, ICP goes on at half that
    /// distance, then half again, down to this one (each stage up to `max_iterations`), so
    /// that points outside the overlap stop pulling a converged estimate (default 0.075: one
    /// further stage; on the merge-tuning fleets' 74 overlapping pairs the median rotation error
    /// of right registrations fell from 0.57° to 0.42°, docs/merging.md). The fitness is always
    /// measured at `max_correspondence_distance`.
    pub final_correspondence_distance: f64,
}

impl Default for IcpOptions {
    fn default() -> Self {
        Self {
            enabled: true,
            max_correspondence_distance: 0.15,
            trim_fraction: 0.9,
            max_iterations: 30,
            tolerance: 1e-5,
            point_to_point_weight: 0.05,
            max_source_points: 2000,
            final_correspondence_distance: 0.075,
        }
    }
}

impl IcpOptions {
    /// Checks the options' ranges.
    pub fn validate(&self) -> Result<(), EstimateError> {
        let bad = |name: &'static str, reason: &str| {
            Err(EstimateError::InvalidOptions {
                name,
                reason: reason.to_owned(),
            })
        };
        let d = self.max_correspondence_distance;
        if !(d.is_finite() && d > 0.0) {
            return bad("max_correspondence_distance", "must be positive and finite");
        }
        let f = self.final_correspondence_distance;
        if !(f.is_finite() && f > 0.0) {
            return bad(
                "final_correspondence_distance",
                "must be positive and finite",
            );
        }
        if !(self.trim_fraction > 0.0 && self.trim_fraction <= 1.0) {
            return bad("trim_fraction", "must lie in (0, 1]");
        }
        if !(self.tolerance.is_finite() && self.tolerance >= 0.0) {
            return bad("tolerance", "must be finite and ≥ 0");
        }
        let w = self.point_to_point_weight;
        if !(w.is_finite() && w >= 0.0) {
            return bad("point_to_point_weight", "must be finite and ≥ 0");
        }
        Ok(())
    }
}

/// Outcome of [`icp`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct IcpResult {
    /// Refined transform (normalised source → normalised target).
    pub target_from_source: Sim3,
    /// Fraction of the used source points (see [`IcpOptions::max_source_points`]) whose nearest
    /// target point lies within `max_correspondence_distance` under `target_from_source`.
    pub fitness: f64,
    /// RMS point-to-point distance of those matched points (target units); infinite when none.
    pub rmse: f64,
    /// Gauss–Newton updates applied.
    pub iterations: usize,
    /// True when the last update was below the tolerance.
    pub converged: bool,
}

/// Fewest pairs a Gauss–Newton step is attempted with.
const MIN_PAIRS: usize = 10;
/// Pairs per chunk of the (ordered) parallel reduction.
const CHUNK: usize = 1024;

type Mat7 = SMatrix<f64, 7, 7>;
type Vec7 = SVector<f64, 7>;

/// Refines `init` (`target_from_source`) by ICP of `source` onto `target`.
///
/// `target_normals` holds one unit normal per target point, or is empty (point-to-point only);
/// target points with a non-finite or zero normal contribute no point-to-plane term.
/// `target_index` must be built over `target`. In [`Mode::Se3`] the scale of `init` is kept
/// unchanged (normally 1). With [`Dof::Yaw`] each step turns about `+z` only (a yaw `init`
/// stays a yaw) and the scale stays within the range. Errors: invalid options, empty clouds,
/// mismatched normals or index, or an invalid `init`.
pub fn icp(
    source: &[Point3<f64>],
    target: &[Point3<f64>],
    target_normals: &[Vector3<f64>],
    target_index: &KdIndex,
    init: Sim3,
    dof: impl Into<Dof>,
    opts: &IcpOptions,
) -> Result<IcpResult, EstimateError> {
    opts.validate()?;
    let dof = dof.into();
    if source.is_empty() {
        return Err(EstimateError::EmptyCloud { which: "source" });
    }
    if target.is_empty() {
        return Err(EstimateError::EmptyCloud { which: "target" });
    }
    if !target_normals.is_empty() && target_normals.len() != target.len() {
        return Err(EstimateError::NormalsMismatch {
            points: target.len(),
            normals: target_normals.len(),
        });
    }
    if target_index.len() != target.len() {
        return Err(EstimateError::IndexMismatch {
            points: target.len(),
            indexed: target_index.len(),
        });
    }
    if !init.is_valid() {
        return Err(EstimateError::InvalidInit);
    }
    let _span =
        tracing::debug_span!("icp", source = source.len(), target = target.len(), dof = ?dof)
            .entered();

    let subset: Vec<Point3<f64>> =
        if opts.max_source_points > 0 && source.len() > opts.max_source_points {
            let (n, m) = (source.len(), opts.max_source_points);
            (0..m).map(|i| source[i * n / m]).collect()
        } else {
            source.to_vec()
        };
    let problem = Problem {
        target,
        normals: target_normals,
        index: target_index,
        dof,
        opts,
    };

    let mut current = init;
    let mut iterations = 0;
    let mut converged = false;
    if opts.enabled {
        // Distances of the stages: the first, then halved down to the final one.
        let mut distances = vec![opts.max_correspondence_distance];
        let floor = opts.final_correspondence_distance;
        while let Some(&d) = distances.last() {
            if d <= floor || distances.len() > 16 {
                break;
            }
            distances.push((d / 2.0).max(floor));
        }
        for max_dist in distances {
            converged = false;
            for _ in 0..opts.max_iterations {
                let pairs = problem.pairs(&subset, &current, max_dist);
                if pairs.len() < MIN_PAIRS {
                    break;
                }
                let Some(step) = problem.step(&subset, &pairs, &current) else {
                    break;
                };
                let candidate = step.delta * current;
                if !candidate.is_valid() {
                    break;
                }
                current = candidate;
                iterations += 1;
                if step.magnitude <= opts.tolerance {
                    converged = true;
                    break;
                }
            }
        }
    }
    let (fitness, rmse) = problem.evaluate(&subset, &current);
    tracing::debug!(iterations, converged, fitness, rmse, "icp done");
    Ok(IcpResult {
        target_from_source: current,
        fitness,
        rmse,
        iterations,
        converged,
    })
}

/// A matched pair: index into the iterated source points, index into the target, distance².
#[derive(Debug, Clone, Copy)]
struct Pair {
    source: usize,
    target: usize,
    dist2: f64,
}

struct Step {
    delta: Sim3,
    magnitude: f64,
}

struct Problem<'a> {
    target: &'a [Point3<f64>],
    normals: &'a [Vector3<f64>],
    index: &'a KdIndex,
    dof: Dof,
    opts: &'a IcpOptions,
}

impl Problem<'_> {
    /// Nearest-neighbour pairs within the maximum distance, trimmed.
    fn pairs(&self, source: &[Point3<f64>], current: &Sim3, max_dist: f64) -> Vec<Pair> {
        let mut pairs: Vec<Pair> = source
            .par_iter()
            .enumerate()
            .filter_map(|(i, p)| {
                let n = self.index.nearest_within(&current.apply(p), max_dist)?;
                Some(Pair {
                    source: i,
                    target: n.index,
                    dist2: n.dist2,
                })
            })
            .collect();
        if self.opts.trim_fraction < 1.0 && pairs.len() > MIN_PAIRS {
            let keep = ((pairs.len() as f64 * self.opts.trim_fraction).ceil() as usize)
                .clamp(MIN_PAIRS, pairs.len());
            let mut d: Vec<f64> = pairs.iter().map(|p| p.dist2).collect();
            let (_, cutoff, _) = d.select_nth_unstable_by(keep - 1, f64::total_cmp);
            let cutoff = *cutoff;
            pairs.retain(|p| p.dist2 <= cutoff);
        }
        pairs
    }

    /// The unit normal of target point `j`, if usable.
    fn normal(&self, j: usize) -> Option<Vector3<f64>> {
        let n = self.normals.get(j)?;
        let len2 = n.norm_squared();
        (len2.is_finite() && len2 > 0.25 && len2 < 4.0).then(|| n / len2.sqrt())
    }

    /// One Gauss–Newton step about the centroid of the matched transformed source points.
    fn step(&self, source: &[Point3<f64>], pairs: &[Pair], current: &Sim3) -> Option<Step> {
        let moved = |p: &Pair| current.apply(&source[p.source]);
        let centroid =
            pairs.iter().map(|p| moved(p).coords).sum::<Vector3<f64>>() / pairs.len() as f64;
        let lambda = if self.normals.is_empty() {
            1.0
        } else {
            self.opts.point_to_point_weight
        };
        let partials: Vec<(Mat7, Vec7)> = pairs
            .par_chunks(CHUNK)
            .map(|chunk| {
                let mut h = Mat7::zeros();
                let mut g = Vec7::zeros();
                for p in chunk {
                    let x = moved(p).coords;
                    let q = self.target[p.target].coords;
                    let a = x - centroid;
                    if let Some(n) = self.normal(p.target) {
                        let an = a.cross(&n);
                        let j = Vec7::from([an.x, an.y, an.z, n.x, n.y, n.z, n.dot(&a)]);
                        h += j * j.transpose();
                        g += j * n.dot(&(x - q));
                    }
                    if lambda > 0.0 {
                        let r = x - q;
                        for k in 0..3 {
                            let e = Vector3::ith(k, 1.0);
                            let ae = a.cross(&e);
                            let mut j = Vec7::from([ae.x, ae.y, ae.z, 0.0, 0.0, 0.0, a[k]]);
                            j[3 + k] = 1.0;
                            h += (lambda * j) * j.transpose();
                            g += j * (lambda * r[k]);
                        }
                    }
                }
                (h, g)
            })
            .collect();
        let (h, g) = partials
            .into_iter()
            .fold((Mat7::zeros(), Vec7::zeros()), |(h, g), (ph, pg)| {
                (h + ph, g + pg)
            });

        let (omega, delta, sigma) = match self.dof {
            Dof::Full(Mode::Se3) => {
                let h6 = h.fixed_view::<6, 6>(0, 0).into_owned();
                let g6 = g.fixed_rows::<6>(0).into_owned();
                let x = solve_spd(h6, g6)?;
                (
                    x.fixed_rows::<3>(0).into_owned(),
                    x.fixed_rows::<3>(3).into_owned(),
                    0.0,
                )
            }
            Dof::Full(Mode::Sim3) => {
                let x = solve_spd(h, g)?;
                (
                    x.fixed_rows::<3>(0).into_owned(),
                    x.fixed_rows::<3>(3).into_owned(),
                    x[6],
                )
            }
            Dof::Yaw { scale, .. } => yaw_step(&h, &g, current.scale, scale)?,
        };
        if !(omega.iter().chain(delta.iter()).all(|v| v.is_finite()) && sigma.is_finite()) {
            return None;
        }
        let rotation = nalgebra::Rotation3::new(omega);
        let scale = sigma.exp();
        let translation = centroid + delta - scale * (rotation * centroid);
        let magnitude = omega.norm().max(delta.norm()).max(sigma.abs());
        Some(Step {
            delta: Sim3::new(scale, rotation, translation),
            magnitude,
        })
    }

    /// Fitness and RMSE of `current` over `source`.
    fn evaluate(&self, source: &[Point3<f64>], current: &Sim3) -> (f64, f64) {
        let max_dist = self.opts.max_correspondence_distance;
        let (count, sum) = source
            .par_chunks(CHUNK)
            .map(|chunk| {
                chunk.iter().fold((0usize, 0.0f64), |(c, s), p| {
                    match self.index.nearest_within(&current.apply(p), max_dist) {
                        Some(n) => (c + 1, s + n.dist2),
                        None => (c, s),
                    }
                })
            })
            .collect::<Vec<_>>()
            .into_iter()
            .fold((0usize, 0.0f64), |(c, s), (pc, ps)| (c + pc, s + ps));
        let fitness = count as f64 / source.len() as f64;
        let rmse = if count > 0 {
            (sum / count as f64).sqrt()
        } else {
            f64::INFINITY
        };
        (fitness, rmse)
    }
}

/// The Gauss–Newton step restricted to a yaw ([`Dof::Yaw`]): parameters ωz, δ (and σ unless
/// the scale is fixed) of the 7-parameter system; σ is clamped so that the new scale stays in
/// `range` (`scale` is the current one).
fn yaw_step(
    h: &Mat7,
    g: &Vec7,
    scale: f64,
    range: ScaleRange,
) -> Option<(Vector3<f64>, Vector3<f64>, f64)> {
    let (omega_z, delta, sigma) = if range.fixed() {
        let idx = [2, 3, 4, 5];
        let h4 = SMatrix::<f64, 4, 4>::from_fn(|r, c| h[(idx[r], idx[c])]);
        let g4 = SVector::<f64, 4>::from_fn(|r, _| g[idx[r]]);
        let x = solve_spd(h4, g4)?;
        (x[0], Vector3::new(x[1], x[2], x[3]), 0.0)
    } else {
        let idx = [2, 3, 4, 5, 6];
        let h5 = SMatrix::<f64, 5, 5>::from_fn(|r, c| h[(idx[r], idx[c])]);
        let g5 = SVector::<f64, 5>::from_fn(|r, _| g[idx[r]]);
        let x = solve_spd(h5, g5)?;
        (x[0], Vector3::new(x[1], x[2], x[3]), x[4])
    };
    let sigma = sigma.clamp((range.min / scale).ln(), (range.max / scale).ln());
    Some((Vector3::new(0.0, 0.0, omega_z), delta, sigma))
}

/// Solves `H x = −g` for a symmetric positive semi-definite `H`, with a tiny relative ridge so a
/// merely rank-deficient system stays solvable (the unconstrained directions do not move).
fn solve_spd<const D: usize>(
    mut h: SMatrix<f64, D, D>,
    g: SVector<f64, D>,
) -> Option<SVector<f64, D>> {
    let ridge = 1e-9 * (h.trace() / D as f64).max(f64::MIN_POSITIVE);
    for i in 0..D {
        h[(i, i)] += ridge;
    }
    let chol = h.cholesky()?;
    Some(-chol.solve(&g))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose_error::rotation_error_deg;
    use nalgebra::{Rotation3, Unit};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Points on a structured scene (ground, two walls, two boxes), with their unit normals.
    fn scene(rng: &mut ChaCha8Rng, n: usize) -> (Vec<Point3<f64>>, Vec<Vector3<f64>>) {
        let v = Vector3::new;
        // (origin, u, v): points origin + a·u + b·v, normal ∥ u × v.
        let mut rects = vec![
            (v(-1.5, -1.5, -0.5), v(3.0, 0.0, 0.0), v(0.0, 3.0, 0.0)),
            (v(-1.5, -1.5, -0.5), v(0.0, 0.0, 1.2), v(0.0, 3.0, 0.0)),
            (v(-1.5, 1.5, -0.5), v(3.0, 0.0, 0.0), v(0.0, 0.0, 1.2)),
        ];
        for (lo, size) in [
            (v(0.1, -0.2, -0.5), v(0.6, 0.5, 0.8)),
            (v(-0.9, 0.4, -0.5), v(0.4, 0.7, 0.4)),
        ] {
            let (x, y, z) = (
                v(size.x, 0.0, 0.0),
                v(0.0, size.y, 0.0),
                v(0.0, 0.0, size.z),
            );
            rects.push((lo + z, x, y)); // top
            rects.push((lo, z, x)); // y = lo.y face
            rects.push((lo + y, x, z)); // y = hi face
            rects.push((lo, y, z)); // x = lo face
            rects.push((lo + x, z, y)); // x = hi face
        }
        let areas: Vec<f64> = rects.iter().map(|(_, u, w)| u.cross(w).norm()).collect();
        let total: f64 = areas.iter().sum();
        let mut pts = Vec::with_capacity(n);
        let mut normals = Vec::with_capacity(n);
        for _ in 0..n {
            let mut pick = rng.random::<f64>() * total;
            let mut k = 0;
            while k + 1 < rects.len() && pick > areas[k] {
                pick -= areas[k];
                k += 1;
            }
            let (o, u, w) = rects[k];
            let p = o + rng.random::<f64>() * u + rng.random::<f64>() * w;
            pts.push(Point3::from(p));
            normals.push(u.cross(&w).normalize());
        }
        (pts, normals)
    }

    struct Setup {
        src: Vec<Point3<f64>>,
        tgt: Vec<Point3<f64>>,
        normals: Vec<Vector3<f64>>,
        gt: Sim3,
        init: Sim3,
    }

    fn setup(mode: Mode, seed: u64) -> Setup {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (tgt, normals) = scene(&mut rng, 5000);
        let (scene_src, _) = scene(&mut rng, 4000);
        let gt = Sim3::new(
            if mode == Mode::Sim3 { 1.3 } else { 1.0 },
            Rotation3::from_euler_angles(0.4, -0.8, 2.0),
            Vector3::new(0.3, -1.0, 2.0),
        );
        let inv = gt.inverse();
        let src = scene_src.iter().map(|p| inv.apply(p)).collect();
        let axis = Unit::new_normalize(Vector3::new(0.3, -0.5, 0.8));
        let dir = Vector3::new(-0.6, 0.2, 0.5).normalize();
        let perturb = Sim3::new(
            if mode == Mode::Sim3 { 1.05 } else { 1.0 },
            Rotation3::from_axis_angle(&axis, 5f64.to_radians()),
            0.05 * dir,
        );
        Setup {
            src,
            tgt,
            normals,
            gt,
            init: perturb * gt,
        }
    }

    fn check_converges(mode: Mode) {
        let s = setup(mode, 17);
        let index = KdIndex::new(&s.tgt);
        assert!(rotation_error_deg(&s.init, &s.gt) > 4.9);
        let opts = IcpOptions::default();
        let res = icp(&s.src, &s.tgt, &s.normals, &index, s.init, mode, &opts).expect("icp runs");
        let est = res.target_from_source;
        let rot = rotation_error_deg(&est, &s.gt);
        assert!(
            rot < 0.1,
            "{mode}: rotation error {rot}° after {} its",
            res.iterations
        );
        assert!(
            (est.scale / s.gt.scale - 1.0).abs() < 2e-3,
            "{mode}: scale {}",
            est.scale
        );
        let c = Point3::new(0.0, 0.0, 0.0);
        let c_src = s.gt.inverse().apply(&c);
        assert!((est.apply(&c_src) - c).norm() < 5e-3);
        assert!(res.fitness > 0.99, "fitness {}", res.fitness);
        // Source and target sample the surfaces independently, so even the ground truth leaves a
        // point-to-point RMSE of about the sample spacing; ICP must get as close as it.
        let off = IcpOptions {
            enabled: false,
            ..opts
        };
        let at_gt = icp(&s.src, &s.tgt, &s.normals, &index, s.gt, mode, &off).expect("runs");
        assert!(
            res.rmse < 1.01 * at_gt.rmse,
            "rmse {} vs {} at gt",
            res.rmse,
            at_gt.rmse
        );
        assert!(res.converged);
    }

    #[test]
    fn point_to_plane_se3_converges() {
        check_converges(Mode::Se3);
    }

    #[test]
    fn point_to_plane_sim3_converges_with_scale() {
        check_converges(Mode::Sim3);
    }

    /// Partial overlap with noise: the source sees x > -0.5, the target x < 0.7. The default
    /// runs a second stage at half the distance, from where the first converged, and stays as
    /// accurate as the single stage (on these clean planes neither is biased; on real fleet maps
    /// the second stage lowered the median rotation error, docs/merging.md).
    #[test]
    fn shrinking_the_distance_runs_further_stages() {
        let mut rng = ChaCha8Rng::seed_from_u64(23);
        let (all_t, all_n) = scene(&mut rng, 8000);
        let (all_s, _) = scene(&mut rng, 8000);
        let (tgt, normals): (Vec<_>, Vec<_>) = all_t
            .iter()
            .zip(&all_n)
            .filter(|(p, _)| p.x < 0.7)
            .map(|(p, n)| (*p, *n))
            .unzip();
        let gt = Sim3::new(
            1.0,
            Rotation3::from_euler_angles(0.3, 0.2, -0.5),
            Vector3::new(0.5, 0.2, -0.3),
        );
        let inv = gt.inverse();
        let src: Vec<Point3<f64>> = all_s
            .iter()
            .filter(|p| p.x > -0.5)
            .map(|p| inv.apply(&(p + Vector3::from_fn(|_, _| rng.random_range(-0.02..0.02)))))
            .collect();
        let index = KdIndex::new(&tgt);
        let axis = Unit::new_normalize(Vector3::new(0.2, 0.9, -0.3));
        let init = Sim3::new(
            1.0,
            Rotation3::from_axis_angle(&axis, 4f64.to_radians()),
            Vector3::new(0.04, -0.03, 0.02),
        ) * gt;
        let run = |final_distance: f64| {
            let opts = IcpOptions {
                final_correspondence_distance: final_distance,
                ..IcpOptions::default()
            };
            let r = icp(&src, &tgt, &normals, &index, init, Mode::Se3, &opts).expect("icp runs");
            (rotation_error_deg(&r.target_from_source, &gt), r)
        };
        let (single, one) = run(0.15);
        let (staged, two) = run(IcpOptions::default().final_correspondence_distance);
        assert!(
            two.iterations > one.iterations,
            "{} vs {}",
            two.iterations,
            one.iterations
        );
        assert!(
            single < 0.5 && staged < 0.5,
            "staged {staged:.3}° vs single {single:.3}°"
        );
        assert!(two.converged && one.converged);
    }

    #[test]
    fn point_to_point_without_normals_improves() {
        let s = setup(Mode::Se3, 5);
        let index = KdIndex::new(&s.tgt);
        let opts = IcpOptions {
            max_iterations: 60,
            ..Default::default()
        };
        let res = icp(&s.src, &s.tgt, &[], &index, s.init, Mode::Se3, &opts).expect("icp runs");
        assert!(rotation_error_deg(&res.target_from_source, &s.gt) < 1.0);
    }

    #[test]
    fn disabled_returns_init_with_quality() {
        let s = setup(Mode::Se3, 9);
        let index = KdIndex::new(&s.tgt);
        let opts = IcpOptions {
            enabled: false,
            ..Default::default()
        };
        let res = icp(&s.src, &s.tgt, &s.normals, &index, s.gt, Mode::Se3, &opts).expect("runs");
        assert_eq!(res.target_from_source, s.gt);
        assert_eq!(res.iterations, 0);
        assert!(res.fitness > 0.99);
        // Far away: nothing matches.
        let far = Sim3::new(
            1.0,
            s.gt.rotation,
            s.gt.translation + Vector3::new(50.0, 0.0, 0.0),
        );
        let res = icp(
            &s.src,
            &s.tgt,
            &s.normals,
            &index,
            far,
            Mode::Se3,
            &IcpOptions::default(),
        )
        .expect("runs");
        assert_eq!(res.fitness, 0.0);
        assert!(res.rmse.is_infinite());
        assert_eq!(res.iterations, 0);
    }

    #[test]
    fn bad_input_is_an_error() {
        let s = setup(Mode::Se3, 1);
        let index = KdIndex::new(&s.tgt);
        let o = IcpOptions::default();
        let m = Mode::Se3;
        assert!(matches!(
            icp(&s.src, &s.tgt, &s.normals[..10], &index, s.init, m, &o),
            Err(EstimateError::NormalsMismatch { .. })
        ));
        assert!(matches!(
            icp(&[], &s.tgt, &s.normals, &index, s.init, m, &o),
            Err(EstimateError::EmptyCloud { which: "source" })
        ));
        let small = KdIndex::new(&s.tgt[..5]);
        assert!(matches!(
            icp(&s.src, &s.tgt, &s.normals, &small, s.init, m, &o),
            Err(EstimateError::IndexMismatch { .. })
        ));
        let bad_init = Sim3 {
            scale: -1.0,
            ..s.init
        };
        assert_eq!(
            icp(&s.src, &s.tgt, &s.normals, &index, bad_init, m, &o),
            Err(EstimateError::InvalidInit)
        );
        let bad_opts = IcpOptions {
            trim_fraction: 0.0,
            ..Default::default()
        };
        assert!(matches!(
            icp(&s.src, &s.tgt, &s.normals, &index, s.init, m, &bad_opts),
            Err(EstimateError::InvalidOptions { .. })
        ));
    }

    /// Timing on 30 000 source and target points; run with
    /// `cargo test --release -p colabsfm-model --lib icp_timing -- --ignored --nocapture`.
    #[test]
    #[ignore = "timing, not a check; run: cargo test --release -p colabsfm-model --lib icp_timing -- --ignored --nocapture"]
    fn icp_timing() {
        for mode in [Mode::Se3, Mode::Sim3] {
            let mut rng = ChaCha8Rng::seed_from_u64(2);
            let (tgt, normals) = scene(&mut rng, 30_000);
            let (src, _) = scene(&mut rng, 30_000);
            let index = KdIndex::new(&tgt);
            let axis = Unit::new_normalize(Vector3::new(0.3, -0.5, 0.8));
            let init = Sim3::new(
                if mode == Mode::Sim3 { 1.05 } else { 1.0 },
                Rotation3::from_axis_angle(&axis, 5f64.to_radians()),
                Vector3::new(0.03, -0.02, 0.03),
            );
            let opts = IcpOptions::default();
            let start = std::time::Instant::now();
            let res = icp(&src, &tgt, &normals, &index, init, mode, &opts).expect("runs");
            let ms = start.elapsed().as_secs_f64() * 1e3;
            eprintln!(
                "{mode}: {ms:.1} ms, {} its, rot err {:.4}°, fitness {:.3}",
                res.iterations,
                rotation_error_deg(&res.target_from_source, &Sim3::identity()),
                res.fitness
            );
        }
    }
}
