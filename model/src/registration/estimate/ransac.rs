//! Robust estimation of a `target_from_source` transform from putative correspondences.
//!
//! Hypotheses come from 3-correspondence minimal samples drawn with probability proportional to
//! the matcher's scores, are screened by cheap geometric pre-checks (non-collinear triangles,
//! edge lengths consistent exactly for SE(3) or up to one common scale for Sim(3), plausible
//! scale), solved with [`umeyama`](super::umeyama::umeyama) and scored with an MSAC (truncated quadratic) score over all
//! correspondences. Each new best hypothesis is polished by local optimisation (LO-RANSAC:
//! iteratively re-weighted Umeyama on its inliers with a shrinking threshold). Sampling stops
//! adaptively once the standard confidence bound is met.
//!
//! Two additions for low inlier ratios (the network's correspondences hold a few per cent):
//! correspondences that carry a group (a patch pair of the network) each give a hypothesis
//! fitted to their own group before any sampling, and besides the best hypothesis the search
//! keeps the best *distinct* runners-up ([`RansacOptions::hypotheses`]), for the caller to
//! verify by something other than the correspondences (the pipeline's two-way overlap).
//!
//! Frames and units: `source` and `target` points are in their *normalised* frames; the
//! residual of a correspondence is `|T(source) − target|`, measured in the target's normalised
//! units, so the inlier threshold means the same thing in SE(3) and Sim(3) mode.
//!
//! With [`Dof::Yaw`] (two levelled, gravity-aligned clouds) a minimal sample is two
//! correspondences, pre-checked by the elevation of their edge, and every hypothesis is a
//! rotation about `+z` ([`super::dof`]).
//!
//! Determinism: all random draws come from one seeded ChaCha stream consumed in a fixed order and
//! hypotheses are accepted in draw order, so the result does not depend on the number of rayon
//! threads (hypotheses are only *scored* in parallel, in batches).

use nalgebra::{Matrix3, Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::dof::{elevation_deg, Dof};
use super::EstimateError;
use crate::geometry::cloud::{centroid, moments};
use crate::geometry::transform::{Mode, Sim3};
use crate::registration::matching::Correspondence;

/// Options of [`ransac`]. Distances are in target normalised units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RansacOptions {
    /// A correspondence is an inlier when `|T(source) − target| < inlier_threshold`
    /// (default 0.15). The paper's 0.05 is too tight for hypothesis search on re-triangulated,
    /// sparse SfM partials, whose "same" points differ between maps; ICP polishes the coarse
    /// estimate afterwards.
    pub inlier_threshold: f64,
    /// Probability of having drawn at least one all-inlier sample before stopping (default 0.999).
    pub confidence: f64,
    /// Hard cap on the number of minimal samples drawn (default 100 000).
    pub max_iterations: usize,
    /// Samples drawn at least, even when the confidence bound is met earlier (default 200).
    pub min_iterations: usize,
    /// Edge-length consistency of a sample, in (0, 1]: SE(3) needs
    /// `min(ls, lt) / max(ls, lt) ≥ edge_similarity` for each of the three edges; Sim(3) needs
    /// the three target/source edge ratios to agree to within that factor (default 0.9).
    pub edge_similarity: f64,
    /// Smallest accepted `2·area / longest_edge²` of a sample triangle (source and target), a
    /// scale-free flatness measure (0 for collinear points, ≈0.87 for an equilateral triangle;
    /// default 0.05).
    pub min_triangle_ratio: f64,
    /// Smallest accepted scale of a Sim(3) hypothesis (default 1/20). Ignored in SE(3).
    pub min_scale: f64,
    /// Largest accepted scale of a Sim(3) hypothesis (default 20). Ignored in SE(3).
    pub max_scale: f64,
    /// Sample correspondences with probability proportional to their score (default true);
    /// otherwise uniformly. Non-finite or non-positive scores get weight 0.
    pub weighted_sampling: bool,
    /// Polish each new best hypothesis by local optimisation (default true).
    pub local_optimisation: bool,
    /// Before sampling, fit one hypothesis to each correspondence group (the network's patch
    /// pairs; see [`Correspondence::group`]) with three or more members and start from the best
    /// of them (default true). Groups are local, so a correct patch pair gives a correct
    /// hypothesis even when far fewer than the ~(1/ε)³ samples RANSAC would need to draw three
    /// inliers at inlier ratio ε have been drawn. Matchers without groups are unaffected.
    pub group_hypotheses: bool,
    /// Re-estimation rounds of one local optimisation (default 5).
    pub lo_iterations: usize,
    /// The local optimisation starts at `lo_threshold_multiplier · inlier_threshold` and shrinks
    /// linearly to `inlier_threshold` (default 2, must be ≥ 1).
    pub lo_threshold_multiplier: f64,
    /// Distinct hypotheses to return: the best and up to `hypotheses − 1` runners-up that differ
    /// from it and from each other (rotation > 10°, or the source centroid moved apart by more
    /// than twice the inlier threshold, or scale by > 10 %), each locally optimised (default 64;
    /// 1 ..= [`MAX_HYPOTHESES`]). A caller that can verify estimates independently of the
    /// correspondences (the pipeline's overlap check) picks among them: at inlier ratios of a
    /// few per cent the true transform is often not the one with the most inliers, but among
    /// the runners-up (figures in `model/weights/README.md`).
    pub hypotheses: usize,
    /// Seed of the sampling stream.
    pub seed: u64,
}

impl Default for RansacOptions {
    fn default() -> Self {
        Self {
            inlier_threshold: 0.15,
            confidence: 0.999,
            max_iterations: 100_000,
            min_iterations: 200,
            edge_similarity: 0.9,
            min_triangle_ratio: 0.05,
            min_scale: 1.0 / 20.0,
            max_scale: 20.0,
            weighted_sampling: true,
            local_optimisation: true,
            group_hypotheses: true,
            lo_iterations: 5,
            lo_threshold_multiplier: 2.0,
            hypotheses: 64,
            seed: 0,
        }
    }
}

impl RansacOptions {
    /// Checks the options' ranges.
    pub fn validate(&self) -> Result<(), EstimateError> {
        let bad = |name: &'static str, reason: &str| {
            Err(EstimateError::InvalidOptions {
                name,
                reason: reason.to_owned(),
            })
        };
        if !(self.inlier_threshold.is_finite() && self.inlier_threshold > 0.0) {
            return bad("inlier_threshold", "must be positive and finite");
        }
        if !(self.confidence > 0.0 && self.confidence < 1.0) {
            return bad("confidence", "must lie in (0, 1)");
        }
        if self.max_iterations == 0 {
            return bad("max_iterations", "must be at least 1");
        }
        if !(1..=MAX_HYPOTHESES).contains(&self.hypotheses) {
            return bad("hypotheses", "must lie in 1..=256");
        }
        if !(self.edge_similarity > 0.0 && self.edge_similarity <= 1.0) {
            return bad("edge_similarity", "must lie in (0, 1]");
        }
        if !(self.min_triangle_ratio >= 0.0 && self.min_triangle_ratio < 1.0) {
            return bad("min_triangle_ratio", "must lie in [0, 1)");
        }
        if !(self.min_scale > 0.0 && self.min_scale < self.max_scale && self.max_scale.is_finite())
        {
            return bad("min_scale/max_scale", "need 0 < min_scale < max_scale < ∞");
        }
        if !(self.lo_threshold_multiplier >= 1.0 && self.lo_threshold_multiplier.is_finite()) {
            return bad("lo_threshold_multiplier", "must be finite and ≥ 1");
        }
        Ok(())
    }
}

/// Outcome of [`ransac`].
#[derive(Debug, Clone, PartialEq)]
pub struct RansacResult {
    /// Best transform, mapping the normalised source frame into the normalised target frame.
    pub target_from_source: Sim3,
    /// Indices into the input `corrs` of the inliers of `target_from_source` (ascending).
    pub inliers: Vec<usize>,
    /// Minimal samples drawn (including those rejected by the pre-checks).
    pub iterations: usize,
    /// Hypotheses that passed the pre-checks and were scored.
    pub evaluated: usize,
    /// Runners-up to `target_from_source`, distinct from it and from each other, best first, at
    /// most `hypotheses − 1` (see [`RansacOptions::hypotheses`]).
    pub alternatives: Vec<Sim3>,
}

/// Largest [`RansacOptions::hypotheses`].
pub const MAX_HYPOTHESES: usize = 256;
/// Largest number of hypotheses scored per parallel batch.
const MAX_BATCH: usize = 256;
/// Fewest surviving samples of a batch worth solving in parallel.
const MIN_PARALLEL_SOLVES: usize = 16;
/// Below this many correspondences, scoring runs on the calling thread.
const PARALLEL_MIN_CORRS: usize = 256;
/// Attempts at drawing three distinct correspondences before a sample counts as failed.
const DRAW_ATTEMPTS: usize = 64;

/// Estimates `target_from_source` from putative correspondences between `source` and `target`
/// (normalised frames, see the module docs).
///
/// Correspondences whose indices are out of range or whose points are not finite are ignored
/// (never sampled, never inliers). Errors: invalid options, fewer than 3 usable
/// correspondences, or no sample yielding a valid hypothesis.
pub fn ransac(
    source: &[Point3<f64>],
    target: &[Point3<f64>],
    corrs: &[Correspondence],
    dof: impl Into<Dof>,
    opts: &RansacOptions,
) -> Result<RansacResult, EstimateError> {
    opts.validate()?;
    let dof = dof.into();
    dof.validate()
        .map_err(|reason| EstimateError::InvalidOptions {
            name: "dof",
            reason,
        })?;
    let _span = tracing::debug_span!("ransac", corrs = corrs.len(), dof = ?dof).entered();
    let problem = Problem::new(source, target, corrs, dof, opts)?;
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let mut search = Search::new(&problem, opts);
    if opts.group_hypotheses {
        search.start_from_groups();
    }
    search.sample(&mut rng);
    search.finish()
}

/// The state of one [`ransac`] search: the best hypothesis so far (polished), the pool of
/// distinct runners-up, the adaptive sample budget and the counters.
struct Search<'p, 'a> {
    problem: &'p Problem<'a>,
    opts: &'a RansacOptions,
    /// Squared inlier threshold (target normalised units²).
    th2: f64,
    /// Whether scoring may run on the rayon pool.
    parallel: bool,
    best: Option<(Sim3, Score)>,
    /// Samples needed for the confidence bound, given the best hypothesis.
    required: usize,
    /// Minimal samples drawn.
    drawn: usize,
    /// Hypotheses scored.
    evaluated: usize,
    pool: Pool,
}

impl<'p, 'a> Search<'p, 'a> {
    fn new(problem: &'p Problem<'a>, opts: &'a RansacOptions) -> Self {
        Self {
            problem,
            opts,
            th2: opts.inlier_threshold * opts.inlier_threshold,
            parallel: problem.len() >= PARALLEL_MIN_CORRS,
            best: None,
            required: usize::MAX,
            drawn: 0,
            evaluated: 0,
            pool: Pool::new(
                opts.hypotheses,
                problem.source_centroid(),
                opts.inlier_threshold,
            ),
        }
    }

    /// Samples to draw in all: the confidence bound, clamped to the iteration limits.
    fn stop_at(&self) -> usize {
        self.opts
            .max_iterations
            .min(self.opts.min_iterations.max(self.required))
    }

    /// `h` after local optimisation, when enabled.
    fn polish(&self, (model, score): (Sim3, Score)) -> (Sim3, Score) {
        if self.opts.local_optimisation {
            self.problem.local_optimise(model, score)
        } else {
            (model, score)
        }
    }

    /// Polishes `h`, makes it the best and updates the sample budget from it.
    fn set_best(&mut self, h: (Sim3, Score)) {
        let polished = self.polish(h);
        self.required = self.problem.required_iterations(&polished.0);
        self.best = Some(polished);
    }

    /// Scores one hypothesis per correspondence group, offers them all to the pool and starts
    /// from the best of them.
    fn start_from_groups(&mut self) {
        let local = self.problem.group_hypotheses(self.th2, self.parallel);
        self.evaluated += local.len();
        let top = local
            .iter()
            .copied()
            .reduce(|a, b| if b.1.msac > a.1.msac { b } else { a });
        for h in local {
            self.pool.offer(h);
        }
        if let Some(h) = top {
            self.set_best(h);
        }
    }

    /// Draws minimal samples in batches of growing size until the sample budget is spent.
    fn sample(&mut self, rng: &mut ChaCha8Rng) {
        let mut batch = 16usize;
        while self.drawn < self.stop_at() {
            let size = batch.min(self.stop_at() - self.drawn);
            batch = (batch * 2).min(MAX_BATCH);
            let solved = self.solve_batch(rng, size);
            self.accept_batch(size, solved);
        }
    }

    /// Draws `size` samples and returns the hypotheses of those that pass the pre-checks and
    /// solve, with their index in the batch (ascending) and score.
    fn solve_batch(&self, rng: &mut ChaCha8Rng, size: usize) -> Vec<(usize, Sim3, Score)> {
        let problem = self.problem;
        let th2 = self.th2;
        // Draws and the cheap geometric pre-checks run in draw order on this thread (most
        // samples fail them at the network's inlier ratios); only the survivors are solved and
        // scored, in parallel when there are enough of them to pay for the fork.
        let k = problem.dof.sample_size();
        let survivors: Vec<(usize, [usize; 3])> = (0..size)
            .filter_map(|j| {
                let sample = problem.draw(rng)?;
                problem.plausible(&sample[..k]).then_some((j, sample))
            })
            .collect();
        let evaluate = |&(j, sample): &(usize, [usize; 3])| {
            let model = problem.solve(&sample[..k])?;
            Some((j, model, problem.score(&model, th2)))
        };
        if self.parallel && survivors.len() >= MIN_PARALLEL_SOLVES {
            survivors.par_iter().filter_map(evaluate).collect()
        } else {
            survivors.iter().filter_map(evaluate).collect()
        }
    }

    /// Counts the batch's `size` samples in draw order, offering each hypothesis of `solved`
    /// to the pool and polishing each new best; stops early once the budget is spent.
    fn accept_batch(&mut self, size: usize, solved: Vec<(usize, Sim3, Score)>) {
        let mut solved = solved.into_iter().peekable();
        for j in 0..size {
            self.drawn += 1;
            let hypothesis = solved.next_if(|h| h.0 == j).map(|(_, m, s)| (m, s));
            if let Some((model, score)) = hypothesis {
                self.evaluated += 1;
                self.pool.offer((model, score));
                if self.best.as_ref().is_none_or(|(_, b)| score.msac > b.msac) {
                    self.set_best((model, score));
                }
            }
            if self.drawn >= self.stop_at() {
                return;
            }
        }
    }

    /// The result: the best hypothesis, its inliers and the polished distinct runners-up.
    fn finish(mut self) -> Result<RansacResult, EstimateError> {
        let Some((model, score)) = self.best else {
            return Err(EstimateError::NoModel);
        };
        let inliers = self.problem.inliers(&model, self.th2);
        // Runners-up: polished, then kept only while still distinct from the best and each other.
        let mut alternatives =
            Pool::new(self.opts.hypotheses, self.pool.centre, self.pool.threshold);
        alternatives.members.push((model, score));
        for h in std::mem::take(&mut self.pool.members) {
            if !alternatives.same(&h.0, &model) {
                alternatives.offer(self.polish(h));
            }
        }
        let alternatives: Vec<Sim3> = alternatives
            .members
            .into_iter()
            .map(|(m, _)| m)
            .filter(|m| *m != model)
            .take(self.opts.hypotheses - 1)
            .collect();
        tracing::debug!(
            iterations = self.drawn,
            evaluated = self.evaluated,
            inliers = inliers.len(),
            msac = score.msac,
            scale = model.scale,
            alternatives = alternatives.len(),
            "ransac done"
        );
        Ok(RansacResult {
            target_from_source: model,
            inliers,
            iterations: self.drawn,
            evaluated: self.evaluated,
            alternatives,
        })
    }
}

/// The `capacity` best-scoring mutually distinct hypotheses seen so far, best first.
struct Pool {
    capacity: usize,
    members: Vec<(Sim3, Score)>,
    /// Where "moved apart" is measured: the centroid of the usable source points.
    centre: Point3<f64>,
    threshold: f64,
}

impl Pool {
    fn new(capacity: usize, centre: Point3<f64>, threshold: f64) -> Self {
        Self {
            capacity,
            members: Vec::with_capacity(capacity + 1),
            centre,
            threshold,
        }
    }

    /// Whether two hypotheses are the same estimate for the purpose of offering alternatives.
    fn same(&self, a: &Sim3, b: &Sim3) -> bool {
        let angle = (a.rotation.inverse() * b.rotation).angle();
        angle < 10f64.to_radians()
            && (a.apply(&self.centre) - b.apply(&self.centre)).norm() < 2.0 * self.threshold
            && (a.scale / b.scale).ln().abs() < 0.1
    }

    /// Keeps `h` if it is among the best distinct ones; replaces a worse member it duplicates.
    fn offer(&mut self, h: (Sim3, Score)) {
        // Full and no better than the last: neither new nor better than a member it duplicates
        // (all score at least the last), so nothing changes — the common case while sampling.
        if self.members.len() >= self.capacity
            && self.members.last().is_some_and(|l| h.1.msac <= l.1.msac)
        {
            return;
        }
        if let Some(i) = self.members.iter().position(|m| self.same(&m.0, &h.0)) {
            if h.1.msac > self.members[i].1.msac {
                self.members[i] = h;
                self.members.sort_by(|a, b| b.1.msac.total_cmp(&a.1.msac));
            }
            return;
        }
        if self.members.len() < self.capacity
            || self.members.last().is_some_and(|l| h.1.msac > l.1.msac)
        {
            self.members.push(h);
            self.members.sort_by(|a, b| b.1.msac.total_cmp(&a.1.msac));
            self.members.truncate(self.capacity);
        }
    }
}

/// MSAC score of a hypothesis: `Σ_inliers (1 − r²/τ²)` (higher is better).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Score {
    msac: f64,
}

/// The usable correspondences, laid out for fast scoring.
struct Problem<'a> {
    src: Vec<Point3<f64>>,
    tgt: Vec<Point3<f64>>,
    /// Index into the input correspondences, per usable correspondence.
    corr_index: Vec<usize>,
    src_id: Vec<usize>,
    tgt_id: Vec<usize>,
    /// Sampling weight per usable correspondence.
    weight: Vec<f64>,
    /// Group per usable correspondence (see [`Correspondence::group`]).
    group: Vec<Option<u32>>,
    /// Cumulative weights (`None` = uniform sampling).
    cdf: Option<Vec<f64>>,
    dof: Dof,
    opts: &'a RansacOptions,
}

impl<'a> Problem<'a> {
    fn new(
        source: &[Point3<f64>],
        target: &[Point3<f64>],
        corrs: &[Correspondence],
        dof: Dof,
        opts: &'a RansacOptions,
    ) -> Result<Self, EstimateError> {
        let finite = |p: &Point3<f64>| p.iter().all(|v| v.is_finite());
        let mut problem = Problem {
            src: Vec::with_capacity(corrs.len()),
            tgt: Vec::with_capacity(corrs.len()),
            corr_index: Vec::with_capacity(corrs.len()),
            src_id: Vec::with_capacity(corrs.len()),
            tgt_id: Vec::with_capacity(corrs.len()),
            weight: Vec::with_capacity(corrs.len()),
            group: Vec::with_capacity(corrs.len()),
            cdf: None,
            dof,
            opts,
        };
        for (k, c) in corrs.iter().enumerate() {
            let (Some(s), Some(t)) = (source.get(c.source), target.get(c.target)) else {
                continue;
            };
            if !finite(s) || !finite(t) {
                continue;
            }
            problem.src.push(*s);
            problem.tgt.push(*t);
            problem.corr_index.push(k);
            problem.src_id.push(c.source);
            problem.tgt_id.push(c.target);
            problem.group.push(c.group);
            let w = f64::from(c.score);
            problem
                .weight
                .push(if w.is_finite() && w > 0.0 { w } else { 0.0 });
        }
        let n = problem.len();
        if n < 3 {
            return Err(EstimateError::TooFewCorrespondences { got: n, needed: 3 });
        }
        let positive = problem.weight.iter().filter(|&&w| w > 0.0).count();
        if opts.weighted_sampling && positive >= 3 {
            let mut acc = 0.0;
            let cdf: Vec<f64> = problem
                .weight
                .iter()
                .map(|w| {
                    acc += w;
                    acc
                })
                .collect();
            problem.cdf = Some(cdf);
        } else {
            problem.weight.iter_mut().for_each(|w| *w = 1.0);
        }
        Ok(problem)
    }

    fn len(&self) -> usize {
        self.src.len()
    }

    fn draw_one(&self, rng: &mut ChaCha8Rng) -> usize {
        match &self.cdf {
            None => rng.random_range(0..self.len()),
            Some(cdf) => {
                let total = cdf.last().copied().unwrap_or(0.0);
                let u = rng.random::<f64>() * total;
                cdf.partition_point(|&c| c <= u).min(self.len() - 1)
            }
        }
    }

    /// A minimal sample ([`Dof::sample_size`] correspondences, the first of the three slots)
    /// of distinct correspondences with distinct source and target points.
    fn draw(&self, rng: &mut ChaCha8Rng) -> Option<[usize; 3]> {
        let mut out = [0usize; 3];
        let size = self.dof.sample_size();
        let mut k = 0;
        for _ in 0..DRAW_ATTEMPTS {
            let i = self.draw_one(rng);
            let clash = out[..k].iter().any(|&j| {
                j == i || self.src_id[j] == self.src_id[i] || self.tgt_id[j] == self.tgt_id[i]
            });
            if !clash {
                out[k] = i;
                k += 1;
                if k == size {
                    return Some(out);
                }
            }
        }
        None
    }

    fn scale_ok(&self, m: &Sim3) -> bool {
        match self.dof {
            Dof::Full(Mode::Se3) => true,
            Dof::Full(Mode::Sim3) => {
                m.scale >= self.opts.min_scale && m.scale <= self.opts.max_scale
            }
            Dof::Yaw { scale, .. } => scale.contains(m.scale),
        }
    }

    /// One score-weighted Umeyama fit per group with at least three members whose source and
    /// target points are not all collinear (the same flatness test as a minimal sample, on the
    /// group's spread), each passing the scale bounds, scored over all correspondences; in
    /// ascending group id, so the outcome is deterministic.
    fn group_hypotheses(&self, th2: f64, parallel: bool) -> Vec<(Sim3, Score)> {
        let mut members: std::collections::BTreeMap<u32, Vec<usize>> = Default::default();
        for (i, g) in self.group.iter().enumerate() {
            if let Some(g) = g {
                members.entry(*g).or_default().push(i);
            }
        }
        let groups: Vec<Vec<usize>> = members.into_values().filter(|m| m.len() >= 3).collect();
        let fit = |m: &Vec<usize>| -> Option<(Sim3, Score)> {
            let s: Vec<Point3<f64>> = m.iter().map(|&i| self.src[i]).collect();
            let t: Vec<Point3<f64>> = m.iter().map(|&i| self.tgt[i]).collect();
            let full = matches!(self.dof, Dof::Full(_));
            if full && (!self.spread_ok(&s) || !self.spread_ok(&t)) {
                return None;
            }
            let w: Vec<f64> = m.iter().map(|&i| self.weight[i].max(1e-6)).collect();
            let model = self.dof.fit(&s, &t, Some(&w))?;
            if !self.scale_ok(&model) {
                return None;
            }
            Some((model, self.score(&model, th2)))
        };
        let fitted: Vec<Option<(Sim3, Score)>> = if parallel {
            groups.par_iter().map(fit).collect()
        } else {
            groups.iter().map(fit).collect()
        };
        fitted.into_iter().flatten().collect()
    }

    fn source_centroid(&self) -> Point3<f64> {
        centroid(&self.src).unwrap_or_else(Point3::origin)
    }

    /// Whether `points` span a plane: the two largest principal extents both exceed
    /// `min_triangle_ratio` of the largest (and the largest is not zero).
    fn spread_ok(&self, points: &[Point3<f64>]) -> bool {
        let Some((_, cov)) = moments(points) else {
            return false;
        };
        let mut ev: Vec<f64> = cov.symmetric_eigenvalues().iter().copied().collect();
        ev.sort_by(|a, b| b.total_cmp(a));
        let ratio = self.opts.min_triangle_ratio;
        ev[0] > 0.0 && ev[1] >= ratio * ratio * ev[0]
    }

    /// The transform of a minimal sample that passed [`Problem::plausible`], if it is valid.
    fn solve(&self, sample: &[usize]) -> Option<Sim3> {
        let s: Vec<Point3<f64>> = sample.iter().map(|&i| self.src[i]).collect();
        let t: Vec<Point3<f64>> = sample.iter().map(|&i| self.tgt[i]).collect();
        let model = self.dof.fit(&s, &t, None)?;
        self.scale_ok(&model).then_some(model)
    }

    /// The geometric pre-checks of a minimal sample: edges long enough, triangles not flat,
    /// edge lengths consistent (exactly in SE(3), up to one plausible scale in Sim(3)); for a
    /// yaw ([`Problem::plausible_yaw`]) one edge, with its elevation kept.
    fn plausible(&self, sample: &[usize]) -> bool {
        let Dof::Full(mode) = self.dof else {
            return self.plausible_yaw(sample);
        };
        let [a, b, c] = [sample[0], sample[1], sample[2]];
        let s = [a, b, c].map(|i| self.src[i]);
        let t = [a, b, c].map(|i| self.tgt[i]);
        let edges = |p: &[Point3<f64>; 3]| {
            [
                (p[1] - p[0]).norm(),
                (p[2] - p[1]).norm(),
                (p[0] - p[2]).norm(),
            ]
        };
        let (es, et) = (edges(&s), edges(&t));
        // Points closer than the inlier threshold cannot pin down a rotation.
        if et.iter().any(|&e| e < self.opts.inlier_threshold) || es.iter().any(|&e| e <= 0.0) {
            return false;
        }
        let flat_ok = |p: &[Point3<f64>; 3], e: &[f64; 3]| {
            let longest = e[0].max(e[1]).max(e[2]);
            let twice_area = (p[1] - p[0]).cross(&(p[2] - p[0])).norm();
            twice_area >= self.opts.min_triangle_ratio * longest * longest
        };
        if !flat_ok(&s, &es) || !flat_ok(&t, &et) {
            return false;
        }
        let sim = self.opts.edge_similarity;
        match mode {
            Mode::Se3 => (0..3).all(|k| es[k].min(et[k]) >= sim * es[k].max(et[k])),
            Mode::Sim3 => {
                let r = [et[0] / es[0], et[1] / es[1], et[2] / es[2]];
                let (lo, hi) = (r[0].min(r[1]).min(r[2]), r[0].max(r[1]).max(r[2]));
                !(lo < sim * hi || hi < self.opts.min_scale * sim || lo > self.opts.max_scale / sim)
            }
        }
    }

    /// The pre-check of a 2-correspondence yaw sample: the edge's horizontal extent long
    /// enough to fix the yaw (in both clouds), its length ratio within the scale range (up to
    /// `edge_similarity`), and its elevation the same in both up to the levelling's error
    /// (`max_tilt_deg`) plus the inlier threshold at each end: an edge that climbs in one
    /// map and not in the other is a tilt, which two levelled maps cannot have.
    fn plausible_yaw(&self, sample: &[usize]) -> bool {
        let Dof::Yaw {
            scale,
            max_tilt_deg,
        } = self.dof
        else {
            return false;
        };
        let ds = self.src[sample[1]] - self.src[sample[0]];
        let dt = self.tgt[sample[1]] - self.tgt[sample[0]];
        let th = self.opts.inlier_threshold;
        let (hs, ht) = (ds.x.hypot(ds.y), dt.x.hypot(dt.y));
        let (ls, lt) = (ds.norm(), dt.norm());
        if ht < th || hs <= 0.0 || lt < th {
            return false;
        }
        let sim = self.opts.edge_similarity;
        let r = lt / ls;
        if r < scale.min * sim || r > scale.max / sim {
            return false;
        }
        let slack = max_tilt_deg + (2.0 * th / lt).atan().to_degrees();
        (elevation_deg(&ds) - elevation_deg(&dt)).abs() <= slack
    }

    fn residual2(a: &Matrix3<f64>, t: &Vector3<f64>, s: &Point3<f64>, q: &Point3<f64>) -> f64 {
        (a * s.coords + t - q.coords).norm_squared()
    }

    fn score(&self, m: &Sim3, th2: f64) -> Score {
        let a = m.rotation.matrix() * m.scale;
        let t = m.translation;
        let mut msac = 0.0;
        for (s, q) in self.src.iter().zip(&self.tgt) {
            let r2 = Self::residual2(&a, &t, s, q);
            if r2 < th2 {
                msac += 1.0 - r2 / th2;
            }
        }
        Score { msac }
    }

    /// Indices into the input correspondences of the inliers of `m`.
    fn inliers(&self, m: &Sim3, th2: f64) -> Vec<usize> {
        let a = m.rotation.matrix() * m.scale;
        let t = m.translation;
        (0..self.len())
            .filter(|&i| Self::residual2(&a, &t, &self.src[i], &self.tgt[i]) < th2)
            .map(|i| self.corr_index[i])
            .collect()
    }

    /// Samples needed for `confidence`, given the sampling mass of `m`'s inliers.
    fn required_iterations(&self, m: &Sim3) -> usize {
        let th2 = self.opts.inlier_threshold * self.opts.inlier_threshold;
        let a = m.rotation.matrix() * m.scale;
        let t = m.translation;
        let mut inlier_mass = 0.0;
        let mut total = 0.0;
        for i in 0..self.len() {
            total += self.weight[i];
            if Self::residual2(&a, &t, &self.src[i], &self.tgt[i]) < th2 {
                inlier_mass += self.weight[i];
            }
        }
        if total <= 0.0 {
            return usize::MAX;
        }
        let w = (inlier_mass / total).clamp(0.0, 1.0);
        let p_good = w.powi(self.dof.sample_size() as i32);
        if p_good >= 1.0 - f64::EPSILON {
            return 0;
        }
        if p_good <= f64::MIN_POSITIVE {
            return usize::MAX;
        }
        let n = (1.0 - self.opts.confidence).ln() / (-p_good).ln_1p();
        if n.is_finite() && n < usize::MAX as f64 {
            n.ceil().max(0.0) as usize
        } else {
            usize::MAX
        }
    }

    /// LO-RANSAC: iteratively re-weighted Umeyama (Tukey weights) on the inliers of the current
    /// model, with the threshold shrinking from `multiplier·τ` to `τ`; keeps the best-scoring.
    fn local_optimise(&self, init: Sim3, init_score: Score) -> (Sim3, Score) {
        let th = self.opts.inlier_threshold;
        let th2 = th * th;
        let rounds = self.opts.lo_iterations;
        let mult = self.opts.lo_threshold_multiplier;
        let mut best = (init, init_score);
        let mut current = init;
        let mut weights = vec![0.0; self.len()];
        for k in 0..rounds {
            let frac = if rounds > 1 {
                k as f64 / (rounds - 1) as f64
            } else {
                1.0
            };
            let th_k = th * (mult + (1.0 - mult) * frac);
            let th_k2 = th_k * th_k;
            let a = current.rotation.matrix() * current.scale;
            let t = current.translation;
            let mut used = 0usize;
            for (i, w) in weights.iter_mut().enumerate() {
                let r2 = Self::residual2(&a, &t, &self.src[i], &self.tgt[i]);
                *w = if r2 < th_k2 {
                    used += 1;
                    let u = 1.0 - r2 / th_k2;
                    u * u
                } else {
                    0.0
                };
            }
            if used < self.dof.sample_size() {
                break;
            }
            let Some(model) = self.dof.fit(&self.src, &self.tgt, Some(&weights)) else {
                break;
            };
            if !self.scale_ok(&model) {
                break;
            }
            let score = self.score(&model, th2);
            current = model;
            if score.msac > best.1.msac {
                best = (model, score);
            }
        }
        best
    }
}

#[cfg(test)]
mod tests;
