//! Locally optimised RANSAC, generic over an [`Estimator`].
//!
//! LO-RANSAC (Chum, Matas and Kittler, DAGM 2003) with MSAC scoring (Torr and Zisserman, 2000): every minimal
//! sample is solved, each hypothesis is verified with Wald's sequential probability ratio test (SPRT; Chum and
//! Matas, "Optimal Randomized RANSAC", PAMI 2008) so that bad hypotheses are rejected after a few dozen points,
//! and each hypothesis that beats the best score seen before optimisation (raw against raw) is refined by the
//! estimator's local optimisation, unless its inliers are already the best model's. The loop stops when the
//! probability of having missed an all-inlier sample falls below `1 - confidence`, or at the iteration or wall-time
//! bound, whichever comes first. A given seed gives the same result unless the time bound cuts the run, or one
//! of its local optimisations, short.

use std::time::{Duration, Instant};

use super::rng::Rng;

/// A model family that RANSAC can fit: minimal solver, residual and local optimisation.
pub trait Estimator {
    /// The fitted model (for absolute pose, a `CameraFromWorld`).
    type Model: Clone;
    /// Number of data in a minimal sample.
    const SAMPLE_SIZE: usize;
    /// Number of data points.
    fn num_data(&self) -> usize;
    /// Solves the minimal problem on `sample` (indices into the data) and appends every candidate to `models`.
    fn solve(&self, sample: &[usize], models: &mut Vec<Self::Model>);
    /// Squared residual of datum `index` under `model`; `f64::INFINITY` marks a datum the model cannot explain.
    fn residual_sq(&self, model: &Self::Model, index: usize) -> f64;
    /// Squared residuals of the data at positions `start..start + out.len()` of the verification order, which
    /// the SPRT needs to be random (each hypothesis is verified from its own random position on, wrapping
    /// around). The default visits the data in index order (for data stored in random order); an estimator may
    /// keep a shuffled copy laid out for vectorised evaluation instead.
    fn verification_residuals_sq(&self, model: &Self::Model, start: usize, out: &mut [f64]) {
        for (k, r2) in out.iter_mut().enumerate() {
            *r2 = self.residual_sq(model, start + k);
        }
    }
    /// Local optimisation of a promising model on the data whose squared residual is below `threshold_sq`.
    /// The loop keeps the input when the result scores worse, so an optimisation may fail without harm.
    fn refine(&self, model: &Self::Model, threshold_sq: f64, deadline: Option<Instant>) -> Self::Model;
}

/// Options of [`ransac`]. Defaults in [`RansacOptions::default`].
#[derive(Debug, Clone, PartialEq)]
pub struct RansacOptions {
    /// Inlier threshold on the residual, in the residual's units (px for absolute pose). Default 10.
    pub threshold: f64,
    /// Required probability of having drawn at least one all-inlier sample. Default 0.999.
    pub confidence: f64,
    /// Iterations (minimal samples) always run. Default 1: the adaptive count decides.
    pub min_iterations: usize,
    /// Iterations never exceeded. Default 100 000.
    pub max_iterations: usize,
    /// Wall-time bound of the sampling loop and its local optimisations; `None` for no bound. Default 200 ms.
    /// (`estimate_absolute_pose` applies it to the whole solve.)
    pub max_duration: Option<Duration>,
    /// Seed of the sampler. Default 0.
    pub seed: u64,
    /// Sequential verification; `None` scores every hypothesis on all data. Default on.
    pub sprt: Option<SprtOptions>,
    /// Whether promising hypotheses are locally optimised. Default true.
    pub local_optimization: bool,
}

impl Default for RansacOptions {
    fn default() -> Self {
        Self {
            threshold: 10.0,
            confidence: 0.999,
            min_iterations: 1,
            max_iterations: 100_000,
            max_duration: Some(Duration::from_millis(200)),
            seed: 0,
            sprt: Some(SprtOptions::default()),
            local_optimization: true,
        }
    }
}

/// Parameters of the SPRT verification (Chum and Matas 2008).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SprtOptions {
    /// Initial probability that a datum is consistent with a bad model (`delta`), re-estimated from rejected
    /// models as the run goes. Default 0.01.
    pub initial_delta: f64,
    /// Initial inlier ratio of a good model (`epsilon`), replaced once a hypothesis beats the best so far by that
    /// hypothesis's own ratio before local optimisation (what the test sees of later hypotheses).
    /// Default 0.02: a hypothesis from an all-inlier but noisy sample explains far fewer points than the final
    /// pose, and a test designed for a higher ratio rejected nearly all of them at 5 % inliers (measured: no
    /// pose in 2 of 10 dense cases with 0.1).
    pub initial_epsilon: f64,
    /// Cost of one minimal solve in units of one residual evaluation (`t_M`). Default 100 (Lambda Twist P3P
    /// against one reprojection: about 330 ns and 3 ns on the benchmark machine, `cargo bench --bench solver`).
    pub model_cost: f64,
    /// Average number of models per minimal sample (`m_S`). Default 2 (P3P's mean number of real roots).
    pub models_per_sample: f64,
}

impl Default for SprtOptions {
    fn default() -> Self {
        Self { initial_delta: 0.01, initial_epsilon: 0.02, model_cost: 100.0, models_per_sample: 2.0 }
    }
}

/// Why the sampling loop ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// The adaptive iteration count for the requested confidence was reached.
    Confident,
    /// `max_iterations` was reached first.
    MaxIterations,
    /// `max_duration` was reached first.
    TimeBudget,
    /// Fewer data than a minimal sample.
    TooFewData,
}

/// Counters of one run.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct RansacStats {
    /// Minimal samples drawn.
    pub iterations: usize,
    /// Models returned by the minimal solver.
    pub models: usize,
    /// Models rejected by the SPRT before all data were seen.
    pub sprt_rejections: usize,
    /// Local optimisations run.
    pub local_optimizations: usize,
    /// Inliers of the best model (residual below threshold).
    pub num_inliers: usize,
    /// `num_inliers / num_data`.
    pub inlier_ratio: f64,
    /// MSAC score of the best model (sum of min(r^2, threshold^2)); lower is better.
    pub score: f64,
    /// Why the loop ended.
    pub stop: StopReason,
    /// Wall time of the run.
    #[serde(serialize_with = "serialize_ms")]
    pub elapsed: Duration,
}

/// Serialises a duration as milliseconds (a float), the unit of every timing this crate reports.
pub(crate) fn serialize_ms<S: serde::Serializer>(d: &Duration, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_f64(d.as_secs_f64() * 1e3)
}

/// Adaptive sequential test state.
struct Sprt {
    options: SprtOptions,
    delta: f64,
    epsilon: f64,
    /// Likelihood-ratio multipliers for a consistent / inconsistent datum and the decision threshold `A`.
    consistent_factor: f64,
    inconsistent_factor: f64,
    threshold: f64,
    // Evidence from rejected models, for re-estimating delta.
    rejected_tested: f64,
    rejected_consistent: f64,
}

impl Sprt {
    fn new(options: SprtOptions) -> Self {
        let mut sprt = Self {
            options,
            delta: options.initial_delta,
            epsilon: options.initial_epsilon,
            consistent_factor: 1.0,
            inconsistent_factor: 1.0,
            threshold: f64::INFINITY,
            rejected_tested: 0.0,
            rejected_consistent: 0.0,
        };
        sprt.update();
        sprt
    }

    /// Recomputes the factors and the optimal threshold `A* = t_M C / m_S + 1 + ln A*` (fixed point), which
    /// minimises the expected run time `k0 / (1 - 1/A) * (t_M + m_S ln(A) / C)` over `A`: the iterations grow by
    /// `1 / (1 - 1/A)` for good models rejected (Wald: at most `1/A` of them), while a bad model costs `ln(A)/C`
    /// residual evaluations on average, `C` being the Kullback-Leibler divergence between the two hypotheses.
    fn update(&mut self) {
        let (d, e) = (self.delta, self.epsilon);
        if e <= 1.5 * d {
            // A good model would not be distinguishable from a bad one: verify everything.
            self.threshold = f64::INFINITY;
            return;
        }
        self.consistent_factor = d / e;
        self.inconsistent_factor = (1.0 - d) / (1.0 - e);
        let c = (1.0 - d) * ((1.0 - d) / (1.0 - e)).ln() + d * (d / e).ln();
        let k = self.options.model_cost * c / self.options.models_per_sample;
        let mut a = k + 1.0;
        for _ in 0..10 {
            a = k + 1.0 + a.ln();
        }
        self.threshold = a;
    }

    /// Records a rejected model; returns whether the test was redesigned (delta moved by more than 10 %).
    fn record_rejection(&mut self, tested: usize, consistent: usize) -> bool {
        self.rejected_tested += tested as f64;
        self.rejected_consistent += consistent as f64;
        if self.rejected_tested >= 1000.0 {
            let estimate = (self.rejected_consistent / self.rejected_tested).clamp(1e-4, 0.5);
            if (estimate - self.delta).abs() > 0.1 * self.delta {
                self.delta = estimate;
                self.update();
                return true;
            }
        }
        false
    }

    /// Probability that a good model passes the test (Wald: at least `1 - 1/A`).
    fn acceptance(&self) -> f64 {
        1.0 - 1.0 / self.threshold
    }

    fn set_epsilon(&mut self, epsilon: f64) {
        self.epsilon = epsilon.clamp(1e-4, 1.0 - 1e-6);
        self.update();
    }
}

enum Verdict {
    Rejected { tested: usize, consistent: usize, by_sprt: bool },
    Scored { score: f64, inliers: usize },
}

/// Residuals are evaluated in blocks of this many data: long enough to vectorise, short enough that the SPRT
/// still stops within a few points of its decision.
const VERIFICATION_BLOCK: usize = 16;

/// MSAC score of `model` in verification order starting at position `offset` (and wrapping around), stopping
/// early when the SPRT rejects it or its partial score exceeds `best_score`.
///
/// Each hypothesis starts at its own random offset: with one fixed order for all, an unlucky prefix (a stretch
/// with few inliers) made the SPRT reject every good hypothesis of a run, not a share `1/A` of them (measured:
/// no pose in 100 000 samples on a narrow-field case with 10 % inliers).
fn verify<E: Estimator>(
    estimator: &E,
    model: &E::Model,
    threshold_sq: f64,
    best_score: f64,
    sprt: Option<&Sprt>,
    offset: usize,
) -> Verdict {
    let n = estimator.num_data();
    let mut score = 0.0;
    let mut inliers = 0usize;
    let mut tested = 0usize;
    let mut likelihood_ratio = 1.0;
    let (cf, inf, a) = match sprt {
        Some(s) => (s.consistent_factor, s.inconsistent_factor, s.threshold),
        None => (1.0, 1.0, f64::INFINITY),
    };
    let mut block = [0.0f64; VERIFICATION_BLOCK];
    for (from, to) in [(offset, n), (0, offset)] {
        let mut start = from;
        while start < to {
            let len = VERIFICATION_BLOCK.min(to - start);
            estimator.verification_residuals_sq(model, start, &mut block[..len]);
            for &r2 in &block[..len] {
                tested += 1;
                if r2 < threshold_sq {
                    inliers += 1;
                    score += r2;
                    likelihood_ratio *= cf;
                } else {
                    score += threshold_sq;
                    likelihood_ratio *= inf;
                    if likelihood_ratio > a {
                        return Verdict::Rejected { tested, consistent: inliers, by_sprt: true };
                    }
                    if score >= best_score {
                        return Verdict::Rejected { tested, consistent: inliers, by_sprt: false };
                    }
                }
            }
            start += len;
        }
    }
    Verdict::Scored { score, inliers }
}

/// Share of a hypothesis's inliers that must be inliers of the best model for both to count as one basin.
const SAME_BASIN_SHARE: f64 = 0.95;

/// Whether at least [`SAME_BASIN_SHARE`] of `model`'s inliers are inliers of `best` too.
fn shares_inliers<E: Estimator>(estimator: &E, model: &E::Model, best: &E::Model, threshold_sq: f64) -> bool {
    let (mut own, mut shared) = (0usize, 0usize);
    for i in 0..estimator.num_data() {
        if estimator.residual_sq(model, i) < threshold_sq {
            own += 1;
            if estimator.residual_sq(best, i) < threshold_sq {
                shared += 1;
            }
        }
    }
    shared as f64 >= SAME_BASIN_SHARE * own as f64
}

/// Full MSAC score and inlier count (no early exit).
pub fn msac_score<E: Estimator>(estimator: &E, model: &E::Model, threshold_sq: f64) -> (f64, usize) {
    let mut score = 0.0;
    let mut inliers = 0;
    for i in 0..estimator.num_data() {
        let r2 = estimator.residual_sq(model, i);
        if r2 < threshold_sq {
            inliers += 1;
            score += r2;
        } else {
            score += threshold_sq;
        }
    }
    (score, inliers)
}

/// Iterations needed so that an all-inlier sample of size `m` was drawn with probability `confidence`, given the
/// inlier ratio `w` and the probability `p_accept` that the verification keeps a good model.
fn required_iterations(confidence: f64, w: f64, m: usize, p_accept: f64) -> usize {
    let p_good = w.powi(m as i32) * p_accept;
    if p_good >= 1.0 - 1e-15 {
        return 1;
    }
    if p_good <= 0.0 {
        return usize::MAX;
    }
    let k = (1.0 - confidence).ln() / (-p_good).ln_1p();
    if k.is_finite() { k.ceil().max(1.0) as usize } else { usize::MAX }
}

impl RansacStats {
    /// Statistics of a run that drew nothing yet, ending for `stop`.
    pub fn empty(stop: StopReason) -> Self {
        Self {
            iterations: 0,
            models: 0,
            sprt_rejections: 0,
            local_optimizations: 0,
            num_inliers: 0,
            inlier_ratio: 0.0,
            score: f64::INFINITY,
            stop,
            elapsed: Duration::ZERO,
        }
    }
}

/// Runs LO-RANSAC with the time bound `options.max_duration` from now. Returns the best model (if any model
/// was ever scored) and the run's statistics.
pub fn ransac<E: Estimator>(estimator: &E, options: &RansacOptions) -> (Option<E::Model>, RansacStats) {
    ransac_until(estimator, options, options.max_duration.map(|d| Instant::now() + d))
}

/// [`ransac`] with an explicit deadline in place of `options.max_duration`, for callers that share one time
/// budget between this loop and later work.
pub fn ransac_until<E: Estimator>(
    estimator: &E,
    options: &RansacOptions,
    deadline: Option<Instant>,
) -> (Option<E::Model>, RansacStats) {
    let start = Instant::now();
    let n = estimator.num_data();
    let mut stats = RansacStats::empty(StopReason::TooFewData);
    if n < E::SAMPLE_SIZE || E::SAMPLE_SIZE == 0 {
        stats.elapsed = start.elapsed();
        return (None, stats);
    }
    let threshold_sq = options.threshold * options.threshold;
    let mut rng = Rng::seed_from_u64(options.seed);
    let mut sprt = options.sprt.map(Sprt::new);
    let mut sample = vec![0usize; E::SAMPLE_SIZE];
    let mut models = Vec::with_capacity(8);
    let mut best: Option<E::Model> = None;
    let mut best_score = f64::INFINITY;
    let mut best_inliers = 0usize;
    // Best score of a hypothesis before local optimisation: the bar that a new hypothesis must pass.
    let mut raw_bar = f64::INFINITY;
    let mut needed = usize::MAX;
    stats.stop = StopReason::MaxIterations;

    while stats.iterations < needed.max(options.min_iterations).min(options.max_iterations) {
        if stats.iterations.is_multiple_of(16) && deadline.is_some_and(|d| Instant::now() >= d) {
            stats.stop = StopReason::TimeBudget;
            break;
        }
        stats.iterations += 1;
        rng.distinct_indices(n, &mut sample);
        models.clear();
        estimator.solve(&sample, &mut models);
        stats.models += models.len();
        for model in &models {
            let offset = rng.below(n);
            match verify(estimator, model, threshold_sq, raw_bar, sprt.as_ref(), offset) {
                Verdict::Rejected { tested, consistent, by_sprt } => {
                    if by_sprt {
                        stats.sprt_rejections += 1;
                        if let Some(s) = sprt.as_mut()
                            && s.record_rejection(tested, consistent)
                            && best.is_some()
                        {
                            // A new threshold changes the share of good models the test keeps.
                            let w = best_inliers as f64 / n as f64;
                            needed =
                                required_iterations(options.confidence, w, E::SAMPLE_SIZE, s.acceptance());
                        }
                    }
                }
                Verdict::Scored { score, inliers } => {
                    // Hypotheses compete raw against raw: a pose from a noisy minimal sample explains only part
                    // of its inliers until it is optimised, so comparing it with the optimised best would let
                    // an early, partly wrong best block every later good sample (measured on the sparse set).
                    if score >= raw_bar {
                        continue;
                    }
                    raw_bar = score;
                    // The test is designed for hypotheses as they come out of the solver.
                    if let Some(s) = sprt.as_mut() {
                        s.set_epsilon(inliers as f64 / n as f64);
                    }
                    let p_accept = sprt.as_ref().map_or(1.0, Sprt::acceptance);
                    if let Some(b) = &best
                        && best_inliers >= inliers
                        && shares_inliers(estimator, model, b, threshold_sq)
                    {
                        // Same basin as the best: optimising it would find the best again (at 100 % inliers
                        // every hypothesis does; this halved the solve time there).
                        continue;
                    }
                    let (mut candidate, mut candidate_score, mut candidate_inliers) =
                        (model.clone(), score, inliers);
                    if options.local_optimization {
                        stats.local_optimizations += 1;
                        let refined = estimator.refine(model, threshold_sq, deadline);
                        let (refined_score, refined_inliers) = msac_score(estimator, &refined, threshold_sq);
                        if refined_score < candidate_score {
                            (candidate, candidate_score, candidate_inliers) =
                                (refined, refined_score, refined_inliers);
                        }
                    }
                    if candidate_score >= best_score {
                        continue;
                    }
                    best = Some(candidate);
                    best_score = candidate_score;
                    best_inliers = candidate_inliers;
                    let w = best_inliers as f64 / n as f64;
                    needed = required_iterations(options.confidence, w, E::SAMPLE_SIZE, p_accept);
                }
            }
        }
    }
    if stats.stop != StopReason::TimeBudget && stats.iterations >= needed.max(options.min_iterations) {
        stats.stop = StopReason::Confident;
    }
    stats.num_inliers = best_inliers;
    stats.inlier_ratio = best_inliers as f64 / n as f64;
    stats.score = best_score;
    stats.elapsed = start.elapsed();
    (best, stats)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 2D line fitting `y = a x + b`: a second estimator that shows the loop is not specific to poses.
    struct Line {
        points: Vec<(f64, f64)>,
    }

    impl Estimator for Line {
        type Model = (f64, f64);
        const SAMPLE_SIZE: usize = 2;
        fn num_data(&self) -> usize {
            self.points.len()
        }
        fn solve(&self, sample: &[usize], models: &mut Vec<(f64, f64)>) {
            let (p, q) = (self.points[sample[0]], self.points[sample[1]]);
            if (q.0 - p.0).abs() > 1e-12 {
                let a = (q.1 - p.1) / (q.0 - p.0);
                models.push((a, p.1 - a * p.0));
            }
        }
        fn residual_sq(&self, m: &(f64, f64), i: usize) -> f64 {
            let (x, y) = self.points[i];
            (m.0 * x + m.1 - y).powi(2)
        }
        fn refine(&self, m: &(f64, f64), threshold_sq: f64, _: Option<Instant>) -> (f64, f64) {
            // Least squares on the inliers.
            let inl: Vec<_> =
                (0..self.points.len()).filter(|&i| self.residual_sq(m, i) < threshold_sq).collect();
            let k = inl.len() as f64;
            let (sx, sy) =
                inl.iter().fold((0.0, 0.0), |(a, b), &i| (a + self.points[i].0, b + self.points[i].1));
            let (mx, my) = (sx / k, sy / k);
            let (sxy, sxx) = inl.iter().fold((0.0, 0.0), |(a, b), &i| {
                let (x, y) = self.points[i];
                (a + (x - mx) * (y - my), b + (x - mx).powi(2))
            });
            let a = sxy / sxx;
            let fitted = (a, my - a * mx);
            if msac_score(self, &fitted, threshold_sq).0 < msac_score(self, m, threshold_sq).0 {
                fitted
            } else {
                *m
            }
        }
    }

    fn line_data(seed: u64, n: usize, inlier_ratio: f64) -> Line {
        let mut rng = Rng::seed_from_u64(seed);
        let points = (0..n)
            .map(|_| {
                let x = rng.uniform_in(-10.0, 10.0);
                if rng.uniform() < inlier_ratio {
                    (x, 0.5 * x - 2.0 + 0.01 * rng.normal())
                } else {
                    (x, rng.uniform_in(-20.0, 20.0))
                }
            })
            .collect();
        Line { points }
    }

    #[test]
    fn fits_a_line_through_outliers_and_is_deterministic_per_seed() {
        let data = line_data(1, 2000, 0.2);
        let options = RansacOptions { threshold: 0.05, max_duration: None, ..Default::default() };
        let (model, stats) = ransac(&data, &options);
        let (a, b) = model.expect("a line");
        assert!((a - 0.5).abs() < 1e-3 && (b + 2.0).abs() < 1e-2, "{a} {b}");
        assert_eq!(stats.stop, StopReason::Confident);
        assert!(stats.sprt_rejections > 0);
        let (again, stats_again) = ransac(&data, &options);
        assert_eq!(again, model);
        assert_eq!(stats_again.iterations, stats.iterations);
    }

    #[test]
    fn iteration_bound_is_respected() {
        let data = line_data(2, 500, 0.02);
        let options = RansacOptions {
            threshold: 0.05,
            max_iterations: 37,
            min_iterations: 0,
            max_duration: None,
            ..Default::default()
        };
        let (_, stats) = ransac(&data, &options);
        assert_eq!(stats.iterations, 37);
        assert_eq!(stats.stop, StopReason::MaxIterations);
    }

    #[test]
    fn time_bound_is_respected() {
        let data = line_data(3, 20_000, 0.001);
        let options = RansacOptions {
            threshold: 1e-6,
            max_iterations: usize::MAX,
            max_duration: Some(Duration::from_millis(30)),
            ..Default::default()
        };
        let (_, stats) = ransac(&data, &options);
        assert_eq!(stats.stop, StopReason::TimeBudget);
        // The deadline is set just before the run's own clock starts, so allow a millisecond of slack.
        assert!(stats.elapsed >= Duration::from_millis(29), "{:?}", stats.elapsed);
    }

    #[test]
    fn required_iterations_matches_the_textbook_formula() {
        // w = 0.5, m = 3: ln(0.01) / ln(1 - 0.125) = 34.5
        assert_eq!(required_iterations(0.99, 0.5, 3, 1.0), 35);
        assert_eq!(required_iterations(0.99, 1.0, 3, 1.0), 1);
        assert_eq!(required_iterations(0.99, 0.0, 3, 1.0), usize::MAX);
    }

    #[test]
    fn too_few_data_is_reported() {
        let data = Line { points: vec![(0.0, 0.0)] };
        let (model, stats) = ransac(&data, &RansacOptions::default());
        assert!(model.is_none());
        assert_eq!(stats.stop, StopReason::TooFewData);
    }
}
