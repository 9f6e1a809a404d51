//! Small bounded optimisers: grid + golden section in one dimension, and a box-projected
//! Levenberg–Marquardt for a few parameters over a residual vector.

/// Minimise `f` over `grid`, then refine by golden section between the best point's
/// neighbours. Returns `(x, f(x))`.
pub fn grid_golden(grid: &[f64], iters: usize, f: impl FnMut(f64) -> f64) -> (f64, f64) {
    grid_golden_unless(grid, iters, None, f)
}

/// [`grid_golden`], without the refinement when the best grid point is the first one and is
/// `unchanged`, the value the model already has (an effect absent at the grid's low end:
/// moving away from it is no better than staying). A value inside the grid (an offset of 0
/// between negative and positive ones) is refined as usual.
pub fn grid_golden_unless(
    grid: &[f64],
    iters: usize,
    unchanged: Option<f64>,
    mut f: impl FnMut(f64) -> f64,
) -> (f64, f64) {
    let values: Vec<f64> = grid.iter().map(|&x| f(x)).collect();
    let mut best = 0;
    for (i, v) in values.iter().enumerate() {
        if *v < values[best] {
            best = i;
        }
    }
    if grid.len() < 2 || (best == 0 && unchanged == Some(grid[0])) {
        return (
            grid.first().copied().unwrap_or(0.0),
            values.first().copied().unwrap_or(f64::INFINITY),
        );
    }
    let a = grid[best.saturating_sub(1)];
    let b = grid[(best + 1).min(grid.len() - 1)];
    let (x, fx) = golden(a, b, iters, &mut f);
    if fx < values[best] {
        (x, fx)
    } else {
        (grid[best], values[best])
    }
}

/// Golden-section search on `[a, b]`.
pub fn golden(mut a: f64, mut b: f64, iters: usize, f: &mut impl FnMut(f64) -> f64) -> (f64, f64) {
    let r = 0.5 * (5f64.sqrt() - 1.0);
    let mut c = b - r * (b - a);
    let mut d = a + r * (b - a);
    let mut fc = f(c);
    let mut fd = f(d);
    for _ in 0..iters {
        if fc < fd {
            b = d;
            d = c;
            fd = fc;
            c = b - r * (b - a);
            fc = f(c);
        } else {
            a = c;
            c = d;
            fc = fd;
            d = a + r * (b - a);
            fd = f(d);
        }
    }
    if fc < fd { (c, fc) } else { (d, fd) }
}

/// Box bounds and scales for [`levenberg_marquardt`].
#[derive(Debug, Clone, PartialEq)]
pub struct Boxed {
    /// Lower bounds.
    pub lo: Vec<f64>,
    /// Upper bounds.
    pub hi: Vec<f64>,
    /// Typical magnitudes (finite-difference steps are 1e-3 of these).
    pub scale: Vec<f64>,
}

/// Solves `a·x = b` by nalgebra's LU decomposition with partial pivoting (the Gaussian
/// elimination this was first written as); `None` when `a` is singular or the solution is not
/// finite.
pub fn solve(a: Vec<Vec<f64>>, b: Vec<f64>) -> Option<Vec<f64>> {
    let n = b.len();
    let a = nalgebra::DMatrix::from_fn(n, n, |i, j| a[i][j]);
    let x = a.lu().solve(&nalgebra::DVector::from_vec(b))?;
    x.iter()
        .all(|v| v.is_finite())
        .then(|| x.as_slice().to_vec())
}

/// Minimise the sum of squares of `residuals(x, out)` inside a box. Returns `(x, sse)`.
/// `budget` caps the number of residual evaluations.
pub fn levenberg_marquardt(
    x0: &[f64],
    bounds: &Boxed,
    budget: usize,
    mut residuals: impl FnMut(&[f64], &mut Vec<f64>),
) -> (Vec<f64>, f64) {
    let p = x0.len();
    let mut x = x0.to_vec();
    clamp_to(bounds, &mut x);
    let mut r = Vec::new();
    residuals(&x, &mut r);
    let sse: f64 = r.iter().map(|v| v * v).sum();
    if p == 0 {
        return (x, sse);
    }
    let mut lm = LmState {
        x,
        r,
        sse,
        lambda: 1e-2,
        evals: 1,
        trial: Vec::new(),
    };
    let mut cols: Vec<Vec<f64>> = vec![Vec::new(); p];
    while lm.evals + p < budget {
        lm.evals += jacobian(&lm.x, &lm.r, bounds, &mut residuals, &mut cols);
        let (jtj, jtr) = normal_equations(&cols, &lm.r);
        if !lm.damped_step(&jtj, &jtr, bounds, budget, &mut residuals) {
            break;
        }
    }
    (lm.x, lm.sse)
}

/// Clamps each of `x` into its box.
fn clamp_to(bounds: &Boxed, x: &mut [f64]) {
    for i in 0..x.len() {
        x[i] = x[i].clamp(bounds.lo[i], bounds.hi[i]);
    }
}

/// The Jacobian of the residuals at `x` (residuals `r`) by forward differences, a step of
/// 1e-3 of each parameter's scale (backwards where forwards leaves the box), column by column
/// into `cols`. Returns the residual evaluations it made.
fn jacobian(
    x: &[f64],
    r: &[f64],
    bounds: &Boxed,
    residuals: &mut impl FnMut(&[f64], &mut Vec<f64>),
    cols: &mut [Vec<f64>],
) -> usize {
    for i in 0..x.len() {
        let mut h = 1e-3 * bounds.scale[i];
        let mut xp = x.to_vec();
        if xp[i] + h > bounds.hi[i] {
            h = -h;
        }
        xp[i] += h;
        residuals(&xp, &mut cols[i]);
        for (c, r0) in cols[i].iter_mut().zip(r) {
            *c = (*c - r0) / h;
        }
    }
    x.len()
}

/// `(JᵀJ, Jᵀr)` from the Jacobian's columns `cols` and the residuals `r`.
fn normal_equations(cols: &[Vec<f64>], r: &[f64]) -> (Vec<Vec<f64>>, Vec<f64>) {
    let p = cols.len();
    let mut jtj = vec![vec![0.0; p]; p];
    let mut jtr = vec![0.0; p];
    for i in 0..p {
        for k in i..p {
            let s: f64 = cols[i].iter().zip(&cols[k]).map(|(a, b)| a * b).sum();
            jtj[i][k] = s;
            jtj[k][i] = s;
        }
        jtr[i] = cols[i].iter().zip(r).map(|(a, b)| a * b).sum();
    }
    (jtj, jtr)
}

/// Where [`levenberg_marquardt`] stands: the point, its residuals and their sum of squares,
/// the damping, the evaluations spent, and a buffer for a trial point's residuals.
struct LmState {
    x: Vec<f64>,
    r: Vec<f64>,
    sse: f64,
    lambda: f64,
    evals: usize,
    trial: Vec<f64>,
}

impl LmState {
    /// Up to six damped Gauss–Newton steps from the normal equations `jtj`, `jtr`, the damping
    /// raised after each that does not lower the sum of squares; the first that does is taken
    /// and the damping lowered. True when it was taken and still made progress (a relative
    /// gain over 1e-7 and a move over 1e-5 of some parameter's scale).
    fn damped_step(
        &mut self,
        jtj: &[Vec<f64>],
        jtr: &[f64],
        bounds: &Boxed,
        budget: usize,
        residuals: &mut impl FnMut(&[f64], &mut Vec<f64>),
    ) -> bool {
        let p = jtr.len();
        let mut tries = 0;
        while tries < 6 && self.evals < budget {
            tries += 1;
            let mut a = jtj.to_vec();
            for i in 0..p {
                a[i][i] += self.lambda * jtj[i][i].max(1e-12) + 1e-15;
            }
            let Some(delta) = solve(a, jtr.iter().map(|v| -v).collect()) else {
                self.lambda *= 10.0;
                continue;
            };
            let mut xn: Vec<f64> = self.x.iter().zip(&delta).map(|(a, b)| a + b).collect();
            clamp_to(bounds, &mut xn);
            residuals(&xn, &mut self.trial);
            self.evals += 1;
            let s: f64 = self.trial.iter().map(|v| v * v).sum();
            if s < self.sse {
                let rel = (self.sse - s) / self.sse.max(1e-300);
                let moved = xn
                    .iter()
                    .zip(&self.x)
                    .zip(&bounds.scale)
                    .any(|((a, b), sc)| (a - b).abs() > 1e-5 * sc);
                self.x = xn;
                std::mem::swap(&mut self.r, &mut self.trial);
                self.sse = s;
                self.lambda = (self.lambda / 4.0).max(1e-9);
                return rel > 1e-7 && moved;
            }
            self.lambda *= 8.0;
        }
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_refinement_is_skipped_only_at_an_unchanged_low_end() {
        let mut calls = 0;
        let (x, _) = grid_golden_unless(&[0.0, 1.0, 2.0], 8, Some(0.0), |x| {
            calls += 1;
            x * x + 0.1
        });
        assert_eq!((x, calls), (0.0, 3));
        // An unchanged value in the middle of the grid is refined: the optimum at -0.02 is
        // found between the grid points.
        let (x, _) = grid_golden_unless(&[-0.1, -0.05, 0.0, 0.05, 0.1], 30, Some(0.0), |x| {
            (x + 0.02) * (x + 0.02)
        });
        assert!((x + 0.02).abs() < 1e-4, "{x}");
    }

    #[test]
    fn golden_finds_a_parabola_minimum() {
        let (x, fx) = grid_golden(&[0.0, 1.0, 2.0, 3.0, 4.0], 40, |x| (x - 2.7).powi(2) + 1.0);
        assert!((x - 2.7).abs() < 1e-6, "{x}");
        assert!((fx - 1.0).abs() < 1e-9);
    }

    #[test]
    fn grid_escapes_a_local_minimum() {
        // Local minimum near 0.5, global one near 3.5.
        let f = |x: f64| ((x - 0.5).powi(2)).min((x - 3.5).powi(2) - 0.5);
        let grid: Vec<f64> = (0..9).map(|i| i as f64 * 0.5).collect();
        let (x, _) = grid_golden(&grid, 40, f);
        assert!((x - 3.5).abs() < 1e-4, "{x}");
    }

    /// The Gaussian elimination with partial pivoting `solve` was before nalgebra.
    fn reference_solve(mut a: Vec<Vec<f64>>, mut b: Vec<f64>) -> Option<Vec<f64>> {
        let n = b.len();
        for col in 0..n {
            let piv = (col..n).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
            if a[piv][col].abs() < 1e-300 {
                return None;
            }
            a.swap(col, piv);
            b.swap(col, piv);
            for row in col + 1..n {
                let f = a[row][col] / a[col][col];
                for k in col..n {
                    a[row][k] -= f * a[col][k];
                }
                b[row] -= f * b[col];
            }
        }
        let mut x = vec![0.0; n];
        for row in (0..n).rev() {
            let s: f64 = (row + 1..n).map(|k| a[row][k] * x[k]).sum();
            x[row] = (b[row] - s) / a[row][row];
        }
        Some(x)
    }

    /// Damped normal equations as Levenberg–Marquardt makes them (columns of very different
    /// scales, damping from 1e-9 to 1e2): the same solution as the hand-written elimination to
    /// 1e-9 relative; a singular matrix has none.
    #[test]
    fn solve_agrees_with_gaussian_elimination() {
        let mut rng = crate::rng::Rng::new(11);
        let mut worst: f64 = 0.0;
        for case in 0..400 {
            let p = 1 + case % 8;
            let rows = p + rng.below(40);
            let scale: Vec<f64> = (0..p).map(|_| 10f64.powf(rng.uniform(-3.0, 3.0))).collect();
            let j: Vec<Vec<f64>> = (0..rows)
                .map(|_| (0..p).map(|k| scale[k] * rng.normal()).collect())
                .collect();
            let lambda = 10f64.powf(rng.uniform(-9.0, 2.0));
            let mut a = vec![vec![0.0; p]; p];
            for i in 0..p {
                for k in 0..p {
                    a[i][k] = j.iter().map(|r| r[i] * r[k]).sum();
                }
            }
            for i in 0..p {
                a[i][i] += lambda * a[i][i].max(1e-12) + 1e-15;
            }
            let b: Vec<f64> = (0..p).map(|_| rng.normal()).collect();
            let want = reference_solve(a.clone(), b.clone()).unwrap();
            let got = solve(a, b).unwrap();
            let norm = want.iter().map(|v| v * v).sum::<f64>().sqrt();
            let diff = got
                .iter()
                .zip(&want)
                .map(|(g, w)| (g - w).powi(2))
                .sum::<f64>()
                .sqrt();
            worst = worst.max(diff / norm);
        }
        assert!(worst < 1e-9, "worst relative difference {worst:e}");
        let singular = vec![vec![1.0, 2.0], vec![2.0, 4.0]];
        assert_eq!(solve(singular.clone(), vec![1.0, 1.0]), None);
        assert_eq!(reference_solve(singular, vec![1.0, 1.0]), None);
    }

    #[test]
    fn lm_fits_an_exponential_and_respects_bounds() {
        let t: Vec<f64> = (0..50).map(|i| i as f64 * 0.1).collect();
        let y: Vec<f64> = t.iter().map(|t| 2.0 * (-0.7 * t).exp()).collect();
        let res = |x: &[f64], out: &mut Vec<f64>| {
            out.clear();
            out.extend(t.iter().zip(&y).map(|(t, y)| x[0] * (-x[1] * t).exp() - y));
        };
        let b = Boxed {
            lo: vec![0.0, 0.0],
            hi: vec![10.0, 10.0],
            scale: vec![1.0, 1.0],
        };
        let (x, sse) = levenberg_marquardt(&[1.0, 0.2], &b, 200, res);
        assert!(
            (x[0] - 2.0).abs() < 1e-4 && (x[1] - 0.7).abs() < 1e-4,
            "{x:?}"
        );
        assert!(sse < 1e-8);
        let tight = Boxed {
            lo: vec![0.0, 0.0],
            hi: vec![1.5, 10.0],
            scale: vec![1.0, 1.0],
        };
        let (x, _) = levenberg_marquardt(&[1.0, 0.2], &tight, 200, res);
        assert!(x[0] <= 1.5 + 1e-12);
    }
}
