/* MOCA kernels: the lattice run-length predictive, the run-length filter and its adjoint, and the smoother
 * of moca.py, which stays the specification (tests hold the two to 1e-10 in float64).
 *
 * Why compiled: in torch each of the lattice's R - 1 levels is ~10 elementwise passes over the whole
 * (B, T, n_phi + n_y) state, and each of the filter's T steps ~13 kernels on (B, R), so both pay for memory
 * traffic and dispatch. Here one sequence's state (2 T D numbers, ~160 KB in float64 at T = 250) stays in
 * cache for all its levels, and each interval or step is one pass.
 *
 * Built twice: in float64 (real_t double), and with MASEIL_FLOAT32 in float32 (names suffixed _f32, constants
 * single precision by -fsingle-precision-constant), which the training step of a float32 policy takes:
 * half the memory traffic and twice the vector width, measured ~1.9x on the lattice's forward and adjoint.
 * The float32 lattice follows the torch lattice's float32 rule (run_length_predictive.py): the caller only
 * gives it features whose prior variance F0 it can hold, and retries in float64 if precision runs out. The
 * smoother (no gradient, not in the training step) is float64 only.
 *
 * Built with -ffast-math (so that exp and log vectorise): nothing here may rely on infinities or NaN. The
 * inputs are finite (moca.py checks them; log 0 is LOG_ZERO = -1e30, finite), and so is every value below.
 */
#include <float.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <tgmath.h> /* exp, log, fmin, ... in real_t's precision */

#ifdef MASEIL_FLOAT32
typedef float real_t;
#define REAL_MAX FLT_MAX
#define EXP_ARG_MAX 80.0 /* below log(FLT_MAX) ~ 88.7: nothing overflows to infinity */
#define KERNEL(name) name##_f32
#else
typedef double real_t;
#define REAL_MAX DBL_MAX
#define EXP_ARG_MAX 700.0 /* below log(DBL_MAX) ~ 709.8 */
#define KERNEL(name) name
#endif

/* The lattice kernels hold one sequence's level in a component-major layout: component d of f(a, b) for
 * every point b of the level is one row f[d * T + b] (g likewise), and F, G are rows of T. The intervals of
 * one level are independent of each other, so every step of the recursion is a loop over the points b of a
 * level, contiguous in memory, which vectorises (the loops over the n_phi + n_y components, ~40 long, are
 * the outer ones). A point-major layout vectorised only the short component loops: 3-4x slower. */
typedef struct {
    real_t *f, *g;         /* (D, T) each */
    real_t *var_f, *var_g; /* (T) each */
} lattice_level_t;

static size_t lattice_level_reals(int64_t steps, int64_t dim)
{
    return (size_t)(steps * (2 * dim + 2));
}

static lattice_level_t lattice_level_at(real_t *base, int64_t steps, int64_t dim)
{
    lattice_level_t level = {base, base + steps * dim, base + 2 * steps * dim, base + 2 * steps * dim + steps};
    return level;
}

/* psi_t (n_phi, T): one sequence's psi (T, n_phi) transposed, the rows the recursion reads at a = b - r. */
static void lattice_transpose_psi(const real_t *psi_s, real_t *psi_t, int64_t steps, int64_t n_phi)
{
    for (int64_t b = 0; b < steps; ++b)
        for (int64_t p = 0; p < n_phi; ++p)
            psi_t[p * steps + b] = psi_s[b * n_phi + p];
}

/* Level 0 of one sequence: f(b, b) = g(b, b) = y_b = (psi_b, residual_b), F = G = 1 + |psi_b|^2. */
static void lattice_level0(const real_t *psi_s, const real_t *residual_s, lattice_level_t level, int64_t steps,
                           int64_t n_phi, int64_t n_y)
{
    for (int64_t b = 0; b < steps; ++b) {
        real_t var = 1.0;
        for (int64_t p = 0; p < n_phi; ++p) {
            const real_t x = psi_s[b * n_phi + p];
            level.f[p * steps + b] = level.g[p * steps + b] = x;
            var += x * x;
        }
        for (int64_t k = 0; k < n_y; ++k)
            level.f[(n_phi + k) * steps + b] = level.g[(n_phi + k) * steps + b] = residual_s[b * n_y + k];
        level.var_f[b] = level.var_g[b] = var;
    }
}

/* Level r from level r - 1 (`below`) at its points b in [r, T), a = b - r (moca.py's _lattice_levels has
 * the equations): Delta(a, b) = f_psi(a+1, b) . psi_a into delta, the gains Delta / G(a, b-1) and
 * Delta / F(a+1, b) into gain_f, gain_g, then f(a, b), g(a, b), F, G into `out`. out.f and out.var_f may be
 * below's (point b reads only point b there); out.g and out.var_g may not (point b reads g(a, b-1) at b-1).
 * Returns the smallest F or G written. */
static real_t lattice_level(lattice_level_t below, lattice_level_t out, const real_t *psi_t, real_t *delta,
                            real_t *gain_f, real_t *gain_g, int64_t r, int64_t steps, int64_t n_phi, int64_t dim)
{
    for (int64_t b = r; b < steps; ++b)
        delta[b] = 0.0;
    for (int64_t p = 0; p < n_phi; ++p) {
        const real_t *f = below.f + p * steps, *psi_row = psi_t + p * steps; /* psi_a = psi_row[b - r] */
#pragma omp simd
        for (int64_t b = r; b < steps; ++b)
            delta[b] += f[b] * psi_row[b - r];
    }
    real_t min_var = REAL_MAX;
#pragma omp simd reduction(min : min_var)
    for (int64_t b = r; b < steps; ++b) {
        const real_t vf = below.var_f[b], vg = below.var_g[b - 1], d = delta[b];
        const real_t gf = d / vg, gg = d / vf;
        gain_f[b] = gf;
        gain_g[b] = gg;
        out.var_f[b] = vf - gf * d;
        out.var_g[b] = vg - gg * d;
        min_var = fmin(min_var, fmin(vf - gf * d, vg - gg * d));
    }
    for (int64_t d = 0; d < dim; ++d) {
        const real_t *f_in = below.f + d * steps, *g_in = below.g + d * steps; /* g(a, b-1) at b - 1 */
        real_t *f = out.f + d * steps, *g = out.g + d * steps;
#pragma omp simd
        for (int64_t b = r; b < steps; ++b) {
            const real_t f_old = f_in[b], g_old = g_in[b - 1];
            f[b] = f_old - gain_f[b] * g_old;
            g[b] = g_old - gain_g[b] * f_old;
        }
    }
    return min_var;
}

/* |f's residual part|^2 of a level at its points b in [r, T) into sq. */
static void lattice_residual_sq(lattice_level_t level, real_t *sq, int64_t r, int64_t steps, int64_t n_phi,
                                int64_t dim)
{
    for (int64_t b = r; b < steps; ++b)
        sq[b] = 0.0;
    for (int64_t k = n_phi; k < dim; ++k) {
        const real_t *f = level.f + k * steps;
#pragma omp simd
        for (int64_t b = r; b < steps; ++b)
            sq[b] += f[b] * f[b];
    }
}

/* One OpenMP thread's buffer of n reals. A failed allocation sets *status (the parallel region's reduction
 * variable) to -1; the thread must still meet the worksharing loop, skipping its sequences. */
static real_t *thread_buffer(size_t n, int *status)
{
    real_t *buffer = malloc(sizeof(real_t) * n);
    if (buffer == NULL)
        *status = -1;
    return buffer;
}

/* The lattice recursion over levels, one level in place of the one below (g and G alternate between two
 * rows, since point b reads the level below's g at b - 1).
 *
 * psi (B, T, n_phi) and residual (B, T, n_y): contiguous real_t, the whitened features and residuals.
 * ll (B, T, runs): real_t, zero-filled by the caller; ll[s, b, r] is written for r < levels and r <= b.
 * log_norm: -0.5 * sum_k (log 2 pi + log sigma_k^2).
 * *min_var: the smallest conditional variance F or G met (>= 1 in exact arithmetic).
 * threads: the OpenMP threads the batch is split over (see maseil_openmp).
 * Returns 0, or -1 when a thread's buffers cannot be allocated. */
int KERNEL(maseil_lattice_log_predictive)(const real_t *psi, const real_t *residual, real_t *ll, int64_t batch,
                                  int64_t steps, int64_t n_phi, int64_t n_y, int64_t levels, int64_t runs,
                                  double log_norm, double *min_var_out, int threads)
{
    const int64_t dim = n_phi + n_y;
    const real_t half_n_y = 0.5 * (real_t)n_y, norm = (real_t)log_norm;
    real_t min_var = REAL_MAX;
    int status = 0;

#pragma omp parallel num_threads(threads) reduction(min : min_var) reduction(| : status)
    {
        /* per thread: a level, the other g and G, psi transposed, 4 rows of scratch */
        real_t *work = thread_buffer(lattice_level_reals(steps, dim) + (size_t)(steps * (dim + 1)) +
                                         (size_t)(steps * n_phi) + 4 * (size_t)steps,
                                     &status);
#pragma omp for schedule(static)
        for (int64_t s = 0; s < batch; ++s) {
            if (work == NULL)
                continue;
            lattice_level_t cur = lattice_level_at(work, steps, dim);
            real_t *g_other = work + lattice_level_reals(steps, dim), *var_g_other = g_other + steps * dim;
            real_t *psi_t = var_g_other + steps, *delta = psi_t + steps * n_phi;
            real_t *gain_f = delta + steps, *gain_g = gain_f + steps, *value = gain_g + steps;
            lattice_level_t next = {cur.f, g_other, cur.var_f, var_g_other};
            const real_t *psi_s = psi + s * steps * n_phi, *residual_s = residual + s * steps * n_y;
            real_t *ll_s = ll + s * steps * runs;

            lattice_transpose_psi(psi_s, psi_t, steps, n_phi);
            lattice_level0(psi_s, residual_s, cur, steps, n_phi, n_y);
            for (int64_t r = 0; r < levels; ++r) {
                if (r > 0) {
                    min_var = fmin(min_var, lattice_level(cur, next, psi_t, delta, gain_f, gain_g, r, steps, n_phi, dim));
                    real_t *g = cur.g, *var_g = cur.var_g; /* next's g, G become the level below */
                    cur.g = next.g, cur.var_g = next.var_g;
                    next.g = g, next.var_g = var_g;
                }
                lattice_residual_sq(cur, value, r, steps, n_phi, dim);
#pragma omp simd
                for (int64_t b = r; b < steps; ++b)
                    value[b] = norm - half_n_y * log(cur.var_f[b]) - 0.5 * value[b] / cur.var_f[b];
                for (int64_t b = r; b < steps; ++b)
                    ll_s[b * runs + r] = value[b];
            }
        }
        free(work);
    }
    *min_var_out = (double)min_var;
    return status;
}

/* One sequence's adjoint state: the adjoints of f and F at the points that hold them (level r - 1's adjoint
 * of f(a+1, b) is level r's at b, updated in place); those of g and G go one point down, b - 1, into the
 * other of two row sets (`*_below`), swapped after each level. */
typedef struct {
    real_t *f, *g, *g_below;        /* (D, T) each */
    real_t *var_f, *var_g, *var_g_below; /* (T) each */
    real_t *grad_psi_t;             /* d loss / d psi, transposed: (n_phi, T) */
    real_t *a_gain_f, *a_gain_g, *a_delta, *scratch; /* rows of T */
} lattice_adjoint_t;

/* One level's Delta and gains (rows of T) as its forward computed them, which its adjoint reads again. */
typedef struct {
    real_t *delta, *gain_f, *gain_g;
} lattice_gains_t;

static lattice_gains_t lattice_gains_at(real_t *base, int64_t steps)
{
    lattice_gains_t gains = {base, base + steps, base + 2 * steps};
    return gains;
}

/* The readout of level r, ll[b, r] = log_norm - n_y/2 log F - |f[n_phi:]|^2 / (2 F), adds to the adjoints of
 * f's residual part and of F at the points b in [r, T). */
static void lattice_readout_adjoint(lattice_level_t level, const real_t *grad_ll_s, lattice_adjoint_t *adj,
                                    int64_t r, int64_t steps, int64_t n_phi, int64_t dim, int64_t runs,
                                    real_t half_n_y)
{
    real_t *sq = adj->scratch, *coef = adj->a_delta;
    lattice_residual_sq(level, sq, r, steps, n_phi, dim);
#pragma omp simd
    for (int64_t b = r; b < steps; ++b) {
        const real_t var = level.var_f[b], upstream = grad_ll_s[b * runs + r];
        adj->var_f[b] += upstream * (-half_n_y + 0.5 * sq[b] / var) / var;
        coef[b] = -upstream / var;
    }
    for (int64_t k = n_phi; k < dim; ++k) {
        const real_t *f = level.f + k * steps;
        real_t *a_f = adj->f + k * steps;
#pragma omp simd
        for (int64_t b = r; b < steps; ++b)
            a_f[b] += coef[b] * f[b];
    }
}

/* The adjoint of level r's intervals (r >= 1) given the level below, at the points b in [r, T), a = b - r:
 *   forward, inputs f_in = f(a+1, b), g_in = g(a, b-1), vf_in, vg_in:
 *     delta = f_in[:n_phi] . psi_a,  gain_f = delta / vg_in,  gain_g = delta / vf_in
 *     f = f_in - gain_f g_in,  g = g_in - gain_g f_in,  F = vf_in - gain_f delta,  G = vg_in - gain_g delta
 * leaves level r - 1's adjoints in adj (f, F in place; g, G in the swapped rows) and adds psi's. */
static void lattice_interval_adjoint(lattice_level_t below, const real_t *psi_t, const lattice_gains_t gains,
                                     lattice_adjoint_t *adj, int64_t r, int64_t steps, int64_t n_phi, int64_t dim)
{
    const real_t *delta = gains.delta, *gain_f = gains.gain_f, *gain_g = gains.gain_g;
    real_t *a_gain_f = adj->a_gain_f, *a_gain_g = adj->a_gain_g, *a_delta = adj->a_delta;
#pragma omp simd
    for (int64_t b = r; b < steps; ++b) {
        a_gain_f[b] = -adj->var_f[b] * delta[b];
        a_gain_g[b] = -adj->var_g[b] * delta[b];
    }
    for (int64_t d = 0; d < dim; ++d) {
        const real_t *f_in = below.f + d * steps, *g_in = below.g + d * steps;
        const real_t *a_f = adj->f + d * steps, *a_g = adj->g + d * steps;
#pragma omp simd
        for (int64_t b = r; b < steps; ++b) {
            a_gain_f[b] -= a_f[b] * g_in[b - 1];
            a_gain_g[b] -= a_g[b] * f_in[b];
        }
    }
#pragma omp simd
    for (int64_t b = r; b < steps; ++b) {
        const real_t vf_in = below.var_f[b], vg_in = below.var_g[b - 1];
        const real_t a_vf = adj->var_f[b], a_vg = adj->var_g[b];
        a_delta[b] = a_gain_f[b] / vg_in + a_gain_g[b] / vf_in - a_vf * gain_f[b] - a_vg * gain_g[b];
        adj->var_g_below[b - 1] = a_vg - a_gain_f[b] * gain_f[b] / vg_in;
        adj->var_f[b] = a_vf - a_gain_g[b] * gain_g[b] / vf_in;
    }
    for (int64_t p = 0; p < n_phi; ++p) { /* f's psi part, which also fed Delta = f_psi(a+1, b) . psi_a */
        real_t *a_f = adj->f + p * steps, *a_g_in = adj->g_below + p * steps, *grad_psi_row = adj->grad_psi_t + p * steps;
        const real_t *a_g = adj->g + p * steps, *f_in = below.f + p * steps, *psi_row = psi_t + p * steps;
#pragma omp simd
        for (int64_t b = r; b < steps; ++b) {
            const real_t af = a_f[b], ag = a_g[b];
            a_g_in[b - 1] = ag - gain_f[b] * af;
            a_f[b] = (af - gain_g[b] * ag) + a_delta[b] * psi_row[b - r];
            grad_psi_row[b - r] += a_delta[b] * f_in[b];
        }
    }
    for (int64_t d = n_phi; d < dim; ++d) {
        real_t *a_f = adj->f + d * steps, *a_g_in = adj->g_below + d * steps; /* g(a, b-1)'s at b - 1 */
        const real_t *a_g = adj->g + d * steps;
#pragma omp simd
        for (int64_t b = r; b < steps; ++b) {
            const real_t af = a_f[b], ag = a_g[b];
            a_g_in[b - 1] = ag - gain_f[b] * af;
            a_f[b] = af - gain_g[b] * ag;
        }
    }
    /* level r - 1's g and G at T - 1 feed nothing above it */
    for (int64_t d = 0; d < dim; ++d)
        adj->g_below[d * steps + steps - 1] = 0.0;
    adj->var_g_below[steps - 1] = 0.0;
    real_t *swap = adj->g; /* the rows below become level r - 1's */
    adj->g = adj->g_below, adj->g_below = swap;
    swap = adj->var_g, adj->var_g = adj->var_g_below, adj->var_g_below = swap;
}

/* Levels per block of the adjoint's recomputation: the forward keeps every LATTICE_BLOCK-th level, and the
 * adjoint re-runs one block at a time from its first level, so a thread holds ~2 sqrt(R) levels (~3.5 MB at
 * T = 250, R = 100) instead of R (~17 MB, which two threads streamed through memory: the adjoint took 2.5x
 * the forward's work in 4x its time). */
#define LATTICE_BLOCK 10

/* The adjoint of maseil_lattice_log_predictive: given grad_ll (B, T, runs) (d loss / d ll, entries with
 * r > b or r >= levels ignored), writes grad_psi (B, T, n_phi; added to, the caller zero-fills it) and
 * grad_residual (B, T, n_y). The constant log_norm carries no gradient here (the caller adds its share).
 * Per sequence: the forward recursion keeping levels 0, K, 2K, ... (K = LATTICE_BLOCK), then from the top
 * block down each block's levels recomputed from its first and the recursion's adjoint run through them.
 * Returns 0, or -1 when a thread's buffers cannot be allocated. */
int KERNEL(maseil_lattice_backward)(const real_t *psi, const real_t *residual, const real_t *grad_ll, real_t *grad_psi,
                            real_t *grad_residual, int64_t batch, int64_t steps, int64_t n_phi, int64_t n_y,
                            int64_t levels, int64_t runs, int threads)
{
    const int64_t dim = n_phi + n_y, n_blocks = (levels - 1 + LATTICE_BLOCK - 1) / LATTICE_BLOCK;
    const size_t level_size = lattice_level_reals(steps, dim);
    const real_t half_n_y = 0.5 * (real_t)n_y;
    int status = 0;

#pragma omp parallel num_threads(threads) reduction(| : status)
    {
        /* per thread: the kept levels (one per block), a block's levels and their gains (3 rows each), the adjoint
         * rows (3 x (D, T) + 3 x T), psi and its gradient transposed (2 x (n_phi, T)), 4 rows of scratch */
        const size_t kept = (size_t)(n_blocks > 0 ? n_blocks : 1), held = kept + LATTICE_BLOCK;
        const size_t gains_size = 3 * (size_t)steps;
        real_t *work = thread_buffer(held * level_size + LATTICE_BLOCK * gains_size + (size_t)(steps * (3 * dim + 3)) +
                                         2 * (size_t)(steps * n_phi) + 4 * (size_t)steps,
                                     &status);
#pragma omp for schedule(static)
        for (int64_t s = 0; s < batch; ++s) {
            if (work == NULL)
                continue;
            real_t *block = work + kept * level_size, *block_gains = work + held * level_size;
            real_t *rows = block_gains + LATTICE_BLOCK * gains_size;
            lattice_adjoint_t adj;
            adj.f = rows, adj.g = adj.f + steps * dim, adj.g_below = adj.g + steps * dim;
            adj.var_f = adj.g_below + steps * dim, adj.var_g = adj.var_f + steps, adj.var_g_below = adj.var_g + steps;
            real_t *psi_t = adj.var_g_below + steps;
            adj.grad_psi_t = psi_t + steps * n_phi, adj.a_gain_f = adj.grad_psi_t + steps * n_phi;
            adj.a_gain_g = adj.a_gain_f + steps;
            adj.a_delta = adj.a_gain_g + steps, adj.scratch = adj.a_delta + steps;
            const real_t *psi_s = psi + s * steps * n_phi, *residual_s = residual + s * steps * n_y;
            const real_t *grad_ll_s = grad_ll + s * steps * runs;
            real_t *grad_psi_s = grad_psi + s * steps * n_phi, *grad_residual_s = grad_residual + s * steps * n_y;

            /* Forward, keeping the first level of every block (block j starts at level j K). The levels in
             * between alternate between two of the block's slots. */
            lattice_transpose_psi(psi_s, psi_t, steps, n_phi);
            lattice_level0(psi_s, residual_s, lattice_level_at(work, steps, dim), steps, n_phi, n_y);
            for (int64_t j = 1; j < n_blocks; ++j) {
                lattice_level_t from = lattice_level_at(work + (j - 1) * level_size, steps, dim);
                for (int64_t r = (j - 1) * LATTICE_BLOCK + 1; r <= j * LATTICE_BLOCK; ++r) {
                    lattice_level_t to = r == j * LATTICE_BLOCK ? lattice_level_at(work + j * level_size, steps, dim)
                                                                 : lattice_level_at(block + (r % 2) * level_size, steps, dim);
                    const lattice_gains_t scratch = lattice_gains_at(block_gains, steps); /* recomputed per block below */
                    lattice_level(from, to, psi_t, scratch.delta, scratch.gain_f, scratch.gain_g, r, steps, n_phi, dim);
                    from = to;
                }
            }

            /* Adjoint, top block down: block j's levels j K + 1 .. min(j K + K, levels - 1) recomputed from its
             * kept level j K (slot i holds level j K + 1 + i, and its gains), then the adjoint of those levels, top
             * down. */
            for (int64_t i = 0; i < steps * (3 * dim + 3); ++i) /* every adjoint row */
                adj.f[i] = 0.0;
            for (int64_t i = 0; i < steps * n_phi; ++i)
                adj.grad_psi_t[i] = 0.0;
            for (int64_t j = n_blocks - 1; j >= 0; --j) {
                const int64_t lo = j * LATTICE_BLOCK, hi = lo + LATTICE_BLOCK < levels - 1 ? lo + LATTICE_BLOCK : levels - 1;
                for (int64_t r = lo + 1; r <= hi; ++r) {
                    const lattice_gains_t gains = lattice_gains_at(block_gains + (r - lo - 1) * gains_size, steps);
                    lattice_level(r == lo + 1 ? lattice_level_at(work + j * level_size, steps, dim)
                                              : lattice_level_at(block + (r - lo - 2) * level_size, steps, dim),
                                  lattice_level_at(block + (r - lo - 1) * level_size, steps, dim), psi_t,
                                  gains.delta, gains.gain_f, gains.gain_g, r, steps, n_phi, dim);
                }
                for (int64_t r = hi; r > lo; --r) {
                    const lattice_level_t level = lattice_level_at(block + (r - lo - 1) * level_size, steps, dim);
                    const lattice_level_t below = r == lo + 1 ? lattice_level_at(work + j * level_size, steps, dim)
                                                              : lattice_level_at(block + (r - lo - 2) * level_size, steps, dim);
                    lattice_readout_adjoint(level, grad_ll_s, &adj, r, steps, n_phi, dim, runs, half_n_y);
                    lattice_interval_adjoint(below, psi_t, lattice_gains_at(block_gains + (r - lo - 1) * gains_size, steps),
                                             &adj, r, steps, n_phi, dim);
                }
            }
            lattice_readout_adjoint(lattice_level_at(work, steps, dim), grad_ll_s, &adj, 0, steps, n_phi, dim, runs,
                                    half_n_y);
            /* Level 0: f = g = (psi_b, residual_b), F = G = 1 + |psi_b|^2. */
            for (int64_t b = 0; b < steps; ++b) {
                const real_t a_var = adj.var_f[b] + adj.var_g[b];
                for (int64_t p = 0; p < n_phi; ++p)
                    grad_psi_s[b * n_phi + p] += adj.grad_psi_t[p * steps + b] + adj.f[p * steps + b] +
                                                 adj.g[p * steps + b] + 2.0 * psi_s[b * n_phi + p] * a_var;
                for (int64_t k = 0; k < n_y; ++k)
                    grad_residual_s[b * n_y + k] = adj.f[(n_phi + k) * steps + b] + adj.g[(n_phi + k) * steps + b];
            }
        }
        free(work);
    }
    return status;
}

static inline real_t logaddexp(real_t a, real_t b)
{
    return fmax(a, b) + log1p(exp(-fabs(a - b)));
}

/* Terms exp_floor below the maximum are clamped there, as in moca.py's _finite_logsumexp. */
static real_t finite_logsumexp(const real_t *x, int64_t n, real_t exp_floor)
{
    real_t peak = x[0], total = 0.0;
    for (int64_t i = 1; i < n; ++i)
        peak = fmax(peak, x[i]);
    for (int64_t i = 0; i < n; ++i)
        total += exp(fmax(x[i] - peak, -exp_floor));
    return peak + log(total);
}

/* The run-length filter (moca.py's run_length_filter): b_1 = delta(r = 0), then per step
 *   joint = ll_t + log b_t,  log p(y_t | past) = logsumexp(joint),  log post_t = joint - logsumexp,
 *   b_{t+1}(0) = lambda, b_{t+1}(r+1) = (1 - lambda) post_t(r), the last bin absorbing,
 * the belief carried unchanged across padded steps (mask 0).
 * ll, log_belief, log_posterior: (B, T, R); nll: (B, T); log_hazard, log_stay: (B,); mask: (B, T) or NULL. */
void KERNEL(maseil_run_length_filter)(const real_t *ll, const real_t *log_hazard, const real_t *log_stay,
                              const uint8_t *mask, real_t *nll, real_t *log_belief, real_t *log_posterior,
                              int64_t batch, int64_t steps, int64_t runs, double log_zero, double exp_floor,
                              int threads)
{
#pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t s = 0; s < batch; ++s) {
        const real_t lh = log_hazard[s], ls = log_stay[s];
        const real_t *belief = NULL; /* the current b_t: a row of log_belief once written */
        for (int64_t t = 0; t < steps; ++t) {
            const int64_t row = (s * steps + t) * runs;
            const real_t *ll_t = ll + row;
            real_t *b = log_belief + row, *post = log_posterior + row;
            if (t == 0) {
                b[0] = 0.0;
                for (int64_t r = 1; r < runs; ++r)
                    b[r] = log_zero;
            } else if (mask != NULL && !mask[s * steps + t - 1]) {
                for (int64_t r = 0; r < runs; ++r)
                    b[r] = belief[r];
            } else {
                const real_t *prev = log_posterior + row - runs;
                b[0] = lh;
                for (int64_t r = 1; r < runs - 1; ++r)
                    b[r] = ls + prev[r - 1];
                b[runs - 1] = ls + logaddexp(prev[runs - 2], prev[runs - 1]); /* both go to R-1 */
            }
            belief = b;
            for (int64_t r = 0; r < runs; ++r)
                post[r] = ll_t[r] + b[r];
            const real_t log_evidence = finite_logsumexp(post, runs, exp_floor);
            for (int64_t r = 0; r < runs; ++r)
                post[r] -= log_evidence;
            nll[s * steps + t] = (mask == NULL || mask[s * steps + t]) ? -log_evidence : 0.0;
        }
    }
}

/* The adjoint of maseil_run_length_filter, for training through the compiled filter: given the gradients
 * of a loss with respect to its outputs nll, log_belief and log_posterior (any of them NULL: zero), the
 * gradients with respect to ll (B, T, R) and to log lambda, log(1 - lambda) (B,). From the last step back,
 * with adj_next the adjoint of b_{t+1}:
 *   adj post_t  = g_post_t + grow^T(adj_next)     (or adj_next carried to b_t past a padded step)
 *   adj joint_t = adj post_t - softmax(joint_t) (sum_r adj post_t + g_nll_t)   (nll_t = -logsumexp joint_t)
 *   adj ll_t = adj joint_t,  adj b_t = adj joint_t + g_belief_t (+ the carried adj_next)
 * softmax(joint_t) = exp(log post_t), so only the filter's log_posterior is needed. scratch: (B, 2 R). */
void KERNEL(maseil_run_length_filter_backward)(const real_t *log_posterior, const uint8_t *mask, const real_t *grad_nll,
                                       const real_t *grad_belief, const real_t *grad_posterior, real_t *grad_ll,
                                       real_t *grad_log_hazard, real_t *grad_log_stay, real_t *scratch,
                                       int64_t batch, int64_t steps, int64_t runs, int threads)
{
#pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t s = 0; s < batch; ++s) {
        real_t *adj_next = scratch + 2 * s * runs, *adj_post = adj_next + runs;
        real_t adj_hazard = 0.0, adj_stay = 0.0;
        for (int64_t r = 0; r < runs; ++r)
            adj_next[r] = 0.0;
        for (int64_t t = steps - 1; t >= 0; --t) {
            const int64_t row = (s * steps + t) * runs;
            const real_t *post = log_posterior + row;
            const int is_real = mask == NULL || mask[s * steps + t];
            for (int64_t r = 0; r < runs; ++r)
                adj_post[r] = grad_posterior != NULL ? grad_posterior[row + r] : 0.0;
            int carried = 0; /* b_{t+1} = b_t past a padded step t */
            if (t < steps - 1) {
                if (is_real) {
                    adj_hazard += adj_next[0];
                    for (int64_t r = 1; r < runs; ++r)
                        adj_stay += adj_next[r];
                    for (int64_t r = 0; r < runs - 2; ++r)
                        adj_post[r] += adj_next[r + 1];
                    /* b_{t+1}(R-1) = log(1 - lambda) + logaddexp(post(R-2), post(R-1)): weights as a sigmoid of
                     * the difference, which stays exact where both are near LOG_ZERO (-1e30 + log 2 rounds) */
                    const real_t share = 1.0 / (1.0 + exp(fmin(post[runs - 1] - post[runs - 2], EXP_ARG_MAX)));
                    adj_post[runs - 2] += adj_next[runs - 1] * share;
                    adj_post[runs - 1] += adj_next[runs - 1] * (1.0 - share);
                } else {
                    carried = 1;
                }
            }
            real_t total = is_real && grad_nll != NULL ? grad_nll[s * steps + t] : 0.0;
            for (int64_t r = 0; r < runs; ++r)
                total += adj_post[r];
            real_t *adj_ll = grad_ll + row;
            for (int64_t r = 0; r < runs; ++r)
                adj_ll[r] = adj_post[r] - exp(post[r]) * total;
            /* adj b_t = adj joint_t + g_belief_t (+ carried), the adj_next of step t - 1 */
            for (int64_t r = 0; r < runs; ++r)
                adj_next[r] = adj_ll[r] + (grad_belief != NULL ? grad_belief[row + r] : 0.0) + (carried ? adj_next[r] : 0.0);
        }
        grad_log_hazard[s] = adj_hazard;
        grad_log_stay[s] = adj_stay;
    }
}

#ifndef MASEIL_FLOAT32 /* defined once, in the float64 build */
/* The backward pass (moca.py's run_length_smoother): log beta_t(r) = log p(y_{t+1:T} | r_t = r, y_{1:t}),
 * normalised each step, then log p(r_t | y_{1:T}) = normalised log post_t + log beta_t. beta = 1 beyond the
 * last real step. log_posterior (the filter's), log_marginal: (B, T, R); changepoint_prob: (B, T), 0 where
 * padded. beta: scratch, (B, 2 R). */
void maseil_run_length_smoother(const real_t *ll, const real_t *log_posterior, const real_t *log_hazard,
                                const real_t *log_stay, const uint8_t *mask, real_t *log_marginal,
                                real_t *changepoint_prob, real_t *beta, int64_t batch, int64_t steps,
                                int64_t runs, double exp_floor, int threads)
{
#pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t s = 0; s < batch; ++s) {
        const real_t lh = log_hazard[s], ls = log_stay[s];
        real_t *beta_s = beta + 2 * s * runs;
        for (int64_t r = 0; r < runs; ++r)
            beta_s[r] = 0.0;
        for (int64_t t = steps - 1; t >= 0; --t) {
            const int64_t row = (s * steps + t) * runs;
            if (t < steps - 1) {
                if (mask != NULL && !mask[s * steps + t + 1]) {
                    for (int64_t r = 0; r < runs; ++r)
                        beta_s[r] = 0.0;
                } else {
                    const real_t *ll_next = ll + row + runs;
                    real_t *ahead = beta_s + runs; /* log of ll_{t+1} beta_{t+1}, apart so the loops vectorise */
                    for (int64_t r = 0; r < runs; ++r)
                        ahead[r] = ll_next[r] + beta_s[r];
                    const real_t restart = lh + ahead[0];
                    for (int64_t r = 0; r < runs - 1; ++r) /* r -> r + 1 */
                        beta_s[r] = logaddexp(restart, ls + ahead[r + 1]);
                    beta_s[runs - 1] = logaddexp(restart, ls + ahead[runs - 1]); /* the last bin absorbs */
                    const real_t norm = finite_logsumexp(beta_s, runs, exp_floor);
                    for (int64_t r = 0; r < runs; ++r)
                        beta_s[r] -= norm;
                }
            }
            real_t *marginal = log_marginal + row;
            for (int64_t r = 0; r < runs; ++r)
                marginal[r] = log_posterior[row + r] + beta_s[r];
            const real_t norm = finite_logsumexp(marginal, runs, exp_floor);
            for (int64_t r = 0; r < runs; ++r)
                marginal[r] -= norm;
            changepoint_prob[s * steps + t] = (mask == NULL || mask[s * steps + t]) ? exp(marginal[0]) : 0.0;
        }
    }
}

/* 1 where built with OpenMP: each kernel then splits its batch over `threads` threads of the caller's OpenMP
 * team (torch's own, sharing its runtime), 0 where the caller has to split it (and passes threads = 1). */
int maseil_openmp(void)
{
#ifdef _OPENMP
    return 1;
#else
    return 0;
#endif
}
#endif
