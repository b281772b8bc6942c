/* MOCA kernels: the lattice run-length predictive, the run-length filter and its adjoint, and the smoother
 * of moca.py, which stays the specification (tests hold the two to 1e-10 in float64).
 *
 * Why compiled: in torch each of the lattice's R - 1 levels is ~10 elementwise passes over the whole
 * (B, T, n_phi + n_y) state, and each of the filter's T steps ~13 kernels on (B, R), so both pay for memory
 * traffic and dispatch. Here one sequence's state (2 T D doubles, ~160 KB at T = 250) stays in cache for all
 * its levels, and each interval or step is one pass. Everything is float64 whatever the caller's dtype, so
 * the torch lattice's float32 precision rule does not apply.
 *
 * Built with -ffast-math (so that exp and log vectorise): nothing here may rely on infinities or NaN. The
 * inputs are finite (moca.py checks them; log 0 is LOG_ZERO = -1e30, finite), and so is every value below.
 */
#include <float.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

/* Level 0 of one sequence, stored at each point b: f(b, b) = g(b, b) = y_b = (psi_b, residual_b) in
 * f + b D and g + b D, F = G = 1 + |psi_b|^2 in var_f[b], var_g[b]. */
static void lattice_level0(const double *psi_s, const double *residual_s, double *f, double *g, double *var_f,
                           double *var_g, int64_t steps, int64_t n_phi, int64_t n_y)
{
    const int64_t dim = n_phi + n_y;
    for (int64_t b = 0; b < steps; ++b) {
        double var = 1.0;
        for (int64_t p = 0; p < n_phi; ++p) {
            f[b * dim + p] = g[b * dim + p] = psi_s[b * n_phi + p];
            var += psi_s[b * n_phi + p] * psi_s[b * n_phi + p];
        }
        for (int64_t k = 0; k < n_y; ++k)
            f[b * dim + n_phi + k] = g[b * dim + n_phi + k] = residual_s[b * n_y + k];
        var_f[b] = var_g[b] = var;
    }
}

/* One interval of the recursion: f(a, b) into f and g(a, b) into g from f_in = f(a+1, b), g_in = g(a, b-1)
 * and their variances vf_in, vg_in; F(a, b), G(a, b) into *var_f, *var_g. f may be f_in itself (each
 * component is read before it is written). */
static inline void lattice_interval(const double *f_in, const double *g_in, const double *psi_a, double vf_in,
                                    double vg_in, double *f, double *g, int64_t n_phi, int64_t dim, double *var_f,
                                    double *var_g)
{
    double delta = 0.0; /* <f(a+1, b), g(a, b-1)> = f_psi(a+1, b) . psi_a */
#pragma omp simd reduction(+ : delta)
    for (int64_t p = 0; p < n_phi; ++p)
        delta += f_in[p] * psi_a[p];
    const double gain_f = delta / vg_in, gain_g = delta / vf_in;
#pragma omp simd
    for (int64_t d = 0; d < dim; ++d) {
        const double f_old = f_in[d], g_old = g_in[d];
        f[d] = f_old - gain_f * g_old;
        g[d] = g_old - gain_g * f_old;
    }
    *var_f = vf_in - gain_f * delta;
    *var_g = vg_in - gain_g * delta;
}

/* The lattice recursion (moca.py's _lattice_levels, whose docstring has the equations), in place over
 * levels: level r's f(a, b) and g(a, b) are stored at their last point b and need level r-1's f at b and g
 * at b - 1, so sweeping b downwards reads every input before it is overwritten.
 *
 * psi (B, T, n_phi) and residual (B, T, n_y): contiguous float64, the whitened features and residuals.
 * ll (B, T, runs): float64, zero-filled by the caller; ll[s, b, r] is written for r < levels and r <= b.
 * log_norm: -0.5 * sum_k (log 2 pi + log sigma_k^2).
 * *min_var: the smallest conditional variance F or G met (>= 1 in exact arithmetic).
 * Returns 0, or -1 when the state buffer cannot be allocated. */
int maseil_lattice_log_predictive(const double *psi, const double *residual, double *ll, int64_t batch,
                                  int64_t steps, int64_t n_phi, int64_t n_y, int64_t levels, int64_t runs,
                                  double log_norm, double *min_var_out, int threads)
{
    const int64_t dim = n_phi + n_y;
    const double half_n_y = 0.5 * (double)n_y;
    double min_var = DBL_MAX;
    int status = 0;

#pragma omp parallel num_threads(threads) reduction(min : min_var) reduction(| : status)
    {
        double *fwd = malloc(sizeof(double) * (size_t)(steps * (2 * dim + 2))); /* one state per thread */
        if (fwd == NULL)
            status = -1;
        /* every thread meets the worksharing loop, a thread without its buffer skipping its sequences */
#pragma omp for schedule(static)
        for (int64_t s = 0; s < batch; ++s) {
            if (fwd == NULL)
                continue;
            double *bwd = fwd + steps * dim, *var_fwd = bwd + steps * dim, *var_bwd = var_fwd + steps;
            const double *psi_s = psi + s * steps * n_phi, *residual_s = residual + s * steps * n_y;
            double *ll_s = ll + s * steps * runs;

            lattice_level0(psi_s, residual_s, fwd, bwd, var_fwd, var_bwd, steps, n_phi, n_y);
            for (int64_t b = 0; b < steps; ++b) {
                double sq = 0.0;
                for (int64_t k = n_phi; k < dim; ++k)
                    sq += fwd[b * dim + k] * fwd[b * dim + k];
                ll_s[b * runs] = log_norm - half_n_y * log(var_fwd[b]) - 0.5 * sq / var_fwd[b];
            }
            for (int64_t r = 1; r < levels; ++r) {
                for (int64_t b = steps - 1; b >= r; --b) {
                    double *f = fwd + b * dim; /* f(a+1, b), becomes f(a, b); g(a, b-1) gives g(a, b) */
                    double var_f, var_g;
                    lattice_interval(f, bwd + (b - 1) * dim, psi_s + (b - r) * n_phi, var_fwd[b], var_bwd[b - 1], f,
                                     bwd + b * dim, n_phi, dim, &var_f, &var_g);
                    double sq = 0.0;
#pragma omp simd reduction(+ : sq)
                    for (int64_t k = n_phi; k < dim; ++k)
                        sq += f[k] * f[k];
                    var_fwd[b] = var_f;
                    var_bwd[b] = var_g;
                    min_var = fmin(min_var, fmin(var_f, var_g));
                    ll_s[b * runs + r] = log_norm - half_n_y * log(var_f) - 0.5 * sq / var_f;
                }
            }
        }
        free(fwd);
    }
    *min_var_out = min_var;
    return status;
}

/* The adjoint of maseil_lattice_log_predictive: given grad_ll (B, T, runs) (d loss / d ll, entries with
 * r > b or r >= levels ignored), writes grad_psi (B, T, n_phi) and grad_residual (B, T, n_y). The constant
 * log_norm carries no gradient here (the caller adds its share). Per sequence it first re-runs the forward
 * recursion keeping every level (levels x T x (2 D + 2) doubles, ~16 MB at T = 250, R = 100: it stays in L3,
 * where storing the whole batch's levels in the forward would stream ~8x that through memory), then runs
 * the recursion's adjoint from the top level down, as moca.py's _Lattice.backward does:
 *
 *   forward at level r, point b (a = b - r), inputs f_in = f(a+1, b), g_in = g(a, b-1), vf_in, vg_in:
 *     delta = f_in[:n_phi] . psi_a,  gain_f = delta / vg_in,  gain_g = delta / vf_in
 *     f = f_in - gain_f g_in,  g = g_in - gain_g f_in,  F = vf_in - gain_f delta,  G = vg_in - gain_g delta
 *     ll[b, r] = log_norm - n_y/2 log F - |f[n_phi:]|^2 / (2 F)
 *
 * The adjoints of level r live in one buffer per quantity, at the point b that holds them: level r - 1's
 * adjoint of f(a+1, b) is written over level r's at b, and that of g(a, b-1) one point down, which the
 * upward sweep over b has already read. Returns 0, or -1 when the level buffer cannot be allocated. */
int maseil_lattice_backward(const double *psi, const double *residual, const double *grad_ll, double *grad_psi,
                            double *grad_residual, int64_t batch, int64_t steps, int64_t n_phi, int64_t n_y,
                            int64_t levels, int64_t runs, int threads)
{
    const int64_t dim = n_phi + n_y, level_size = steps * (2 * dim + 2);
    const double half_n_y = 0.5 * (double)n_y;
    int status = 0;

#pragma omp parallel num_threads(threads) reduction(| : status)
    {
        /* per thread: the levels' states, then the four adjoint buffers (f, g: T x D; F, G: T) */
        double *work = malloc(sizeof(double) * (size_t)(levels * level_size + steps * (2 * dim + 2)));
        if (work == NULL)
            status = -1;
        /* every thread meets the worksharing loop, a thread without its buffer skipping its sequences */
#pragma omp for schedule(static)
        for (int64_t s = 0; s < batch; ++s) {
            if (work == NULL)
                continue;
            double *adj_f = work + levels * level_size, *adj_g = adj_f + steps * dim;
            double *adj_vf = adj_g + steps * dim, *adj_vg = adj_vf + steps;
            const double *psi_s = psi + s * steps * n_phi, *residual_s = residual + s * steps * n_y;
            const double *grad_ll_s = grad_ll + s * steps * runs;
            double *grad_psi_s = grad_psi + s * steps * n_phi, *grad_residual_s = grad_residual + s * steps * n_y;

            /* Forward, every level kept: level r's f, g at [r][b], F, G after them. */
            lattice_level0(psi_s, residual_s, work, work + steps * dim, work + 2 * steps * dim,
                           work + 2 * steps * dim + steps, steps, n_phi, n_y);
            for (int64_t r = 1; r < levels; ++r) {
                const double *below = work + (r - 1) * level_size;
                const double *f_below = below, *g_below = below + steps * dim;
                const double *vf_below = below + 2 * steps * dim, *vg_below = vf_below + steps;
                double *level = work + r * level_size;
                double *f_level = level, *g_level = level + steps * dim;
                double *vf_level = level + 2 * steps * dim, *vg_level = vf_level + steps;
                for (int64_t b = r; b < steps; ++b)
                    lattice_interval(f_below + b * dim, g_below + (b - 1) * dim, psi_s + (b - r) * n_phi, vf_below[b],
                                     vg_below[b - 1], f_level + b * dim, g_level + b * dim, n_phi, dim, vf_level + b,
                                     vg_level + b);
            }

            /* Adjoint, top level down. The readout of level r adds to f's residual part and to F. */
            for (int64_t i = 0; i < steps * (2 * dim + 2); ++i)
                adj_f[i] = 0.0;
            for (int64_t r = levels - 1; r >= 0; --r) {
                const double *level = work + r * level_size;
                const double *f_level = level, *vf_level = level + 2 * steps * dim;
                for (int64_t b = r; b < steps; ++b) {
                    const double *f = f_level + b * dim;
                    double sq = 0.0;
                    for (int64_t k = n_phi; k < dim; ++k)
                        sq += f[k] * f[k];
                    const double var = vf_level[b], upstream = grad_ll_s[b * runs + r];
                    const double adj_sq = -0.5 * upstream / var;
                    adj_vf[b] += upstream * (-half_n_y + 0.5 * sq / var) / var;
                    double *a_f = adj_f + b * dim;
                    for (int64_t k = n_phi; k < dim; ++k)
                        a_f[k] += 2.0 * adj_sq * f[k];
                }
                if (r == 0)
                    break;
                const double *below = work + (r - 1) * level_size;
                const double *f_below = below, *g_below = below + steps * dim;
                const double *vf_below = below + 2 * steps * dim, *vg_below = vf_below + steps;
                for (int64_t b = r; b < steps; ++b) {
                    const double *f_in = f_below + b * dim, *g_in = g_below + (b - 1) * dim;
                    const double *psi_a = psi_s + (b - r) * n_phi;
                    double *a_f = adj_f + b * dim, *a_g = adj_g + b * dim, *a_g_in = adj_g + (b - 1) * dim;
                    double delta = 0.0;
#pragma omp simd reduction(+ : delta)
                    for (int64_t p = 0; p < n_phi; ++p)
                        delta += f_in[p] * psi_a[p];
                    const double vf_in = vf_below[b], vg_in = vg_below[b - 1];
                    const double gain_f = delta / vg_in, gain_g = delta / vf_in;
                    const double a_vf = adj_vf[b], a_vg = adj_vg[b];
                    double a_gain_f = -a_vf * delta, a_gain_g = -a_vg * delta;
#pragma omp simd reduction(+ : a_gain_f, a_gain_g)
                    for (int64_t d = 0; d < dim; ++d) {
                        a_gain_f -= a_f[d] * g_in[d];
                        a_gain_g -= a_g[d] * f_in[d];
                    }
                    const double a_delta = a_gain_f / vg_in + a_gain_g / vf_in - a_vf * gain_f - a_vg * gain_g;
                    /* level r - 1's adjoints: g(a, b-1) one point down (read at b - 1 already), f(a+1, b) in place */
#pragma omp simd
                    for (int64_t d = 0; d < dim; ++d) {
                        const double af = a_f[d], ag = a_g[d];
                        a_g_in[d] = ag - gain_f * af;
                        a_f[d] = af - gain_g * ag;
                    }
#pragma omp simd
                    for (int64_t p = 0; p < n_phi; ++p) {
                        a_f[p] += a_delta * psi_a[p];
                        grad_psi_s[(b - r) * n_phi + p] += a_delta * f_in[p];
                    }
                    adj_vg[b - 1] = a_vg - a_gain_f * gain_f / vg_in;
                    adj_vf[b] = a_vf - a_gain_g * gain_g / vf_in;
                }
                /* level r - 1's g at T - 1 and f, F at r - 1 feed nothing above it; g, G at T - 1 get no adjoint */
                for (int64_t d = 0; d < dim; ++d)
                    adj_g[(steps - 1) * dim + d] = 0.0;
                adj_vg[steps - 1] = 0.0;
            }
            /* Level 0: f = g = (psi_b, residual_b), F = G = 1 + |psi_b|^2. */
            for (int64_t b = 0; b < steps; ++b) {
                const double *a_f = adj_f + b * dim, *a_g = adj_g + b * dim;
                const double a_var = adj_vf[b] + adj_vg[b];
                for (int64_t p = 0; p < n_phi; ++p)
                    grad_psi_s[b * n_phi + p] += a_f[p] + a_g[p] + 2.0 * psi_s[b * n_phi + p] * a_var;
                for (int64_t k = 0; k < n_y; ++k)
                    grad_residual_s[b * n_y + k] = a_f[n_phi + k] + a_g[n_phi + k];
            }
        }
        free(work);
    }
    return status;
}

static inline double logaddexp(double a, double b)
{
    return fmax(a, b) + log1p(exp(-fabs(a - b)));
}

/* Terms exp_floor below the maximum are clamped there, as in moca.py's _finite_logsumexp. */
static double finite_logsumexp(const double *x, int64_t n, double exp_floor)
{
    double peak = x[0], total = 0.0;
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
void maseil_run_length_filter(const double *ll, const double *log_hazard, const double *log_stay,
                              const uint8_t *mask, double *nll, double *log_belief, double *log_posterior,
                              int64_t batch, int64_t steps, int64_t runs, double log_zero, double exp_floor,
                              int threads)
{
#pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t s = 0; s < batch; ++s) {
        const double lh = log_hazard[s], ls = log_stay[s];
        const double *belief = NULL; /* the current b_t: a row of log_belief once written */
        for (int64_t t = 0; t < steps; ++t) {
            const int64_t row = (s * steps + t) * runs;
            const double *ll_t = ll + row;
            double *b = log_belief + row, *post = log_posterior + row;
            if (t == 0) {
                b[0] = 0.0;
                for (int64_t r = 1; r < runs; ++r)
                    b[r] = log_zero;
            } else if (mask != NULL && !mask[s * steps + t - 1]) {
                for (int64_t r = 0; r < runs; ++r)
                    b[r] = belief[r];
            } else {
                const double *prev = log_posterior + row - runs;
                b[0] = lh;
                for (int64_t r = 1; r < runs - 1; ++r)
                    b[r] = ls + prev[r - 1];
                b[runs - 1] = ls + logaddexp(prev[runs - 2], prev[runs - 1]); /* both go to R-1 */
            }
            belief = b;
            for (int64_t r = 0; r < runs; ++r)
                post[r] = ll_t[r] + b[r];
            const double log_evidence = finite_logsumexp(post, runs, exp_floor);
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
void maseil_run_length_filter_backward(const double *log_posterior, const uint8_t *mask, const double *grad_nll,
                                       const double *grad_belief, const double *grad_posterior, double *grad_ll,
                                       double *grad_log_hazard, double *grad_log_stay, double *scratch,
                                       int64_t batch, int64_t steps, int64_t runs, int threads)
{
#pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t s = 0; s < batch; ++s) {
        double *adj_next = scratch + 2 * s * runs, *adj_post = adj_next + runs;
        double adj_hazard = 0.0, adj_stay = 0.0;
        for (int64_t r = 0; r < runs; ++r)
            adj_next[r] = 0.0;
        for (int64_t t = steps - 1; t >= 0; --t) {
            const int64_t row = (s * steps + t) * runs;
            const double *post = log_posterior + row;
            const int real = mask == NULL || mask[s * steps + t];
            for (int64_t r = 0; r < runs; ++r)
                adj_post[r] = grad_posterior != NULL ? grad_posterior[row + r] : 0.0;
            int carried = 0; /* b_{t+1} = b_t past a padded step t */
            if (t < steps - 1) {
                if (real) {
                    adj_hazard += adj_next[0];
                    for (int64_t r = 1; r < runs; ++r)
                        adj_stay += adj_next[r];
                    for (int64_t r = 0; r < runs - 2; ++r)
                        adj_post[r] += adj_next[r + 1];
                    /* b_{t+1}(R-1) = log(1 - lambda) + logaddexp(post(R-2), post(R-1)): weights as a sigmoid of
                     * the difference, which stays exact where both are near LOG_ZERO (-1e30 + log 2 rounds) */
                    const double share = 1.0 / (1.0 + exp(fmin(post[runs - 1] - post[runs - 2], 700.0)));
                    adj_post[runs - 2] += adj_next[runs - 1] * share;
                    adj_post[runs - 1] += adj_next[runs - 1] * (1.0 - share);
                } else {
                    carried = 1;
                }
            }
            double total = real && grad_nll != NULL ? grad_nll[s * steps + t] : 0.0;
            for (int64_t r = 0; r < runs; ++r)
                total += adj_post[r];
            double *adj_ll = grad_ll + row;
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

/* The backward pass (moca.py's run_length_smoother): log beta_t(r) = log p(y_{t+1:T} | r_t = r, y_{1:t}),
 * normalised each step, then log p(r_t | y_{1:T}) = normalised log post_t + log beta_t. beta = 1 beyond the
 * last real step. log_posterior (the filter's), log_marginal: (B, T, R); changepoint_prob: (B, T), 0 where
 * padded. beta: scratch, (B, 2 R). */
void maseil_run_length_smoother(const double *ll, const double *log_posterior, const double *log_hazard,
                                const double *log_stay, const uint8_t *mask, double *log_marginal,
                                double *changepoint_prob, double *beta, int64_t batch, int64_t steps,
                                int64_t runs, double exp_floor, int threads)
{
#pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t s = 0; s < batch; ++s) {
        const double lh = log_hazard[s], ls = log_stay[s];
        double *beta_s = beta + 2 * s * runs;
        for (int64_t r = 0; r < runs; ++r)
            beta_s[r] = 0.0;
        for (int64_t t = steps - 1; t >= 0; --t) {
            const int64_t row = (s * steps + t) * runs;
            if (t < steps - 1) {
                if (mask != NULL && !mask[s * steps + t + 1]) {
                    for (int64_t r = 0; r < runs; ++r)
                        beta_s[r] = 0.0;
                } else {
                    const double *ll_next = ll + row + runs;
                    double *ahead = beta_s + runs; /* log of ll_{t+1} beta_{t+1}, apart so the loops vectorise */
                    for (int64_t r = 0; r < runs; ++r)
                        ahead[r] = ll_next[r] + beta_s[r];
                    const double restart = lh + ahead[0];
                    for (int64_t r = 0; r < runs - 1; ++r) /* r -> r + 1 */
                        beta_s[r] = logaddexp(restart, ls + ahead[r + 1]);
                    beta_s[runs - 1] = logaddexp(restart, ls + ahead[runs - 1]); /* the last bin absorbs */
                    const double norm = finite_logsumexp(beta_s, runs, exp_floor);
                    for (int64_t r = 0; r < runs; ++r)
                        beta_s[r] -= norm;
                }
            }
            double *marginal = log_marginal + row;
            for (int64_t r = 0; r < runs; ++r)
                marginal[r] = log_posterior[row + r] + beta_s[r];
            const double norm = finite_logsumexp(marginal, runs, exp_floor);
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
