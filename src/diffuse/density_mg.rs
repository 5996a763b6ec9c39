//! A preconditioner of the density system whose CG iteration count grows far slower than
//! Jacobi's as h shrinks (tests/density.rs) and whose work is on the band cells only.
//!
//! The density matrix is a polynomial in Λ = E⁻¹K: B = E q(Λ), q(λ) = 1 + τλ(s − 2λ + λ²)
//! ([`super::evolution::DensityPreconditioner`]). With A = E + aK, (I + aΛ)⁻¹ = A⁻¹E, so
//! P⁻¹ = A⁻¹ E A⁻¹ E A⁻¹ = (I + aΛ)⁻³E⁻¹ and P⁻¹B = q(Λ)/(1 + aΛ)³: its eigenvalues lie in
//! the range of r(λ) = q(λ)/(1 + aλ)³ over λ ≥ 0, whatever h, E or the band. a is chosen to
//! minimise max r / min r (≈ τ^⅓; for s = 1.6 the ratio is 4.4 at τ = 10⁻³, 5.9 at τ = 0.1,
//! 6.9 at τ = 1).
//! A⁻¹ is one symmetric V-cycle on the band: A = E + aK is a second-order operator, so
//! aggregation of 2³ cells with piecewise-constant transfer keeps the 7-point structure on every
//! level (masses summed, face coefficients summed and scaled by [`COARSE_STIFFNESS`]), and
//! red–black Gauss–Seidel smooths what the coarse level cannot see (forward before, backward
//! after the coarse correction). The cycle is a fixed symmetric positive definite operator, so
//! P⁻¹ = C E C E C is one too and plain CG applies.
//!
//! The three cycles give C r, C E C r and C E C E C r on the way, so any combination
//! P⁻¹ = c₀C + c₁CEC + CECEC costs the same three cycles. With M = C^½EC^½ it is
//! C^½ p(M) C^½, p(x) = x² + c₁x + c₀, and for exact cycles P⁻¹B has the eigenvalues of
//! r(λ) = q(λ) x p(x), x = 1/(1 + aλ). Writing p(x) = (x − x₀)² + m with m > 0 keeps P⁻¹
//! symmetric positive definite for any x₀ and any cycle (M is, whatever its largest
//! eigenvalue), and [`design`] chooses a, x₀, m to minimise max r / min r over the spectrum a
//! grid of spacing h can have, 0 ≤ λ ≤ 24/h² (Gershgorin with harmonic face means): a root of
//! p near the top of the spectrum cancels the cubic growth of q there. At τ = 10⁻³ the ratio
//! over that range falls from 4.23 (p(x) = x² with the best a for the range) to 2.66 at h = 0.3
//! and from 3.47 to 1.84 at h = 0.6 (test `designed_polynomial_lowers_the_ratio`).

use super::band::Band;
use super::grid::Grid;
use super::par::for_each_indexed;
use super::phi_band::block_members;
use std::cell::RefCell;

/// Symmetric red–black Gauss–Seidel sweeps before and after the coarse correction.
const SWEEPS: usize = 2;
/// The coarse face coefficients are this times the Galerkin sums of 2³ aggregates. With
/// piecewise-constant transfer the Galerkin coarse Laplacian is twice the rediscretised one, so
/// the coarse correction of the smooth, stiffness-dominated error is too small; scaling the
/// stiffness (not the mass) makes it about right. 0.4 was the best of 0.25–1 on the density step
/// of tests/density.rs (docs/performance.md).
const COARSE_STIFFNESS: f64 = 0.4;
/// Coarsening stops below this many cells, or when the mass dominates the level
/// (Σ face coefficients ≤ `MASS_DOMINATED` · mass on every cell), and then the coarsest level
/// gets `COARSE_SWEEPS` symmetric sweeps forward and as many backward.
const MIN_CELLS: usize = 64;
const MASS_DOMINATED: f64 = 0.25;
const COARSE_SWEEPS: usize = 2;
const _: () = assert!(COARSE_SWEEPS >= 1);
const MAX_LEVELS: usize = 12;

/// One level: (Ax)_l = mass_l x_l + Σ_f coef_lf (x_l − x_nbr(l,f)). Its cells are in colour
/// order, the red ones (i + j + k even) first, so that a Gauss–Seidel half-sweep writes one
/// slice while it reads the other: a face always joins a red and a black cell.
struct Level {
    mass: Vec<f64>,
    /// Neighbour per face, a cell of the other colour; where there is no face, the first cell
    /// of the other colour with coefficient 0 (the cell itself when there is none).
    nbr: Vec<[u32; 6]>,
    coef: Vec<[f64; 6]>,
    inv_diag: Vec<f64>,
    /// Number of red cells: they are `0..n_red`.
    n_red: usize,
    /// Coarse cell of each cell (empty on the coarsest level).
    parent: Vec<u32>,
    /// The red cells of each coarse cell, ascending: coarse cell a has
    /// `red_children[red_start[a]..red_start[a + 1]]` (empty on the coarsest level). The
    /// restriction sums them in this order, which is that of a serial pass over the red cells.
    red_start: Vec<u32>,
    red_children: Vec<u32>,
    /// Grid coordinates of each cell at this level's resolution.
    ijk: Vec<[u32; 3]>,
}

impl Level {
    fn len(&self) -> usize {
        self.mass.len()
    }

    /// The level of the cells `(mass, nbr, coef, ijk)` in any order (missing faces: the cell
    /// itself, coefficient 0), reordered by colour; returns it and `perm`, the old index of
    /// each new position.
    fn colored(
        mass: Vec<f64>,
        nbr: Vec<[u32; 6]>,
        coef: Vec<[f64; 6]>,
        ijk: Vec<[u32; 3]>,
    ) -> (Self, Vec<u32>) {
        let red = |c: &[u32; 3]| (c[0] + c[1] + c[2]).is_multiple_of(2);
        let n = mass.len();
        let mut perm: Vec<u32> = (0..n as u32).filter(|&l| red(&ijk[l as usize])).collect();
        let n_red = perm.len();
        perm.extend((0..n as u32).filter(|&l| !red(&ijk[l as usize])));
        let pos = inverse(&perm);
        let mut new_nbr = Vec::with_capacity(n);
        for (p, &l) in perm.iter().enumerate() {
            let l = l as usize;
            let missing = if p < n_red {
                if n_red < n {
                    n_red
                } else {
                    p
                }
            } else if n_red > 0 {
                0
            } else {
                p
            };
            new_nbr.push(std::array::from_fn(|f| {
                let b = nbr[l][f] as usize;
                if b == l {
                    debug_assert_eq!(coef[l][f], 0.0);
                    missing as u32
                } else {
                    debug_assert_ne!(red(&ijk[b]), p < n_red, "a face joins two colours");
                    pos[b]
                }
            }));
        }
        let mass: Vec<f64> = perm.iter().map(|&l| mass[l as usize]).collect();
        let coef: Vec<[f64; 6]> = perm.iter().map(|&l| coef[l as usize]).collect();
        let ijk = perm.iter().map(|&l| ijk[l as usize]).collect();
        let inv_diag = mass
            .iter()
            .zip(&coef)
            .map(|(m, c)| 1.0 / (m + c.iter().sum::<f64>()))
            .collect();
        let level = Level {
            mass,
            nbr: new_nbr,
            coef,
            inv_diag,
            n_red,
            parent: Vec::new(),
            red_start: Vec::new(),
            red_children: Vec::new(),
            ijk,
        };
        (level, perm)
    }

    /// One Gauss–Seidel half-sweep over the red (`red`) or the black cells for A z = r: each
    /// is solved for with its neighbours, all of the other colour, held.
    fn half_sweep(&self, red: bool, r: &[f64], z: &mut [f64]) {
        let (zr, zb) = z.split_at_mut(self.n_red);
        let (mine, other, start, off) = if red {
            (zr, &*zb, 0, self.n_red)
        } else {
            (zb, &*zr, self.n_red, 0)
        };
        if other.is_empty() {
            for_each_indexed(mine, |j, v| *v = r[start + j] * self.inv_diag[start + j]);
            return;
        }
        for_each_indexed(mine, |j, v| {
            let l = start + j;
            let (nb, cf) = (&self.nbr[l], &self.coef[l]);
            let mut s = r[l];
            for f in 0..6 {
                s += cf[f] * other[nb[f] as usize - off];
            }
            *v = s * self.inv_diag[l];
        });
    }

    /// `sweeps` forward sweeps (red, black) or backward ones (black, red): the backward sweep
    /// is the adjoint of the forward one, so forward before and backward after the coarse
    /// correction make the cycle symmetric.
    fn smooth(&self, forward: bool, sweeps: usize, r: &[f64], z: &mut [f64]) {
        for _ in 0..sweeps {
            self.half_sweep(forward, r, z);
            self.half_sweep(!forward, r, z);
        }
    }

    /// `sweeps` forward sweeps then as many backward, without the second of the two black
    /// half-sweeps that meet in the middle: it would recompute the same values from the same
    /// red cells.
    fn smooth_symmetric(&self, sweeps: usize, r: &[f64], z: &mut [f64]) {
        self.smooth(true, sweeps, r, z);
        self.half_sweep(true, r, z);
        self.smooth(false, sweeps - 1, r, z);
    }

    fn mass_dominated(&self) -> bool {
        self.mass
            .iter()
            .zip(&self.coef)
            .all(|(m, c)| c.iter().sum::<f64>() <= MASS_DOMINATED * m)
    }

    /// The coarse level of 2³ aggregates (masses summed, face coefficients summed and scaled by
    /// [`COARSE_STIFFNESS`]): sets `self.parent` and returns the coarse level.
    fn coarsen(&mut self) -> Level {
        let key = |c: &[u32; 3]| [c[2] / 2, c[1] / 2, c[0] / 2];
        let mut keys: Vec<[u32; 3]> = self.ijk.iter().map(key).collect();
        keys.sort_unstable();
        keys.dedup();
        let parent: Vec<u32> = self
            .ijk
            .iter()
            .map(|c| keys.binary_search(&key(c)).expect("own key") as u32)
            .collect();
        let nc = keys.len();
        let mut mass = vec![0.0; nc];
        let mut nbr: Vec<[u32; 6]> = (0..nc as u32).map(|a| [a; 6]).collect();
        let mut coef = vec![[0.0; 6]; nc];
        for l in 0..self.len() {
            let a = parent[l] as usize;
            mass[a] += self.mass[l];
            for f in 0..6 {
                let b = parent[self.nbr[l][f] as usize];
                if b as usize != a && self.coef[l][f] != 0.0 {
                    nbr[a][f] = b;
                    coef[a][f] += COARSE_STIFFNESS * self.coef[l][f];
                }
            }
        }
        let ijk = keys.iter().map(|k| [k[2], k[1], k[0]]).collect();
        let (coarse, perm) = Level::colored(mass, nbr, coef, ijk);
        let pos = inverse(&perm);
        self.parent = parent.iter().map(|&a| pos[a as usize]).collect();
        (self.red_start, self.red_children) =
            block_members(&self.parent[..self.n_red], coarse.len());
        coarse
    }
}

/// The inverse of a permutation: the position of each index.
fn inverse(perm: &[u32]) -> Vec<u32> {
    let mut pos = vec![0u32; perm.len()];
    for (p, &l) in perm.iter().enumerate() {
        pos[l as usize] = p as u32;
    }
    pos
}

/// The multigrid hierarchy of A = E + aK on the band and the preconditioner
/// c₀C + c₁CEC + CECEC.
pub struct Factored {
    levels: Vec<Level>,
    /// Band index of each level-0 position (level 0 is the band in colour order).
    perm: Vec<u32>,
    /// E at each level-0 position.
    e: Vec<f64>,
    /// The shift a and the polynomial p.
    pub design: Design,
    /// Scratch vectors per level: right-hand sides, corrections, products.
    work: RefCell<[Vec<Vec<f64>>; 3]>,
    /// c₀ C r + c₁ C E C r on level 0.
    acc: RefCell<Vec<f64>>,
}

impl Factored {
    /// The preconditioner of E q(Λ), q(λ) = 1 + τλ(s − 2λ + λ²), on `band`.
    pub fn new(grid: &Grid, band: &Band, tau: f64, s: f64) -> Self {
        Self::with_design(grid, band, design(tau, s, 24.0 / (grid.h * grid.h)))
    }

    /// The same with a given shift and polynomial.
    pub fn with_design(grid: &Grid, band: &Band, design: Design) -> Self {
        let scale = design.shift / (grid.h * grid.h);
        let n = band.len();
        let mut nbr = Vec::with_capacity(n);
        let mut coef = Vec::with_capacity(n);
        for l in 0..n {
            let (nb, cf) = band.faces(l);
            nbr.push(*nb);
            coef.push(cf.map(|c| c * scale));
        }
        let ijk = band
            .cells
            .iter()
            .map(|&c| grid.ijk(c).map(|v| v as u32))
            .collect();
        let (finest, perm) = Level::colored(band.e.clone(), nbr, coef, ijk);
        let mut levels = vec![finest];
        while levels.len() < MAX_LEVELS {
            let last = levels.last_mut().expect("a level");
            if last.len() < MIN_CELLS || last.mass_dominated() {
                break;
            }
            let coarse = last.coarsen();
            if coarse.len() == last.len() {
                last.parent.clear();
                last.red_start.clear();
                last.red_children.clear();
                break;
            }
            levels.push(coarse);
        }
        let zeros = || levels.iter().map(|l| vec![0.0; l.len()]).collect();
        let work = [zeros(), zeros(), zeros()];
        let e = perm.iter().map(|&l| band.e[l as usize]).collect();
        Factored {
            levels,
            perm,
            e,
            design,
            work: RefCell::new(work),
            acc: RefCell::new(vec![0.0; n]),
        }
    }

    /// Number of levels (the band is level 0).
    pub fn depth(&self) -> usize {
        self.levels.len()
    }

    /// Cells per level.
    pub fn sizes(&self) -> Vec<usize> {
        self.levels.iter().map(Level::len).collect()
    }

    /// z = C r, one symmetric V-cycle for A z = r from z = 0.
    pub fn cycle(&self, r: &[f64], z: &mut [f64]) {
        let mut work = self.work.borrow_mut();
        let [rs, zs, az] = &mut *work;
        for (v, &l) in rs[0].iter_mut().zip(&self.perm) {
            *v = r[l as usize];
        }
        self.cycle_at(0, rs, zs, az);
        for (&v, &l) in zs[0].iter().zip(&self.perm) {
            z[l as usize] = v;
        }
    }

    /// zs[0] = C_k rs[0] on level k; the slices start at level k.
    fn cycle_at(&self, k: usize, rs: &mut [Vec<f64>], zs: &mut [Vec<f64>], az: &mut [Vec<f64>]) {
        let lv = &self.levels[k];
        let (r, rs_below) = rs.split_first_mut().expect("level");
        let (z, zs_below) = zs.split_first_mut().expect("level");
        let (az, az_below) = az.split_first_mut().expect("level");
        z.iter_mut().for_each(|v| *v = 0.0);
        if k + 1 == self.levels.len() {
            lv.smooth_symmetric(COARSE_SWEEPS, r, z);
            return;
        }
        lv.smooth(true, SWEEPS, r, z);
        // The forward sweep ends on the black cells, where the residual is now zero (up to
        // rounding): restrict the red residual only.
        let nr = lv.n_red;
        for_each_indexed(&mut az[..nr], |l, v| {
            let (nb, cf) = (&lv.nbr[l], &lv.coef[l]);
            let zl = z[l];
            let mut s = lv.mass[l] * zl;
            for f in 0..6 {
                s += cf[f] * (zl - z[nb[f] as usize]);
            }
            *v = r[l] - s;
        });
        let az = &*az;
        for_each_indexed(&mut rs_below[0], |a, v| {
            let kids = &lv.red_children[lv.red_start[a] as usize..lv.red_start[a + 1] as usize];
            let mut s = 0.0;
            for &l in kids {
                s += az[l as usize];
            }
            *v = s;
        });
        self.cycle_at(k + 1, rs_below, zs_below, az_below);
        let zc = &zs_below[0];
        for_each_indexed(z, |l, v| *v += zc[lv.parent[l] as usize]);
        lv.smooth(false, SWEEPS, r, z);
    }

    /// z = (c₀C + c₁CEC + CECEC) r ≈ B⁻¹r up to the factor q(Λ)x p(x), x = (1 + aΛ)⁻¹.
    /// The three cycles run in colour order, so the band is permuted once in and once out.
    pub fn apply(&self, r: &[f64], z: &mut [f64]) {
        let mut work = self.work.borrow_mut();
        let mut acc = self.acc.borrow_mut();
        let [rs, zs, az] = &mut *work;
        let [c0, c1] = self.design.coefficients();
        for (v, &l) in rs[0].iter_mut().zip(&self.perm) {
            *v = r[l as usize];
        }
        for pass in 0..3 {
            if pass > 0 {
                let (r0, z0) = (&mut rs[0], &zs[0]);
                r0.iter_mut()
                    .zip(z0.iter().zip(&self.e))
                    .for_each(|(v, (z, e))| *v = z * e);
            }
            self.cycle_at(0, rs, zs, az);
            match pass {
                0 => acc.iter_mut().zip(&zs[0]).for_each(|(a, z)| *a = c0 * z),
                1 => acc.iter_mut().zip(&zs[0]).for_each(|(a, z)| *a += c1 * z),
                _ => {}
            }
        }
        for ((&v, a), &l) in zs[0].iter().zip(acc.iter()).zip(&self.perm) {
            z[l as usize] = v + a;
        }
    }
}

/// max r / min r over λ ≥ 0 for r(λ) = q(λ)/(1 + aλ)³ (sampled on a log grid).
pub fn factor_ratio(tau: f64, s: f64, a: f64) -> f64 {
    factor_ratio_upto(tau, s, a, f64::INFINITY)
}

/// As [`factor_ratio`] over 0 ≤ λ ≤ `lambda_max` only (the log grid from 10⁻⁶ to
/// min(`lambda_max`, 10⁸)): the spectrum of Λ on a grid of spacing h ends between 12/h² and
/// 24/h² (Gershgorin with harmonic face means).
pub fn factor_ratio_upto(tau: f64, s: f64, a: f64, lambda_max: f64) -> f64 {
    cubic_ratio_on(&samples(tau, s, lambda_max, 600), a)
}

/// (λ, q(λ)) at λ = 10⁻⁶ … min(`lambda_max`, 10⁸), `n` + 1 points evenly spaced in log λ.
fn samples(tau: f64, s: f64, lambda_max: f64, n: usize) -> Vec<(f64, f64)> {
    assert!(lambda_max > 1e-6, "spectrum samples: λ_max = {lambda_max}");
    let span = if lambda_max >= 1e8 {
        14.0
    } else {
        lambda_max.log10() + 6.0
    };
    (0..=n)
        .map(|i| {
            let l = 10f64.powf(-6.0 + span * i as f64 / n as f64);
            (l, 1.0 + tau * l * (s - 2.0 * l + l * l))
        })
        .collect()
}

/// max r / min r of r(λ) = q(λ)/(1 + aλ)³ over λ = 0 and `samples`.
fn cubic_ratio_on(samples: &[(f64, f64)], a: f64) -> f64 {
    let (mut lo, mut hi) = (1.0f64, 1.0f64);
    for &(l, q) in samples {
        let r = q / (1.0 + a * l).powi(3);
        lo = lo.min(r);
        hi = hi.max(r);
    }
    hi / lo
}

/// The shift a and the polynomial p(x) = (x − x₀)² + m of the preconditioner
/// P⁻¹ = C^½ p(M) C^½ (module docs), with the ratio max r / min r it reaches.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Design {
    pub shift: f64,
    pub x0: f64,
    pub m: f64,
    pub ratio: f64,
}

impl Design {
    /// p(x) = x², the best shift over λ ≥ 0 ([`best_shift`]): P⁻¹ = C E C E C.
    pub fn cubic(tau: f64, s: f64) -> Design {
        let shift = best_shift(tau, s);
        Design {
            shift,
            x0: 0.0,
            m: 0.0,
            ratio: factor_ratio(tau, s, shift),
        }
    }

    /// [c₀, c₁] of p(x) = x² + c₁x + c₀.
    pub fn coefficients(&self) -> [f64; 2] {
        [self.x0 * self.x0 + self.m, -2.0 * self.x0]
    }
}

/// max r / min r over 0 ≤ λ ≤ `lambda_max` (λ = 0 and the log grid of [`factor_ratio_upto`])
/// for r(λ) = q(λ) x ((x − x₀)² + m), x = 1/(1 + aλ).
pub fn design_ratio(tau: f64, s: f64, a: f64, x0: f64, m: f64, lambda_max: f64) -> f64 {
    ratio_on(&samples(tau, s, lambda_max, 600), a, x0, m)
}

fn ratio_on(samples: &[(f64, f64)], a: f64, x0: f64, m: f64) -> f64 {
    let r0 = (1.0 - x0) * (1.0 - x0) + m;
    let (mut lo, mut hi) = (r0, r0);
    for &(l, q) in samples {
        let x = 1.0 / (1.0 + a * l);
        let r = q * x * ((x - x0) * (x - x0) + m);
        lo = lo.min(r);
        hi = hi.max(r);
    }
    hi / lo
}

/// The [`Design`] with the smallest [`design_ratio`] over 0 ≤ λ ≤ `lambda_max`: Nelder–Mead in
/// (ln a, x₀, ln m) from six starts, against p(x) = x² with the best shift over the same range
/// (x₀ = m = 0), which it replaces only where it is better. Deterministic; up to 64 designs are
/// memoised, so a fixed-step run designs once (an adaptive one once per new τ).
pub fn design(tau: f64, s: f64, lambda_max: f64) -> Design {
    type Memo = std::sync::Mutex<Vec<([u64; 3], Design)>>;
    static MEMO: std::sync::OnceLock<Memo> = std::sync::OnceLock::new();
    let key = [tau.to_bits(), s.to_bits(), lambda_max.to_bits()];
    let memo = MEMO.get_or_init(Default::default);
    if let Some(d) = memo.lock().expect("memo").iter().find(|(k, _)| *k == key) {
        return d.1;
    }
    let c = tau.cbrt();
    let grid = samples(tau, s, lambda_max, 600);
    let (ratio, shift) = (0..=80)
        .map(|i| c * 4f64.powf(-1.0 + 2.0 * i as f64 / 80.0))
        .map(|a| (cubic_ratio_on(&grid, a), a))
        .fold((f64::INFINITY, c), |b, x| if x.0 < b.0 { x } else { b });
    let cubic = Design {
        shift,
        x0: 0.0,
        m: 0.0,
        ratio,
    };
    let mut best = cubic;
    let f = |p: &[f64; 3]| ratio_on(&grid, p[0].exp(), p[1], p[2].exp());
    for a in [0.3 * c, c] {
        for x0 in [0.0, 0.1, 0.3] {
            let (p, r) = nelder_mead(&f, [a.ln(), x0, 0.01f64.ln()], [0.5, 0.1, 1.0]);
            // m > 0 keeps P⁻¹ definite; an underflowed m or a non-finite point is refused.
            let ok = p[2].exp() > 0.0 && p.iter().all(|v| v.is_finite());
            if ok && r < best.ratio {
                best = Design {
                    shift: p[0].exp(),
                    x0: p[1],
                    m: p[2].exp(),
                    ratio: r,
                };
            }
        }
    }
    // The objective sees 601 samples: a design whose near-root fell between two of them would
    // score better than it is. Check it on a grid ten times finer, else keep the cubic.
    if best.m > 0.0 {
        let fine = ratio_on(
            &samples(tau, s, lambda_max, 6000),
            best.shift,
            best.x0,
            best.m,
        );
        if fine.is_nan() || fine > 1.05 * best.ratio {
            best = cubic;
        }
    }
    let mut memo = memo.lock().expect("memo");
    if memo.len() >= 64 {
        memo.clear();
    }
    memo.push((key, best));
    best
}

/// Nelder–Mead (reflection 1, expansion 2, contraction ½, shrink ½) from `start` with the
/// initial simplex steps `step`; at most 3000 iterations or until the values agree to 10⁻¹².
fn nelder_mead(f: &dyn Fn(&[f64; 3]) -> f64, start: [f64; 3], step: [f64; 3]) -> ([f64; 3], f64) {
    let mut pts: Vec<([f64; 3], f64)> = (0..4)
        .map(|i| {
            let mut p = start;
            if i > 0 {
                p[i - 1] += step[i - 1];
            }
            (p, f(&p))
        })
        .collect();
    let comb = |a: &[f64; 3], b: &[f64; 3], t: f64| -> [f64; 3] {
        [0, 1, 2].map(|k| a[k] + t * (b[k] - a[k]))
    };
    for _ in 0..3000 {
        pts.sort_by(|a, b| a.1.total_cmp(&b.1));
        if pts[3].1 - pts[0].1 <= 1e-12 * pts[0].1.abs() {
            break;
        }
        let centre = [0, 1, 2].map(|k| (pts[0].0[k] + pts[1].0[k] + pts[2].0[k]) / 3.0);
        let worst = pts[3];
        let refl = comb(&centre, &worst.0, -1.0);
        let fr = f(&refl);
        if fr < pts[0].1 {
            let exp = comb(&centre, &worst.0, -2.0);
            let fe = f(&exp);
            pts[3] = if fe < fr { (exp, fe) } else { (refl, fr) };
        } else if fr < pts[2].1 {
            pts[3] = (refl, fr);
        } else {
            let (con, fc) = if fr < worst.1 {
                let p = comb(&centre, &worst.0, -0.5);
                (p, f(&p))
            } else {
                let p = comb(&centre, &worst.0, 0.5);
                (p, f(&p))
            };
            if fc < worst.1.min(fr) {
                pts[3] = (con, fc);
            } else {
                let b = pts[0].0;
                for p in pts.iter_mut().skip(1) {
                    p.0 = comb(&b, &p.0, 0.5);
                    p.1 = f(&p.0);
                }
            }
        }
    }
    pts.sort_by(|a, b| a.1.total_cmp(&b.1));
    (pts[0].0, pts[0].1)
}

/// The shift a in [τ^⅓/4, 4τ^⅓] that minimises [`factor_ratio`].
pub fn best_shift(tau: f64, s: f64) -> f64 {
    let c = tau.cbrt();
    (0..=80)
        .map(|i| c * 4f64.powf(-1.0 + 2.0 * i as f64 / 80.0))
        .map(|a| (factor_ratio(tau, s, a), a))
        .fold((f64::INFINITY, c), |b, x| if x.0 < b.0 { x } else { b })
        .1
}

#[cfg(test)]
mod tests {
    use super::*;

    /// u·Pv = v·Pu and u·Pu > 0 on four seeded random pairs.
    fn check_spd(f: &Factored, n: usize) {
        let mut rng = crate::rng::SplitMix64::new(5);
        let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
        for _ in 0..4 {
            let u: Vec<f64> = (0..n).map(|_| rng.range(-1.0, 1.0)).collect();
            let v: Vec<f64> = (0..n).map(|_| rng.range(-1.0, 1.0)).collect();
            let (mut mu, mut mv) = (vec![0.0; n], vec![0.0; n]);
            f.apply(&u, &mut mu);
            f.apply(&v, &mut mv);
            let (a, b) = (dot(&mu, &v), dot(&u, &mv));
            let scale = dot(&mu, &mu).sqrt() * dot(&v, &v).sqrt();
            assert!((a - b).abs() <= 1e-12 * scale, "{a} vs {b}");
            assert!(dot(&mu, &u) > 0.0 && dot(&mv, &v) > 0.0);
        }
    }

    /// The band of E = scale·v(d) + 10⁻⁶ where v(d) > 10⁻³ (0 elsewhere), d the signed distance
    /// inside the sphere of `radius`, in the box [−half, half]³ at spacing h.
    fn radial_band(
        half: f64,
        radius: f64,
        h: f64,
        scale: f64,
        v: impl Fn(f64) -> f64 + Sync,
    ) -> (Grid, Band) {
        let g = Grid::from_box([-half; 3], [half; 3], h).unwrap();
        let e: Vec<f64> = g.sample(|x| {
            let val = v(radius - (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt());
            if val > 1e-3 {
                scale * val + 1e-6
            } else {
                0.0
            }
        });
        let band = Band::new(&g, &e);
        (g, band)
    }

    fn shell(h: f64) -> (Grid, Band) {
        radial_band(3.0, 2.0, h, 1.0, |d| (-d * d / 0.3).exp())
    }

    /// The factored preconditioner is symmetric and positive definite on a band with walls.
    #[test]
    fn factored_preconditioner_is_spd() {
        let (g, band) = shell(0.3);
        let f = Factored::new(&g, &band, 1e-2, 1.6);
        assert!(f.depth() > 2, "levels {:?}", f.sizes());
        check_spd(&f, band.len());
    }

    /// `apply` is c₀ C r + c₁ C E C r + C E C E C r built from single cycles (bitwise: the same
    /// operations in the same order), with the designed c₀, c₁ ≠ 0.
    #[test]
    fn apply_is_the_designed_combination_of_cycles() {
        let (g, band) = shell(0.3);
        let f = Factored::new(&g, &band, 1e-3, 1.6);
        let [c0, c1] = f.design.coefficients();
        assert!(c0 > 0.0 && c1 < 0.0, "{:?}", f.design);
        let n = band.len();
        let mut rng = crate::rng::SplitMix64::new(7);
        let r: Vec<f64> = (0..n).map(|_| rng.range(-1.0, 1.0)).collect();
        let times_e =
            |z: &[f64]| -> Vec<f64> { z.iter().zip(&band.e).map(|(z, e)| z * e).collect() };
        let (mut z1, mut z2, mut z3) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        f.cycle(&r, &mut z1);
        f.cycle(&times_e(&z1), &mut z2);
        f.cycle(&times_e(&z2), &mut z3);
        let want: Vec<f64> = (0..n).map(|l| z3[l] + (c0 * z1[l] + c1 * z2[l])).collect();
        let mut got = vec![0.0; n];
        f.apply(&r, &mut got);
        assert_eq!(got, want);
    }

    /// The same when coarsening stops because the mass dominates (τ = 10⁻⁷, a small shift:
    /// levels 5832, 824).
    #[test]
    fn factored_preconditioner_is_spd_with_a_mass_dominated_coarsest_level() {
        let (g, band) = shell(0.3);
        let d = design(1e-7, 1.6, 24.0 / (0.3 * 0.3));
        let f = Factored::with_design(
            &g,
            &band,
            Design {
                shift: best_shift(1e-7, 1.6),
                ..d
            },
        );
        let last = f.levels.last().unwrap();
        assert!(f.depth() >= 2, "levels {:?}", f.sizes());
        assert!(
            last.mass_dominated() && last.len() >= MIN_CELLS,
            "{:?}",
            f.sizes()
        );
        check_spd(&f, band.len());
    }

    /// The density shell of a sphere of radius 4 at κ = h: E = e_κ of the tanh profile
    /// (∝ sech⁴(d/(√2κ))/κ), cut at 10⁻³ of its peak, plus ξ = 10⁻⁶.
    fn thin_shell(h: f64) -> (Grid, Band) {
        radial_band(6.0, 4.0, h, 1.0 / h, |d| {
            let c = (d / (2f64.sqrt() * h)).cosh();
            1.0 / (c * c * c * c)
        })
    }

    /// Preconditioned CG iterations for B x = b to `tol` relative residual from x = 0.
    fn cg_iterations(
        b_op: &dyn Fn(&[f64], &mut [f64]),
        pre: &dyn Fn(&[f64], &mut [f64]),
        b: &[f64],
        tol: f64,
    ) -> usize {
        let n = b.len();
        let dot = |u: &[f64], v: &[f64]| u.iter().zip(v).map(|(a, b)| a * b).sum::<f64>();
        let (mut r, mut z, mut ap) = (b.to_vec(), vec![0.0; n], vec![0.0; n]);
        pre(&r, &mut z);
        let mut p = z.clone();
        let mut rz = dot(&r, &z);
        let bn = dot(b, b).sqrt();
        for it in 1..=500 {
            b_op(&p, &mut ap);
            let alpha = rz / dot(&p, &ap);
            r.iter_mut().zip(&ap).for_each(|(r, q)| *r -= alpha * q);
            if dot(&r, &r).sqrt() <= tol * bn {
                return it;
            }
            pre(&r, &mut z);
            let rz_new = dot(&r, &z);
            let beta = rz_new / rz;
            rz = rz_new;
            p.iter_mut().zip(&z).for_each(|(p, z)| *p = z + beta * *p);
        }
        500
    }

    /// The density matrix of κ = h shells at h = 0.6, 0.3, 0.15 (τ = 10⁻³), CG to 10⁻⁸ from
    /// zero with P⁻¹ = C E C E C for C the V-cycle and for C = (E + aK)⁻¹ solved to 10⁻¹²: how
    /// much of the growth of the iteration count with 1/h is the cycle's and how much the
    /// spectrum's (`best_ratio_over_the_grids_spectrum_grows_as_h_falls`), for p(x) = x² and for
    /// the designed polynomial. Measured: p(x) = x², V-cycle 17, 20, 24, exact factor 17, 18,
    /// 20; designed, V-cycle 10, 15, 22, exact factor 10, 14, 16.
    #[test]
    fn v_cycle_costs_few_iterations_over_the_exact_factor() {
        let (tau, s) = (1e-3, 1.6);
        let mut counts = Vec::new();
        for h in [0.6, 0.3, 0.15] {
            let (g, band) = thin_shell(h);
            let n = band.len();
            let e = band.e.clone();
            let b_op = |x: &[f64], y: &mut [f64]| {
                let lx = band.lambda(x);
                let llx = band.lambda(&lx);
                let q: Vec<f64> = (0..n).map(|i| s * x[i] - 2.0 * lx[i] + llx[i]).collect();
                band.k_apply(&q, y);
                for i in 0..n {
                    y[i] = e[i] * x[i] + tau * y[i];
                }
            };
            let count = |design: Design| {
                let f = Factored::with_design(&g, &band, design);
                let [c0, c1] = design.coefficients();
                // A = E + aK, the operator the cycle approximates (level 0 of the hierarchy).
                let a = f.design.shift;
                let a_op = |x: &[f64], y: &mut [f64]| {
                    band.k_apply(x, y);
                    for i in 0..n {
                        y[i] = e[i] * x[i] + a * y[i];
                    }
                };
                let exact_c = |r: &[f64], z: &mut [f64]| {
                    // CG for A z = r preconditioned by the V-cycle, to 10⁻¹².
                    let (mut x, mut rr, mut zz, mut ap) =
                        (vec![0.0; n], r.to_vec(), vec![0.0; n], vec![0.0; n]);
                    let dot =
                        |u: &[f64], v: &[f64]| u.iter().zip(v).map(|(a, b)| a * b).sum::<f64>();
                    let rn0 = dot(r, r).sqrt();
                    f.cycle(&rr, &mut zz);
                    let mut p = zz.clone();
                    let mut rz = dot(&rr, &zz);
                    for _ in 0..200 {
                        a_op(&p, &mut ap);
                        let alpha = rz / dot(&p, &ap);
                        x.iter_mut().zip(&p).for_each(|(x, p)| *x += alpha * p);
                        rr.iter_mut().zip(&ap).for_each(|(r, q)| *r -= alpha * q);
                        if dot(&rr, &rr).sqrt() <= 1e-12 * rn0 {
                            break;
                        }
                        f.cycle(&rr, &mut zz);
                        let rz_new = dot(&rr, &zz);
                        let beta = rz_new / rz;
                        rz = rz_new;
                        p.iter_mut().zip(&zz).for_each(|(p, z)| *p = z + beta * *p);
                    }
                    z.copy_from_slice(&x);
                };
                // c₀A⁻¹r + c₁A⁻¹EA⁻¹r + A⁻¹EA⁻¹EA⁻¹r.
                let exact = |r: &[f64], z: &mut [f64]| {
                    let (mut t, mut acc) = (vec![0.0; n], vec![0.0; n]);
                    exact_c(r, z);
                    for pass in 1..3 {
                        let c = if pass == 1 { c0 } else { c1 };
                        acc.iter_mut().zip(z.iter()).for_each(|(a, z)| *a += c * z);
                        t.iter_mut()
                            .zip(z.iter().zip(&e))
                            .for_each(|(t, (z, e))| *t = z * e);
                        exact_c(&t, z);
                    }
                    z.iter_mut().zip(&acc).for_each(|(z, a)| *z += a);
                };
                let mut rng = crate::rng::SplitMix64::new(11);
                let rhs: Vec<f64> = (0..n).map(|l| e[l] * rng.range(-1.0, 1.0)).collect();
                let v = cg_iterations(&b_op, &|r, z| f.apply(r, z), &rhs, 1e-8);
                let x = cg_iterations(&b_op, &exact, &rhs, 1e-8);
                (v, x)
            };
            let designed = design(tau, s, 24.0 / (h * h));
            let (v, x) = count(designed);
            let (vc, xc) = count(Design::cubic(tau, s));
            println!(
                "h = {h}: {n} cells; designed p: V-cycle {v}, exact factor {x}; \
                 p(x) = x²: V-cycle {vc}, exact factor {xc} CG iterations"
            );
            counts.push([v, x, vc, xc]);
        }
        // The cycle costs at most 30 % more iterations than the exact factor of the cubic (it
        // may tie or, being another operator, do better) and 40 % more than that of the
        // designed polynomial, whose root near the top of the spectrum asks more of the cycle
        // (at h = 0.15 the cycle, not the spectrum, is what bounds it).
        for c in &counts {
            assert!(
                c[3] <= c[2] + 1 && c[2] as f64 <= 1.3 * c[3] as f64,
                "{counts:?}"
            );
            assert!(
                c[1] <= c[0] + 1 && c[0] as f64 <= 1.4 * c[1] as f64,
                "{counts:?}"
            );
        }
        // The cubic's exact factor grows by at most 1.2× per halving of h, about what the
        // spectrum alone gives (test above).
        for w in counts.windows(2) {
            assert!(w[1][3] as f64 <= 1.2 * w[0][3] as f64, "{counts:?}");
        }
        // The designed polynomial saves at least a fifth of the cycle's iterations at
        // h = 0.6 and 0.3, and never costs more.
        for (k, c) in counts.iter().enumerate() {
            assert!(c[0] <= c[2], "{counts:?}");
            if k < 2 {
                assert!(c[0] as f64 <= 0.8 * c[2] as f64, "{counts:?}");
            }
        }
    }

    /// The largest eigenvalue of Λ = E⁻¹K on `band` by power iteration (Λ is similar to the
    /// symmetric E^{-½}KE^{-½}, so the Rayleigh quotient ⟨Ku, u⟩/⟨Eu, u⟩ converges to it).
    fn lambda_max(band: &Band) -> f64 {
        let n = band.len();
        let mut rng = crate::rng::SplitMix64::new(3);
        let mut u: Vec<f64> = (0..n).map(|_| rng.range(-1.0, 1.0)).collect();
        let mut ku = vec![0.0; n];
        let mut rq = 0.0;
        for _ in 0..400 {
            band.k_apply(&u, &mut ku);
            let num: f64 = u.iter().zip(&ku).map(|(a, b)| a * b).sum();
            let den: f64 = u.iter().zip(&band.e).map(|(a, e)| a * a * e).sum();
            rq = num / den;
            let norm = ku.iter().map(|v| v * v).sum::<f64>().sqrt();
            u.iter_mut()
                .zip(&ku)
                .zip(&band.e)
                .for_each(|((u, k), e)| *u = k / e / norm);
        }
        rq
    }

    /// Over the spectrum a grid has (λ ≤ λ_max of the κ = h shell, by power iteration) the best
    /// ratio of any shift grows as h falls, towards the whole-line ratio: even with exact
    /// cycles, CG needs more iterations at κ = h = 0.3 than at 0.6. Measured (τ = 10⁻³):
    /// λ_max h² = 10.9 at h = 0.6, 0.3, 0.15 and best ratios 2.58, 3.90, 4.30; 4.41 on the whole
    /// line.
    #[test]
    fn best_ratio_over_the_grids_spectrum_grows_as_h_falls() {
        let (tau, s) = (1e-3f64, 1.6);
        let c = tau.cbrt();
        let best = |lmax: f64| {
            (0..=200)
                .map(|i| c * 4f64.powf(-2.0 + 4.0 * i as f64 / 200.0))
                .map(|a| factor_ratio_upto(tau, s, a, lmax))
                .fold(f64::INFINITY, f64::min)
        };
        let whole = factor_ratio(tau, s, best_shift(tau, s));
        let mut r = Vec::new();
        for h in [0.6f64, 0.3, 0.15] {
            let (_, band) = thin_shell(h);
            let lm = lambda_max(&band);
            // Gershgorin with harmonic face means: λ ≤ 24/h².
            assert!(lm > 0.0 && lm <= 24.0 / (h * h), "h = {h}: λ_max {lm}");
            let b = best(lm);
            println!("h = {h}: λ_max h² = {:.2}, best ratio {b:.3}", lm * h * h);
            r.push(b);
        }
        println!("whole line {whole:.3}");
        assert!(
            r[0] < r[1] && r[1] < r[2] && r[2] <= whole + 1e-9,
            "{r:?} {whole}"
        );
        assert!(r[0] < 0.75 * whole, "{r:?} {whole}");
        assert!((whole - 4.41).abs() < 0.01, "{whole}");
    }

    /// The designed polynomial lowers the ratio of p(x) = x² with the best shift over the same
    /// spectrum, 0 ≤ λ ≤ 24/h², by at least a fifth at τ from 10⁻³ to 0.1 and h = 0.6, 0.3;
    /// and it is no worse than an independent minimisation (SciPy's Nelder–Mead from 12 starts):
    /// 1.84, 2.66 at τ = 10⁻³; 2.44, 3.31 at 10⁻²; 3.29, 4.53 at 0.1 (ours: 4.29).
    #[test]
    fn designed_polynomial_lowers_the_ratio() {
        let expect = [
            (1e-3, 0.6, 1.84),
            (1e-3, 0.3, 2.66),
            (1e-2, 0.6, 2.44),
            (1e-2, 0.3, 3.31),
            (0.1, 0.6, 3.29),
            (0.1, 0.3, 4.53),
        ];
        for (tau, h, want) in expect {
            let lmax = 24.0 / (h * h);
            let d = design(tau, 1.6, lmax);
            let cubic = (0..=200)
                .map(|i| tau.cbrt() * 4f64.powf(-2.0 + 4.0 * i as f64 / 200.0))
                .map(|a| factor_ratio_upto(tau, 1.6, a, lmax))
                .fold(f64::INFINITY, f64::min);
            println!("τ = {tau}, h = {h}: {d:?}, p(x) = x²: {cubic:.3}");
            assert!(d.m > 0.0 && d.shift > 0.0, "{d:?}");
            let check = design_ratio(tau, 1.6, d.shift, d.x0, d.m, lmax);
            assert_eq!(check, d.ratio);
            assert!(d.ratio <= 1.01 * want, "τ = {tau}, h = {h}: {d:?}");
            assert!(
                d.ratio < 0.8 * cubic,
                "τ = {tau}, h = {h}: {d:?} against {cubic}"
            );
        }
    }

    /// q(λ)/(1 + aλ)³ with the chosen a stays within a factor 7 for τ from 10⁻⁴ to 1.
    #[test]
    fn shift_bounds_the_factor_ratio() {
        for tau in [1e-4, 1e-3, 1e-2, 1e-1, 1.0] {
            let a = best_shift(tau, 1.6);
            let r = factor_ratio(tau, 1.6, a);
            assert!(r < 7.0, "τ = {tau}: a = {a}, ratio {r}");
            assert!(r <= factor_ratio(tau, 1.6, tau.cbrt()) + 1e-12);
        }
    }
}
