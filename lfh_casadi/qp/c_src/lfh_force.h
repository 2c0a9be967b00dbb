/*
 * lfh_force.h -- stable C API of the generated CBF-QP haptic force solver.
 *
 * This header is handwritten and does not change with the solver size; the
 * size (spatial dimension d and number of constraint slots m_max) is fixed
 * when the folder is generated (`lfh codegen --dim 3 --m-max 16`) and can be
 * queried with lfh_force_dim() / lfh_force_m_max().
 *
 * What one call computes
 * ----------------------
 * For the double integrator with velocity x_v and the operator's reference
 * acceleration u_ref, and rows i = 0..n_rows-1 (each a barrier h_i with
 * gradient g_i and Hessian H_i, gains k1_i, k2_i), the call solves
 *
 *     u_cbf = argmin_u 1/2 |u - u_ref|^2
 *             s.t.  x_v' H_i x_v + g_i' u + k2_i g_i' x_v + k1_i h_i >= 0
 *
 * and returns the haptic force F = k_f (u_cbf - u_ref), scaled down to
 * |F| = f_max (1 - 2e-15) if it is larger than f_max (direction kept).  u_cbf and the multipliers mu are
 * those of the QP (they are not changed by the saturation of F).
 *
 * Units (SI): x_v [m/s], u_ref [m/s^2], h [m], g [1], H [1/m], k1 [1/s^2],
 * k2 [1/s], k_f [N/(m/s^2)], f_max [N], F [N], u_cbf [m/s^2].
 *
 * Array layout: row-major C arrays, one row per constraint.
 *     x_v[d], u_ref[d]                 d = lfh_force_dim()
 *     h[n], k1[n], k2[n], mask[n]      n = n_rows <= lfh_force_m_max()
 *     g[n*d]     g[i*d + j]     = dh_i/dx_j
 *     H[n*d*d]   H[(i*d+r)*d+c] = d2h_i/dx_r dx_c   (H may be NULL: all 0)
 *     mask       NULL = every row used; else row i used iff mask[i] != 0
 *
 * Status (return value, bit flags; 0 = a clean solve)
 * ---------------------------------------------------
 *   LFH_RELAXED        the used rows admit no u: the answer of the relaxed QP
 *                      min 1/2|u-u_ref|^2 + W/2|s|^2 s.t. rows + s >= 0
 *                      (W = 1e6), finite and continuous, is returned
 *   LFH_DEGENERATE     a used row had |g| <= 1e-9, a non-finite or absurd
 *                      (|x| > 1e8) entry or a negative gain: it was ignored
 *   LFH_BAD_INPUT      x_v, u_ref, k_f or f_max unusable (non-finite, |x| >
 *                      1e8, k_f < 0, f_max < 0 or NaN): F = 0, mu = 0,
 *                      u_cbf = u_ref (or 0 if u_ref itself is unusable)
 *   LFH_SOLVER_FAILED  the QP solver returned a non-finite answer: F = 0
 *   LFH_SATURATED      |F| exceeded f_max and was scaled to f_max
 *   LFH_BAD_ARGUMENT   a programming error: work or F is NULL, n_rows < 0
 *                      or > m_max, a required row array is NULL with
 *                      n_rows > 0, or the work memory is not initialised:
 *                      F = 0 (when F is not NULL), nothing else is written
 *
 * Whatever the bytes of the input arrays are (NaN, inf, denormals, huge or
 * tiny values), the call returns, and F is finite with |F| <= f_max.
 *
 * Work memory and allocation
 * --------------------------
 * All scratch memory lives in one caller-owned block: either a buffer of
 * lfh_force_work_size() bytes aligned to LFH_FORCE_WORK_ALIGN, handed to
 * lfh_force_work_init() (no allocation at all), or lfh_force_work_create(),
 * which allocates once.  lfh_force_eval() never reaches the system
 * allocator: the QP solver's workspaces live in a persistent region of the
 * work block, set up by the first call that needs each (the hard QP on the
 * first call, the relaxed QP on the first infeasible constraint set; that
 * call takes about 10 us longer here) and reused by every later call,
 * which then allocates nothing; any other request of the solver is served
 * from an arena inside the work block.  lfh_force_work_warm_up() sets both
 * up: call it once before the servo loop starts.
 *
 * Thread safety
 * -------------
 * One work block per thread: calls with distinct work blocks may run
 * concurrently on different threads; a work block must not be used by two
 * calls at the same time.  The solver's internal state is thread-local.
 * The call takes no lock and makes no system call.
 */
#ifndef LFH_FORCE_H
#define LFH_FORCE_H

#include <stddef.h>

#ifdef __cplusplus
extern "C" {
#endif

#if defined(_WIN32)
#define LFH_API
#else
#define LFH_API __attribute__((visibility("default")))
#endif

/** Version of this C API; bumped on any incompatible change. */
#define LFH_FORCE_API_VERSION 1
/** Alignment (bytes) the caller's work buffer must have. */
#define LFH_FORCE_WORK_ALIGN 64

/** Status bits returned by lfh_force_eval(). */
enum lfh_force_status {
  LFH_OK = 0,
  LFH_RELAXED = 1,
  LFH_DEGENERATE = 2,
  LFH_BAD_INPUT = 4,
  LFH_SOLVER_FAILED = 8,
  LFH_SATURATED = 16,
  LFH_BAD_ARGUMENT = 32
};

/** Opaque work memory of one solver instance (one per thread). */
typedef struct lfh_force_work lfh_force_work;

/** LFH_FORCE_API_VERSION the library was built with. */
LFH_API int lfh_force_api_version(void);
/** Spatial dimension d (2 or 3). */
LFH_API int lfh_force_dim(void);
/** Number of constraint slots m_max (largest n_rows accepted). */
LFH_API int lfh_force_m_max(void);
/** Name of the generated CasADi function, e.g. "lfh_force_d3_m16". */
LFH_API const char *lfh_force_name(void);

/** Bytes of work memory one solver instance needs. */
LFH_API size_t lfh_force_work_size(void);
/**
 * Lay out a work block in the caller's buffer (no allocation).
 * Returns the work handle (== buf), or NULL if buf is NULL, misaligned or
 * smaller than lfh_force_work_size().
 */
LFH_API lfh_force_work *lfh_force_work_init(void *buf, size_t size);
/** Allocate and initialise a work block (call outside the servo loop). */
LFH_API lfh_force_work *lfh_force_work_create(void);
/** Free a block from lfh_force_work_create() (NULL is ignored). */
LFH_API void lfh_force_work_destroy(lfh_force_work *work);
/**
 * Set up the QP solver's workspaces in the work block (two calls: a
 * feasible and an infeasible constraint set), so that no call in the servo
 * loop pays for it.  Returns 0, or LFH_BAD_ARGUMENT for an invalid block.
 */
LFH_API int lfh_force_work_warm_up(lfh_force_work *work);

/**
 * Compute the haptic force of one step; see the top of this file.
 *
 * F[d] is always written (unless NULL); u_cbf[d] and mu[n_rows] are
 * optional outputs (NULL to skip).  Returns the status bits.
 */
LFH_API int lfh_force_eval(lfh_force_work *work,
                           const double *x_v, const double *u_ref,
                           int n_rows, const double *h, const double *g,
                           const double *H, const double *k1,
                           const double *k2, const unsigned char *mask,
                           double k_f, double f_max,
                           double *F, double *u_cbf, double *mu);

/**
 * lfh_force_eval() with the inputs packed in one array, for language
 * bindings (fewer arguments to marshal).  in[] holds, back to back:
 *     x_v[d], u_ref[d], k_f, f_max, h[n], k1[n], k2[n], g[n*d],
 *     and H[n*d*d] if with_H != 0                       (n = n_rows)
 * out[] receives F[d], u_cbf[d], mu[n].  mask may be NULL.
 */
LFH_API int lfh_force_eval_packed(lfh_force_work *work, int n_rows,
                                  int with_H, const double *in,
                                  const unsigned char *mask, double *out);

/**
 * Bound buffers, for language bindings whose per-argument cost dominates
 * (one pointer argument per call).  lfh_force_bind() keeps in[] and out[]
 * in the work block; each lfh_force_eval_bound() then reads one step from
 * in[] (lfh_force_bound_size() doubles, fixed slots, m = m_max):
 *     n_rows, with_H, with_mask, k_f, f_max, x_v[d], u_ref[d],
 *     h[m], k1[m], k2[m], mask[m], g[m*d], H[m*d*d]
 * (rows 0..n_rows-1 of each slot array are used; with_H / with_mask = 0
 * mean H = 0 / every row used; mask[i] != 0 marks a used row) and writes
 * F[d], u_cbf[d], mu[n_rows] to out[].  n_rows must be an integer in
 * [0, m_max], else LFH_BAD_ARGUMENT and F = 0.  The buffers must outlive
 * the binding; lfh_force_bind() again replaces them.
 */
LFH_API int lfh_force_bound_size(void);
LFH_API int lfh_force_bind(lfh_force_work *work, const double *in,
                           double *out);
LFH_API int lfh_force_eval_bound(lfh_force_work *work);

/**
 * Evaluate n_problems independent steps, each with n_rows rows, laid out
 * back to back (problem p's x_v starts at x_v + p*d, its g at
 * g + p*n_rows*d, and so on; k_f[p], f_max[p]; H and mask may be NULL).
 * status[p] receives each step's status (required); u_cbf, mu and
 * elapsed_ns (wall time of each step's lfh_force_eval, in ns) may be NULL.
 * Returns 0, or LFH_BAD_ARGUMENT if an argument is unusable.
 */
LFH_API int lfh_force_eval_batch(lfh_force_work *work, long n_problems,
                                 int n_rows, const double *x_v,
                                 const double *u_ref, const double *h,
                                 const double *g, const double *H,
                                 const double *k1, const double *k2,
                                 const unsigned char *mask, const double *k_f,
                                 const double *f_max, double *F,
                                 double *u_cbf, double *mu, int *status,
                                 double *elapsed_ns);

/**
 * Allocation diagnostics of every call made with this work block since
 * lfh_force_work_init(): the largest number of arena bytes one call used
 * for the QP solver's internal requests (*peak), the arena capacity (*cap),
 * and how many requests did not fit and went to the system allocator
 * (returned; 0 means no call allocated; -1 for an invalid work block).
 * Pointers may be NULL.
 */
LFH_API long lfh_force_arena_stats(const lfh_force_work *work, size_t *peak,
                                   size_t *cap);

/**
 * Bytes of the work block's persistent region in use: the QP solver's
 * workspaces, set up by the first call that needs each (the hard QP, and
 * the relaxed QP when a constraint set is infeasible) and reused by every
 * later call, which then allocates nothing (0 for an invalid work block).
 */
LFH_API size_t lfh_force_persistent_bytes(const lfh_force_work *work);

#ifdef __cplusplus
}
#endif

#endif /* LFH_FORCE_H */
