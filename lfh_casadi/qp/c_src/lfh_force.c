/*
 * lfh_force.c -- handwritten wrapper around the CasADi-generated force
 * function: passes the row-major C arrays of lfh_force.h to the generated
 * function (which takes that layout; short arrays are copied into its
 * slots), saturates |F| <= f_max, and serves the QP solver's malloc/free
 * from the caller's work memory.
 *
 * The arena works by link-time wrapping: the library is linked with
 * -Wl,--wrap=malloc -Wl,--wrap=free, so the calls of the generated code and
 * of the static daqp library reach __wrap_malloc / __wrap_free below.  While
 * a thread is inside lfh_force_eval() its requests are bump-allocated from
 * that call's work block (free is then a no-op); outside a call they go to
 * the system allocator unchanged.
 *
 * daqp's workspace persists in the work block.  CasADi's generated QP glue
 * sets up daqp's workspace (allocation, LDP transform) and frees it on every
 * call; lfh codegen patches the glue to call lfh_daqp_setup() and
 * lfh_daqp_release() below instead.  The first call of each QP sets it up
 * with setup_daqp(), its memory bump-allocated from the work block's
 * persistent region; later calls only redo the data-dependent part of
 * setup_daqp() (update_ldp() of M, v, d and the constraint states, then
 * activate_constraints()), which gives bit for bit the same answers in
 * about 0.4 us less.  The Hessian is a constant of the graph; it is still
 * compared, and a different one is set up afresh.
 */
#include "lfh_force.h"
#include "lfh_force_config.h" /* generated: LFH_DIM, LFH_M_MAX, LFH_FN, ... */

#include <daqp/api.h>
#include <daqp/auxiliary.h>
#include <daqp/utils.h>

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#define LFH_CAT_(a, b) a##b
#define LFH_CAT(a, b) LFH_CAT_(a, b)
#define LFH_FN_WORK LFH_CAT(LFH_FN, _work)

#define LFH_D LFH_DIM
#define LFH_M LFH_M_MAX
#define LFH_MAGIC 0x4c464846u /* "LFHF" */
#define LFH_ALIGN_UP(x) (((x) + (size_t)LFH_FORCE_WORK_ALIGN - 1) & \
                         ~((size_t)LFH_FORCE_WORK_ALIGN - 1))

/* CasADi input / output slots (see cbf_qp.py). */
enum { IN_XV, IN_UREF, IN_H, IN_G, IN_HESS, IN_K1, IN_K2, IN_MASK, IN_KF, N_IN };
enum { OUT_U, OUT_F, OUT_MU, OUT_STATUS, N_OUT };

/* One persistent daqp workspace (the hard and the relaxed QP have one each). */
struct lfh_daqp_slot {
  int ready, n, m; /* ready: 0 free, 1 set up, -1 did not fit (per-call path) */
  const double *H; /* the Hessian it was set up with (n*n, in perm) */
  DAQPWorkspace ws;
};

struct lfh_force_work {
  uint32_t magic;
  /* arena */
  char *arena;
  size_t arena_cap, arena_used, arena_peak;
  long heap_fallbacks;
  /* persistent region: daqp workspaces kept between calls */
  char *perm;
  size_t perm_cap, perm_used;
  int perm_mode; /* 1 while lfh_daqp_setup() allocates in perm */
  struct lfh_daqp_slot daqp[2];
  struct lfh_daqp_slot *daqp_live; /* the slot whose copy the glue is using */
  /* CasADi work vectors */
  const casadi_real **arg;
  casadi_real **res;
  casadi_int *iw;
  casadi_real *w;
  /* slots for short or missing inputs, and the outputs, of the generated function */
  casadi_real in[2 * LFH_D + LFH_M * (5 + LFH_D + LFH_D * LFH_D) + 1];
  casadi_real out[2 * LFH_D + LFH_M + 1];
  /* buffers of lfh_force_bind() (NULL until bound) */
  const double *bound_in;
  double *bound_out;
};

/* Offsets of the inputs inside work->in. */
#define OFF_XV 0
#define OFF_UREF (OFF_XV + LFH_D)
#define OFF_H (OFF_UREF + LFH_D)
#define OFF_G (OFF_H + LFH_M)
#define OFF_HESS (OFF_G + LFH_M * LFH_D)
#define OFF_K1 (OFF_HESS + LFH_M * LFH_D * LFH_D)
#define OFF_K2 (OFF_K1 + LFH_M)
#define OFF_MASK (OFF_K2 + LFH_M)
#define OFF_KF (OFF_MASK + LFH_M)

static _Thread_local struct lfh_force_work *lfh_active = NULL;

/* ---------------------------------------------------------------- arena */

void *__real_malloc(size_t size);
void __real_free(void *ptr);
void *__wrap_malloc(size_t size);
void __wrap_free(void *ptr);

void *__wrap_malloc(size_t size) {
  struct lfh_force_work *w = lfh_active;
  if (w && w->perm_mode) {
    size_t start = (w->perm_used + 15u) & ~(size_t)15u;
    if (size <= w->perm_cap && start <= w->perm_cap - size) {
      w->perm_used = start + size;
      return w->perm + start;
    }
    w->perm_mode = 2; /* does not fit: lfh_daqp_setup() gives up persistence */
  }
  if (w) {
    size_t start = (w->arena_used + 15u) & ~(size_t)15u;
    if (size <= w->arena_cap && start <= w->arena_cap - size) {
      w->arena_used = start + size;
      if (w->arena_used > w->arena_peak) w->arena_peak = w->arena_used;
      return w->arena + start;
    }
    w->heap_fallbacks++; /* does not fit: counted, served by the system */
  }
  return __real_malloc(size);
}

void __wrap_free(void *ptr) {
  struct lfh_force_work *w = lfh_active;
  if (ptr == NULL) return;
  if (w && (char *)ptr >= w->arena && (char *)ptr < w->arena + w->arena_cap)
    return; /* arena memory is reclaimed when the call ends */
  if (w && (char *)ptr >= w->perm && (char *)ptr < w->perm + w->perm_cap)
    return; /* persistent memory lives as long as the work block */
  __real_free(ptr);
}

/* daqp times its setup and solve with clock_gettime (for its statistics,
 * which nothing here reads).  The library is linked with
 * -Wl,--wrap=clock_gettime: inside a call the clock reads as zero, so a
 * call makes no system call at all; outside a call it is the real clock. */
int __real_clock_gettime(clockid_t clk, struct timespec *ts);
int __wrap_clock_gettime(clockid_t clk, struct timespec *ts);

int __wrap_clock_gettime(clockid_t clk, struct timespec *ts) {
  if (lfh_active) {
    ts->tv_sec = 0;
    ts->tv_nsec = 0;
    return 0;
  }
  return __real_clock_gettime(clk, ts);
}

/* ------------------------------------------------ persistent daqp setup */

int lfh_daqp_setup(DAQPProblem *qp, DAQPWorkspace *work, c_float *setup_time);
void lfh_daqp_release(DAQPWorkspace *work);

/* Bitwise equality of n doubles (memcmp, inlined for the 9 of a 3x3 H). */
static int same_doubles(const double *a, const double *b, int n) {
  int i;
  for (i = 0; i < n; ++i)
    if (memcmp(&a[i], &b[i], sizeof(double)) != 0) return 0;
  return 1;
}

static struct lfh_daqp_slot *daqp_slot(struct lfh_force_work *w, int n, int m) {
  int k;
  for (k = 0; k < 2; ++k)
    if (w->daqp[k].ready && w->daqp[k].n == n && w->daqp[k].m == m)
      return &w->daqp[k];
  return NULL;
}

/* setup_daqp() for CasADi's glue: into the persistent workspace of this QP
 * (set up on first use), copied to *work for the solve. */
int lfh_daqp_setup(DAQPProblem *qp, DAQPWorkspace *work, c_float *setup_time) {
  struct lfh_force_work *w = lfh_active;
  struct lfh_daqp_slot *s;
  DAQPSettings *settings;
  double *h_copy;
  size_t hbytes, mark;
  int k, flag, fits;
  if (!w) return setup_daqp(qp, work, setup_time);
  w->daqp_live = NULL;
  hbytes = (size_t)qp->n * (size_t)qp->n * sizeof(double);
  s = daqp_slot(w, qp->n, qp->m);
  if (s && qp->H && same_doubles(s->H, qp->H, qp->n * qp->n)) {
    s->ws.qp = qp;
    s->ws.settings = work->settings;
    flag = update_ldp(UPDATE_M + UPDATE_v + UPDATE_d + UPDATE_sense, &s->ws);
    if (flag < 0) return flag;
    flag = activate_constraints(&s->ws);
    if (flag < 0) return flag;
    *setup_time = 0;
    *work = s->ws;
    w->daqp_live = s;
    return 1;
  }
  /* first use (or another Hessian): a free slot, else the per-call path */
  for (k = 0, s = NULL; k < 2 && !s; ++k)
    if (w->daqp[k].ready == 0) s = &w->daqp[k];
  if (!s || !qp->H) return setup_daqp(qp, work, setup_time);
  settings = work->settings;
  memset(work, 0, sizeof *work); /* as before the very first setup */
  work->settings = settings;
  mark = w->perm_used;
  w->perm_mode = 1;
  h_copy = (double *)__wrap_malloc(hbytes);
  flag = setup_daqp(qp, work, setup_time);
  fits = w->perm_mode == 1;
  w->perm_mode = 0;
  if (!fits) s->ready = -1; /* perm too small: this QP takes the per-call path */
  if (flag < 0) w->perm_used = mark;
  if (flag < 0 || !fits) return flag; /* either way *work serves this call */
  memcpy(h_copy, qp->H, hbytes);
  s->H = h_copy;
  s->n = qp->n;
  s->m = qp->m;
  s->ws = *work;
  s->ready = 1;
  w->daqp_live = s;
  return flag;
}

/* free_daqp_workspace() + free_daqp_ldp() for CasADi's glue: a persistent
 * workspace keeps its memory, and its state (daqp swaps some of its array
 * pointers while it iterates) goes back to its slot. */
void lfh_daqp_release(DAQPWorkspace *work) {
  struct lfh_force_work *w = lfh_active;
  if (w && w->daqp_live) {
    w->daqp_live->ws = *work;
    w->daqp_live = NULL;
    return;
  }
  free_daqp_workspace(work);
  free_daqp_ldp(work);
}

/* ----------------------------------------------------------- work memory */

static void sizes(casadi_int *sz_arg, casadi_int *sz_res, casadi_int *sz_iw,
                  casadi_int *sz_w) {
  *sz_arg = *sz_res = *sz_iw = *sz_w = 0;
  LFH_FN_WORK(sz_arg, sz_res, sz_iw, sz_w);
  if (*sz_arg < N_IN) *sz_arg = N_IN;
  if (*sz_res < N_OUT) *sz_res = N_OUT;
}

int lfh_force_api_version(void) { return LFH_FORCE_API_VERSION; }
int lfh_force_dim(void) { return LFH_D; }
int lfh_force_m_max(void) { return LFH_M; }
const char *lfh_force_name(void) { return LFH_FN_NAME; }

size_t lfh_force_work_size(void) {
  casadi_int a, r, i, w;
  sizes(&a, &r, &i, &w);
  return LFH_ALIGN_UP(sizeof(struct lfh_force_work)) +
         LFH_ALIGN_UP((size_t)a * sizeof(casadi_real *)) +
         LFH_ALIGN_UP((size_t)r * sizeof(casadi_real *)) +
         LFH_ALIGN_UP((size_t)i * sizeof(casadi_int)) +
         LFH_ALIGN_UP((size_t)w * sizeof(casadi_real)) +
         2 * LFH_ALIGN_UP((size_t)LFH_ARENA_BYTES); /* arena + perm */
}

lfh_force_work *lfh_force_work_init(void *buf, size_t size) {
  casadi_int a, r, i, w;
  struct lfh_force_work *wk = (struct lfh_force_work *)buf;
  char *p = (char *)buf;
  if (!buf || ((uintptr_t)buf % LFH_FORCE_WORK_ALIGN) != 0 ||
      size < lfh_force_work_size())
    return NULL;
  sizes(&a, &r, &i, &w);
  memset(wk, 0, sizeof *wk);
  p += LFH_ALIGN_UP(sizeof(struct lfh_force_work));
  wk->arg = (const casadi_real **)(void *)p;
  p += LFH_ALIGN_UP((size_t)a * sizeof(casadi_real *));
  wk->res = (casadi_real **)(void *)p;
  p += LFH_ALIGN_UP((size_t)r * sizeof(casadi_real *));
  wk->iw = (casadi_int *)(void *)p;
  p += LFH_ALIGN_UP((size_t)i * sizeof(casadi_int));
  wk->w = (casadi_real *)(void *)p;
  p += LFH_ALIGN_UP((size_t)w * sizeof(casadi_real));
  wk->arena = p;
  wk->arena_cap = LFH_ALIGN_UP((size_t)LFH_ARENA_BYTES);
  p += wk->arena_cap;
  /* the persistent region holds what one call's arena holds (both QPs) */
  wk->perm = p;
  wk->perm_cap = wk->arena_cap;
  wk->magic = LFH_MAGIC;
  return wk;
}

lfh_force_work *lfh_force_work_create(void) {
  size_t n = lfh_force_work_size();
  void *buf = aligned_alloc(LFH_FORCE_WORK_ALIGN, LFH_ALIGN_UP(n));
  lfh_force_work *wk = lfh_force_work_init(buf, n);
  if (!wk) free(buf);
  return wk;
}

void lfh_force_work_destroy(lfh_force_work *work) {
  if (work) {
    work->magic = 0;
    free(work);
  }
}

long lfh_force_arena_stats(const lfh_force_work *work, size_t *peak,
                           size_t *cap) {
  if (!work || work->magic != LFH_MAGIC) return -1;
  if (peak) *peak = work->arena_peak;
  if (cap) *cap = work->arena_cap;
  return work->heap_fallbacks;
}

int lfh_force_work_warm_up(lfh_force_work *work) {
  /* rows u_0 >= 1 and -u_0 >= 1 (x_v = 0): infeasible, so both QPs run */
  static const double zero[LFH_D], h[2] = {-1.0, -1.0}, k1[2] = {1.0, 1.0},
                      k2[2] = {0.0, 0.0};
  double g[2 * LFH_D] = {0}, F[LFH_D];
  int st;
  if (!work || work->magic != LFH_MAGIC) return LFH_BAD_ARGUMENT;
  g[0] = 1.0;
  g[LFH_D] = -1.0;
  st = lfh_force_eval(work, zero, zero, 0, NULL, NULL, NULL, NULL, NULL, NULL,
                      1.0, 1.0, F, NULL, NULL);
  if (st & LFH_BAD_ARGUMENT) return LFH_BAD_ARGUMENT;
  if (LFH_M >= 2) /* with one row a set is never infeasible */
    st = lfh_force_eval(work, zero, zero, 2, h, g, NULL, k1, k2, NULL, 1.0,
                        1.0, F, NULL, NULL);
  return (st & LFH_BAD_ARGUMENT) ? LFH_BAD_ARGUMENT : 0;
}

size_t lfh_force_persistent_bytes(const lfh_force_work *work) {
  return (work && work->magic == LFH_MAGIC) ? work->perm_used : 0;
}

/* ------------------------------------------------------------ evaluation */

/* Euclidean norm without overflow or underflow for any finite v. */
static double norm_d(const double *v) {
  double s = 0.0, t = 0.0;
  int j;
  for (j = 0; j < LFH_D; ++j) s = fabs(v[j]) > s ? fabs(v[j]) : s; /* v is finite */
  if (!(s > 0.0) || !isfinite(s)) return s;
  for (j = 0; j < LFH_D; ++j) t += (v[j] / s) * (v[j] / s);
  return s * sqrt(t);
}

static void zero(double *v, int n) {
  int j;
  if (v)
    for (j = 0; j < n; ++j) v[j] = 0.0;
}

/* Hessians of the rows when the caller passes H = NULL. */
static const casadi_real lfh_zero_hessians[LFH_M * LFH_D * LFH_D];

/* lfh_force_eval() with the mask given as bytes (mask8) or as doubles
 * (maskd, from lfh_force_eval_bound()); at most one of them is not NULL.
 * full != 0: h, g, H, k1, k2 (and maskd) have LFH_M slots. */
static int eval_core(lfh_force_work *work, const double *x_v,
                     const double *u_ref, int n_rows, const double *h,
                     const double *g, const double *H, const double *k1,
                     const double *k2, const unsigned char *mask8,
                     const double *maskd, int full, double k_f, double f_max,
                     double *F, double *u_cbf, double *mu) {
  casadi_real *in, *out;
  int i, j, status, flag;
  double nf;

  if (!F) return LFH_BAD_ARGUMENT;
  zero(F, LFH_D);
  if (!work || work->magic != LFH_MAGIC || n_rows < 0 || n_rows > LFH_M ||
      (n_rows > 0 && (!h || !g || !k1 || !k2)))
    return LFH_BAD_ARGUMENT;
  in = work->in;
  out = work->out;

  /* The generated function takes C's row-major g and H (see
   * cbf_qp.force_function_row_major) and LFH_M slots per row array.  Arrays
   * with LFH_M rows (or `full` ones, which have LFH_M slots) are passed as
   * they are; shorter ones are copied into slots, and slots >= n_rows keep
   * whatever an earlier call left: the generated function reads an unused
   * slot's data only under a selection on its mask, so those values cannot
   * reach any output (tests/lfh_casadi/qp/test_codegen.py checks it with junk left
   * behind).  Values are not inspected here: the generated function
   * classifies every entry itself. */
  if (!x_v) {
    for (j = 0; j < LFH_D; ++j) in[OFF_XV + j] = NAN;
    x_v = in + OFF_XV;
  }
  if (!u_ref) {
    for (j = 0; j < LFH_D; ++j) in[OFF_UREF + j] = NAN;
    u_ref = in + OFF_UREF;
  }
  if (!full && n_rows < LFH_M) {
    if (n_rows > 0) {
      memcpy(in + OFF_H, h, sizeof(double) * (size_t)n_rows);
      memcpy(in + OFF_K1, k1, sizeof(double) * (size_t)n_rows);
      memcpy(in + OFF_K2, k2, sizeof(double) * (size_t)n_rows);
      memcpy(in + OFF_G, g, sizeof(double) * (size_t)n_rows * LFH_D);
      if (H)
        memcpy(in + OFF_HESS, H,
               sizeof(double) * (size_t)n_rows * LFH_D * LFH_D);
    }
    h = in + OFF_H;
    k1 = in + OFF_K1;
    k2 = in + OFF_K2;
    g = in + OFF_G;
    if (H) H = in + OFF_HESS;
  }
  if (!H) H = lfh_zero_hessians;
  for (i = 0; i < n_rows; ++i)
    in[OFF_MASK + i] = mask8 ? (mask8[i] != 0 ? 1.0 : 0.0)
                             : maskd ? (maskd[i] != 0.0 ? 1.0 : 0.0) : 1.0;
  for (i = n_rows; i < LFH_M; ++i) in[OFF_MASK + i] = 0.0;
  in[OFF_KF] = k_f;

  work->arg[IN_XV] = x_v;
  work->arg[IN_UREF] = u_ref;
  work->arg[IN_H] = h;
  work->arg[IN_G] = g;
  work->arg[IN_HESS] = H;
  work->arg[IN_K1] = k1;
  work->arg[IN_K2] = k2;
  work->arg[IN_MASK] = in + OFF_MASK;
  work->arg[IN_KF] = in + OFF_KF;
  work->res[OUT_U] = out;
  work->res[OUT_F] = out + LFH_D;
  work->res[OUT_MU] = out + 2 * LFH_D;
  work->res[OUT_STATUS] = out + 2 * LFH_D + LFH_M;

  work->arena_used = 0; /* peak and fallbacks accumulate over calls */
  lfh_active = work;
  flag = LFH_FN(work->arg, work->res, work->iw, work->w, 0);
  lfh_active = NULL;

  if (flag != 0) {
    status = LFH_SOLVER_FAILED;
    for (j = 0; j < LFH_D; ++j) out[j] = u_ref[j];
    zero(out + LFH_D, LFH_D + LFH_M);
  } else {
    double s = out[2 * LFH_D + LFH_M];
    status = (s >= 0.0 && s < 16.0) ? (int)s : LFH_SOLVER_FAILED;
  }

  /* f_max: NaN or negative is bad input; +inf means no saturation. */
  if (!(f_max >= 0.0)) {
    if (!(status & LFH_BAD_INPUT)) /* u_ref is usable: u_cbf = u_ref */
      for (j = 0; j < LFH_D; ++j) out[j] = u_ref[j];
    status |= LFH_BAD_INPUT;
    zero(out + LFH_D, LFH_D + LFH_M);
  }
  /* Last line of defence: nothing non-finite leaves the call. */
  for (j = 0; j < LFH_D; ++j)
    if (!isfinite(out[LFH_D + j])) {
      status |= LFH_SOLVER_FAILED;
      zero(out + LFH_D, LFH_D + LFH_M);
      break;
    }
  for (j = 0; j < LFH_D; ++j) F[j] = out[LFH_D + j];
  nf = norm_d(F);
  if (f_max >= 0.0 && nf > f_max) {
    /* aim 8 ulps below f_max so that |F| <= f_max holds for any rounding
     * of the norm (the caller's, too) */
    double scale = (f_max / nf) * (1.0 - 8.0 * 2.220446049250313e-16);
    for (j = 0; j < LFH_D; ++j) F[j] *= scale;
    status |= LFH_SATURATED;
  }
  if (u_cbf)
    for (j = 0; j < LFH_D; ++j)
      u_cbf[j] = isfinite(out[j]) ? out[j] : 0.0;
  if (mu)
    for (i = 0; i < n_rows; ++i) {
      double v = out[2 * LFH_D + i];
      mu[i] = isfinite(v) ? v : 0.0;
    }
  return status;
}

int lfh_force_eval(lfh_force_work *work, const double *x_v,
                   const double *u_ref, int n_rows, const double *h,
                   const double *g, const double *H, const double *k1,
                   const double *k2, const unsigned char *mask, double k_f,
                   double f_max, double *F, double *u_cbf, double *mu) {
  return eval_core(work, x_v, u_ref, n_rows, h, g, H, k1, k2, mask, NULL, 0,
                   k_f, f_max, F, u_cbf, mu);
}

int lfh_force_eval_packed(lfh_force_work *work, int n_rows, int with_H,
                          const double *in, const unsigned char *mask,
                          double *out) {
  const double *h, *k1, *k2, *g;
  if (!in || !out || n_rows < 0 || n_rows > LFH_M) {
    if (out) zero(out, LFH_D);
    return LFH_BAD_ARGUMENT;
  }
  h = in + 2 * LFH_D + 2;
  k1 = h + n_rows;
  k2 = k1 + n_rows;
  g = k2 + n_rows;
  return lfh_force_eval(work, in, in + LFH_D, n_rows, h, g,
                        with_H ? g + n_rows * LFH_D : NULL, k1, k2, mask,
                        in[2 * LFH_D], in[2 * LFH_D + 1], out, out + LFH_D,
                        out + 2 * LFH_D);
}

/* Offsets inside the array of lfh_force_bind() (see lfh_force.h); its row
 * arrays have LFH_M slots, in the layout of the generated function. */
#define BD_XV 5
#define BD_UREF (BD_XV + LFH_D)
#define BD_H (BD_UREF + LFH_D)
#define BD_K1 (BD_H + LFH_M)
#define BD_K2 (BD_K1 + LFH_M)
#define BD_MASK (BD_K2 + LFH_M)
#define BD_G (BD_MASK + LFH_M)
#define BD_HESS (BD_G + LFH_M * LFH_D)
#define BD_SIZE (BD_HESS + LFH_M * LFH_D * LFH_D)

int lfh_force_bound_size(void) { return BD_SIZE; }

int lfh_force_bind(lfh_force_work *work, const double *in, double *out) {
  if (!work || work->magic != LFH_MAGIC || !in || !out) return LFH_BAD_ARGUMENT;
  work->bound_in = in;
  work->bound_out = out;
  return 0;
}

int lfh_force_eval_bound(lfh_force_work *work) {
  const double *in;
  double *out, nd;
  int n;
  if (!work || work->magic != LFH_MAGIC || !work->bound_in) return LFH_BAD_ARGUMENT;
  in = work->bound_in;
  out = work->bound_out;
  nd = in[0];
  if (!(nd >= 0.0 && nd <= (double)LFH_M) || nd != (double)(int)nd) {
    zero(out, LFH_D);
    return LFH_BAD_ARGUMENT;
  }
  n = (int)nd;
  return eval_core(work, in + BD_XV, in + BD_UREF, n, in + BD_H, in + BD_G,
                   in[1] != 0.0 ? in + BD_HESS : NULL, in + BD_K1, in + BD_K2,
                   NULL, in[2] != 0.0 ? in + BD_MASK : NULL, 1, in[3], in[4],
                   out, out + LFH_D, out + 2 * LFH_D);
}

static double now_ns(void) {
  struct timespec ts;
  __real_clock_gettime(CLOCK_MONOTONIC, &ts); /* the real clock, not daqp's */
  return (double)ts.tv_sec * 1e9 + (double)ts.tv_nsec;
}

int lfh_force_eval_batch(lfh_force_work *work, long n_problems, int n_rows,
                         const double *x_v, const double *u_ref,
                         const double *h, const double *g, const double *H,
                         const double *k1, const double *k2,
                         const unsigned char *mask, const double *k_f,
                         const double *f_max, double *F, double *u_cbf,
                         double *mu, int *status, double *elapsed_ns) {
  long p;
  const long d = LFH_D, n = n_rows;
  if (!work || work->magic != LFH_MAGIC || n_problems < 0 || n_rows < 0 ||
      n_rows > LFH_M || !x_v || !u_ref || !k_f || !f_max || !F || !status ||
      (n_rows > 0 && (!h || !g || !k1 || !k2)))
    return LFH_BAD_ARGUMENT;
  for (p = 0; p < n_problems; ++p) {
    double t0 = 0.0;
    if (elapsed_ns) t0 = now_ns();
    status[p] = lfh_force_eval(
        work, x_v + p * d, u_ref + p * d, n_rows, h ? h + p * n : NULL,
        g ? g + p * n * d : NULL, H ? H + p * n * d * d : NULL,
        k1 ? k1 + p * n : NULL, k2 ? k2 + p * n : NULL,
        mask ? mask + p * n : NULL, k_f[p], f_max[p], F + p * d,
        u_cbf ? u_cbf + p * d : NULL, mu ? mu + p * n : NULL);
    if (elapsed_ns) elapsed_ns[p] = now_ns() - t0;
  }
  return 0;
}
