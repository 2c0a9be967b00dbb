/*
 * lfh_servo.c -- the haptic servo of lfh_servo.h: the control law of one
 * tick around lfh_force_eval(), the triple buffers that hand the inputs to
 * the servo thread, and the ring of per-tick records.
 *
 * Triple buffer (one per input): three buffers; the writer owns `back`, the
 * reader (the servo thread) owns `front`, and `mid` holds the third one's
 * index, with NEW set when it holds a set the reader has not taken yet.
 *   writer: fill buf[back]; back = exchange(mid, back | NEW) & 3   (acq_rel)
 *   reader: if (mid & NEW) front = exchange(mid, front) & 3        (acq_rel)
 * Both sides are wait-free; the release of each exchange publishes what its
 * side wrote, the acquire makes the other side's writes visible, so a tick
 * reads a set whole.  Writers of one input serialise on a spin flag.
 *
 * Ring: slots of lfh_servo_record_size() bytes; head is written by the
 * servo thread only, tail by the drainer only (release / acquire pairs).
 */
#include "lfh_servo.h"
#include "lfh_force_config.h" /* generated: LFH_DIM, LFH_M_MAX */

#include <math.h>
#include <stdalign.h>
#include <stdatomic.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#define D LFH_DIM
#define M LFH_M_MAX
#ifndef LFH_SERVO_MAX_ROWS
#define LFH_SERVO_MAX_ROWS 128
#endif
#define MAXR (LFH_SERVO_MAX_ROWS > M ? LFH_SERVO_MAX_ROWS : M)
#define G LFH_SERVO_MAX_GROUPS
#define NHIST LFH_SERVO_STATE_HISTORY
#define LIMIT 1e8 /* |x| above this is absurd (cbf_qp.LIMIT) */
#define NEW 4u
#define CACHE_LINE 64
#define SERVO_MAGIC 0x4c465356u /* "LFSV" */

/* ------------------------------------------------------------- the sets */

struct state_set {
  uint64_t id;
  double x_p[D], x_v[D], stamp;
};

struct rows_set {
  uint64_t id;
  int n, has_H, has_xp;
  double stamp;
  double x_p[D];
  double h[MAXR];
  double g[MAXR * D];
  double H[MAXR * D * D];
  int32_t group[MAXR];
};

struct gains_set {
  uint64_t id;
  int n;
  double ramp_s;
  double k1[G], k2[G];
};

struct settings_set {
  uint64_t id;
  lfh_servo_settings s;
};

struct tb {
  alignas(CACHE_LINE) _Atomic unsigned mid;
  atomic_flag wlock;
  unsigned back;   /* the writer's (under wlock) */
  uint64_t next_id; /* the writer's (under wlock) */
  alignas(CACHE_LINE) unsigned front; /* the reader's */
};

struct hist_entry {
  double x_p[D], x_v[D], stamp;
};

struct lfh_servo {
  uint32_t magic;
  lfh_force_work *work;
  /* inputs */
  struct tb tb_state, tb_rows, tb_gains, tb_settings;
  struct state_set state[3];
  struct rows_set rows[3];
  struct gains_set gains[3];
  struct settings_set settings[3];
  /* the servo thread's state */
  uint64_t n_ticks;
  int first_tick_done;
  double last_t, scale;
  struct hist_entry hist[NHIST];
  int n_hist, hist_next;
  int ref_state;     /* 0: no x_p(t_r) yet, 1: extrapolated past the newest state, 2: final */
  double x_p_ref[D]; /* x_p(t_r) of the current rows */
  double k0_1[G], k0_2[G]; /* gains at the start of the running ramp */
  double a_last;           /* the ramp fraction of the last tick */
  double ramp_t0;
  int ramp_started;
  /* scratch of one tick */
  double hp[MAXR];
  int sel[M];
  double qh[M], qg[M * D], qH[M * D * D], qk1[M], qk2[M], qmu[M];
  unsigned char *last; /* the last record (record_size bytes) */
  /* ring */
  size_t rec_size;
  long cap;
  unsigned char *slots;
  alignas(CACHE_LINE) _Atomic uint64_t head; /* producer */
  _Atomic uint64_t overflows;
  _Atomic uint64_t ticks;
  alignas(CACHE_LINE) _Atomic uint64_t tail; /* consumer */
  atomic_flag drain_lock;
};

/* ------------------------------------------------------ triple buffers */

static void tb_init(struct tb *b) {
  atomic_init(&b->mid, 1u);
  atomic_flag_clear(&b->wlock);
  b->back = 2u;
  b->front = 0u;
  b->next_id = 1;
}

static unsigned tb_write_begin(struct tb *b, uint64_t *id) {
  while (atomic_flag_test_and_set_explicit(&b->wlock, memory_order_acquire)) {
  }
  *id = b->next_id++;
  return b->back;
}

static void tb_write_end(struct tb *b) {
  b->back = atomic_exchange_explicit(&b->mid, b->back | NEW, memory_order_acq_rel) & 3u;
  atomic_flag_clear_explicit(&b->wlock, memory_order_release);
}

/* The reader's side: takes the newest published buffer; 1 if it is new. */
static int tb_take(struct tb *b) {
  if (!(atomic_load_explicit(&b->mid, memory_order_relaxed) & NEW)) return 0;
  b->front = atomic_exchange_explicit(&b->mid, b->front, memory_order_acq_rel) & 3u;
  return 1;
}

/* ------------------------------------------------------------- helpers */

static int finite_all(const double *v, int n) {
  int j;
  for (j = 0; j < n; ++j)
    if (!(fabs(v[j]) <= LIMIT)) return 0;
  return 1;
}

static double norm3(const double *v) {
  return sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
}

static double clip(double x, double lo, double hi) {
  return x < lo ? lo : (x > hi ? hi : x);
}

static uint64_t next_pow2(long n) {
  uint64_t c = 2;
  while (c < (uint64_t)n) c <<= 1;
  return c;
}

int lfh_servo_api_version(void) { return LFH_SERVO_API_VERSION; }
int lfh_servo_max_rows(void) { return MAXR; }
size_t lfh_servo_record_size(void) {
  return sizeof(lfh_servo_record) + (size_t)M * sizeof(lfh_servo_row);
}
size_t lfh_servo_settings_size(void) { return sizeof(lfh_servo_settings); }

double lfh_servo_clock(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

#define FIELD(name) {#name, offsetof(lfh_servo_record, name), \
                     sizeof(((lfh_servo_record *)0)->name)}
#define ROWF(name) {"row." #name, offsetof(lfh_servo_row, name), \
                    sizeof(((lfh_servo_row *)0)->name)}
static const struct {
  const char *name;
  size_t offset, size;
} fields[] = {
    FIELD(tick), FIELD(rows_id), FIELD(gains_id), FIELD(state_id),
    FIELD(settings_id), FIELD(t), FIELD(stylus_mm), FIELD(x_vd), FIELD(x_p),
    FIELD(x_v), FIELD(delta_p), FIELD(u_ref), FIELD(u_cbf), FIELD(force),
    FIELD(force_device), FIELD(scale), FIELD(state_stamp), FIELD(rows_stamp),
    FIELD(tick_ns), FIELD(status), FIELD(n_rows),
    {"rows", offsetof(lfh_servo_record, rows), (size_t)M * sizeof(lfh_servo_row)},
    ROWF(index), ROWF(group), ROWF(h), ROWF(k1), ROWF(k2), ROWF(mu),
    {"row", 0, sizeof(lfh_servo_row)},
};

long lfh_servo_record_field(const char *name, long *size) {
  size_t i;
  if (!name) return -1;
  for (i = 0; i < sizeof fields / sizeof fields[0]; ++i)
    if (strcmp(name, fields[i].name) == 0) {
      if (size) *size = (long)fields[i].size;
      return (long)fields[i].offset;
    }
  return -1;
}

/* ------------------------------------------------------------ settings */

void lfh_servo_settings_default(lfh_servo_settings *s) {
  if (!s) return;
  memset(s, 0, sizeof *s);
  s->dt_ref = 0.5;
  s->k_f = 1.0;
  s->f_max = 10.0;
  s->stale_s = 0.1;
  s->ramp_s = 0.1;
  s->default_k1 = 1.0;
  s->default_k2 = 2.0;
  s->propagate_max_s = 0.1;
  s->scale_m_s_per_mm = 0.02;
  s->dead_band_mm = 5.0;
  s->max_speed_m_s = 2.0;
  /* world x = -device z, world y = -device x, world z = device y */
  s->axis[0 * 3 + 2] = -1.0;
  s->axis[1 * 3 + 0] = -1.0;
  s->axis[2 * 3 + 1] = 1.0;
  s->force_scale = 1.0;
  s->device_max_force_n = INFINITY;
  s->m_max = M;
  s->propagate = 1;
}

static int pos(double x) { return x > 0.0 && x <= LIMIT; }
static int nonneg(double x) { return x >= 0.0 && x <= LIMIT; }

const char *lfh_servo_settings_error(const lfh_servo_settings *s) {
  int i, j, k;
  if (!s) return "settings: NULL";
  if (!pos(s->dt_ref)) return "dt_ref: expected a finite time > 0 s";
  if (!nonneg(s->k_f)) return "k_f: expected a finite number >= 0";
  if (!pos(s->f_max)) return "f_max: expected a finite force > 0 N";
  if (!pos(s->stale_s)) return "stale_s: expected a finite time > 0 s";
  if (!pos(s->ramp_s)) return "ramp_s: expected a finite time > 0 s";
  if (!pos(s->default_k1)) return "default_k1: expected a finite gain > 0";
  if (!pos(s->default_k2)) return "default_k2: expected a finite gain > 0";
  if (!nonneg(s->propagate_max_s))
    return "propagate_max_s: expected a finite time >= 0 s";
  if (!finite_all(s->neutral_mm, 3)) return "neutral_mm: expected 3 finite numbers";
  if (!pos(s->scale_m_s_per_mm)) return "scale_m_s_per_mm: expected a finite number > 0";
  if (!nonneg(s->dead_band_mm)) return "dead_band_mm: expected a finite radius >= 0";
  if (!pos(s->max_speed_m_s)) return "max_speed_m_s: expected a finite speed > 0";
  if (!finite_all(s->axis, 9)) return "axis: expected 9 finite numbers";
  for (i = 0; i < 3; ++i)
    for (j = 0; j < 3; ++j) {
      double dot = 0.0;
      for (k = 0; k < 3; ++k) dot += s->axis[k * 3 + i] * s->axis[k * 3 + j];
      if (fabs(dot - (i == j ? 1.0 : 0.0)) > 1e-9)
        return "axis: expected an orthonormal 3x3 matrix (a signed permutation)";
    }
  if (!nonneg(s->force_scale)) return "force_scale: expected a finite number >= 0";
  if (!(s->device_max_force_n > 0.0))
    return "device_max_force_n: expected a force > 0 N (inf: no limit)";
  if (s->m_max < 1 || s->m_max > M)
    return "m_max: expected 1..lfh_force_m_max() rows (rebuild for more)";
  if (s->propagate != 0 && s->propagate != 1) return "propagate: expected 0 or 1";
  return NULL;
}

/* ---------------------------------------------------------- life cycle */

lfh_servo *lfh_servo_create(const lfh_servo_settings *s, long ring_capacity) {
  lfh_servo *sv;
  uint64_t cap;
  size_t bytes = (sizeof(struct lfh_servo) + CACHE_LINE - 1) / CACHE_LINE * CACHE_LINE;
  if (lfh_servo_settings_error(s) || ring_capacity < 1 || ring_capacity > (1L << 30))
    return NULL;
  sv = (lfh_servo *)aligned_alloc(CACHE_LINE, bytes);
  if (!sv) return NULL;
  memset(sv, 0, sizeof *sv);
  cap = next_pow2(ring_capacity);
  sv->rec_size = lfh_servo_record_size();
  sv->cap = (long)cap;
  sv->slots = (unsigned char *)calloc((size_t)cap, sv->rec_size);
  sv->last = (unsigned char *)calloc(1, sv->rec_size);
  sv->work = lfh_force_work_create();
  if (!sv->slots || !sv->last || !sv->work || lfh_force_work_warm_up(sv->work) != 0) {
    free(sv->slots);
    free(sv->last);
    lfh_force_work_destroy(sv->work);
    free(sv);
    return NULL;
  }
  /* touch every page of the ring now: calloc's fresh pages would otherwise
   * fault in one by one inside the ticks */
  {
    volatile unsigned char *pg = sv->slots;
    size_t off, bytes = (size_t)cap * sv->rec_size;
    for (off = 0; off < bytes; off += 4096) pg[off] = 0;
    pg[bytes - 1] = 0;
  }
  tb_init(&sv->tb_state);
  tb_init(&sv->tb_rows);
  tb_init(&sv->tb_gains);
  tb_init(&sv->tb_settings);
  /* the reader's front buffers start as "nothing received" (id 0), except
   * the settings, which are those given here (id 1) */
  sv->settings[0].s = *s;
  sv->settings[0].id = 1;
  sv->tb_settings.next_id = 2;
  sv->rows[0].stamp = NAN;
  sv->state[0].stamp = NAN;
  atomic_init(&sv->head, 0);
  atomic_init(&sv->tail, 0);
  atomic_init(&sv->overflows, 0);
  atomic_init(&sv->ticks, 0);
  atomic_flag_clear(&sv->drain_lock);
  sv->magic = SERVO_MAGIC;
  return sv;
}

void lfh_servo_destroy(lfh_servo *sv) {
  if (!sv) return;
  sv->magic = 0;
  free(sv->slots);
  free(sv->last);
  lfh_force_work_destroy(sv->work);
  free(sv);
}

#define BAD (-(long long)LFH_BAD_ARGUMENT)
#define OK(sv) ((sv) && (sv)->magic == SERVO_MAGIC)

/* ------------------------------------------------------------- setters */

long long lfh_servo_set_state(lfh_servo *sv, const double *x_p,
                              const double *x_v, double stamp) {
  struct state_set *b;
  uint64_t id;
  if (!OK(sv) || !x_p || !x_v) return BAD;
  b = &sv->state[tb_write_begin(&sv->tb_state, &id)];
  memcpy(b->x_p, x_p, sizeof b->x_p);
  memcpy(b->x_v, x_v, sizeof b->x_v);
  b->stamp = stamp;
  b->id = id;
  tb_write_end(&sv->tb_state);
  return (long long)id;
}

long long lfh_servo_set_rows(lfh_servo *sv, int n, const double *h,
                             const double *g, const double *H,
                             const int32_t *group, double stamp,
                             const double *x_p) {
  struct rows_set *b;
  uint64_t id;
  int i;
  if (!OK(sv) || n < 0 || n > MAXR || (n > 0 && (!h || !g || !group)) ||
      !(fabs(stamp) <= 1e300) || (x_p && !finite_all(x_p, D)))
    return BAD;
  for (i = 0; i < n; ++i)
    if (group[i] < 0) return BAD;
  b = &sv->rows[tb_write_begin(&sv->tb_rows, &id)];
  b->n = n;
  b->has_H = H != NULL;
  b->has_xp = x_p != NULL;
  b->stamp = stamp;
  if (x_p) memcpy(b->x_p, x_p, sizeof b->x_p);
  if (n > 0) {
    memcpy(b->h, h, sizeof(double) * (size_t)n);
    memcpy(b->g, g, sizeof(double) * (size_t)n * D);
    if (H) memcpy(b->H, H, sizeof(double) * (size_t)n * D * D);
    memcpy(b->group, group, sizeof(int32_t) * (size_t)n);
  }
  b->id = id;
  tb_write_end(&sv->tb_rows);
  return (long long)id;
}

long long lfh_servo_set_gains(lfh_servo *sv, int n, const double *k1,
                              const double *k2, double ramp_s) {
  struct gains_set *b;
  uint64_t id;
  int i;
  if (!OK(sv) || n < 0 || n > G || (n > 0 && (!k1 || !k2)) || !nonneg(ramp_s))
    return BAD;
  for (i = 0; i < n; ++i)
    if (!nonneg(k1[i]) || !nonneg(k2[i])) return BAD;
  b = &sv->gains[tb_write_begin(&sv->tb_gains, &id)];
  b->n = n;
  b->ramp_s = ramp_s;
  if (n > 0) {
    memcpy(b->k1, k1, sizeof(double) * (size_t)n);
    memcpy(b->k2, k2, sizeof(double) * (size_t)n);
  }
  b->id = id;
  tb_write_end(&sv->tb_gains);
  return (long long)id;
}

long long lfh_servo_set_settings(lfh_servo *sv, const lfh_servo_settings *s) {
  struct settings_set *b;
  uint64_t id;
  if (!OK(sv) || lfh_servo_settings_error(s)) return BAD;
  b = &sv->settings[tb_write_begin(&sv->tb_settings, &id)];
  b->s = *s;
  b->id = id;
  tb_write_end(&sv->tb_settings);
  return (long long)id;
}

/* ----------------------------------------------------------------- tick */

/* x_p(t_r) of the current rows from the states seen (see the header). */
static void resolve_ref(lfh_servo *sv, const struct rows_set *r, double pmax) {
  int k, a = -1, b = -1, j;
  if (r->id == 0) {
    sv->ref_state = 0;
    return;
  }
  if (r->has_xp) {
    memcpy(sv->x_p_ref, r->x_p, sizeof sv->x_p_ref);
    sv->ref_state = 2;
    return;
  }
  for (k = 0; k < sv->n_hist; ++k) {
    double ts = sv->hist[k].stamp;
    if (ts <= r->stamp) {
      if (a < 0 || ts > sv->hist[a].stamp) a = k;
    } else if (b < 0 || ts < sv->hist[b].stamp) {
      b = k;
    }
  }
  if (a >= 0 && b >= 0) {
    const struct hist_entry *ea = &sv->hist[a], *eb = &sv->hist[b];
    double w = (r->stamp - ea->stamp) / (eb->stamp - ea->stamp);
    for (j = 0; j < D; ++j) sv->x_p_ref[j] = ea->x_p[j] + w * (eb->x_p[j] - ea->x_p[j]);
    sv->ref_state = 2;
  } else if (a >= 0) {
    const struct hist_entry *e = &sv->hist[a];
    double dt = clip(r->stamp - e->stamp, 0.0, pmax);
    for (j = 0; j < D; ++j) sv->x_p_ref[j] = e->x_p[j] + e->x_v[j] * dt;
    sv->ref_state = 1;
  } else if (b >= 0) {
    const struct hist_entry *e = &sv->hist[b];
    double dt = clip(r->stamp - e->stamp, -pmax, 0.0);
    for (j = 0; j < D; ++j) sv->x_p_ref[j] = e->x_p[j] + e->x_v[j] * dt;
    sv->ref_state = 2;
  } else {
    sv->ref_state = 0;
  }
}

/* The gains of group s at ramp fraction a (the target set tg). */
static void gains_at(const lfh_servo *sv, const struct gains_set *tg,
                     const lfh_servo_settings *st, int s, double a, double *k1,
                     double *k2) {
  double t1 = s < tg->n ? tg->k1[s] : st->default_k1;
  double t2 = s < tg->n ? tg->k2[s] : st->default_k2;
  if (a >= 1.0) {
    *k1 = t1;
    *k2 = t2;
  } else {
    *k1 = sv->k0_1[s] + a * (t1 - sv->k0_1[s]);
    *k2 = sv->k0_2[s] + a * (t2 - sv->k0_2[s]);
  }
}

static double ramp_fraction(lfh_servo *sv, const struct gains_set *tg, double t) {
  double a;
  if (tg->ramp_s <= 0.0) return 1.0;
  if (!sv->ramp_started) {
    sv->ramp_t0 = t;
    sv->ramp_started = 1;
  }
  a = (t - sv->ramp_t0) / tg->ramp_s;
  return a >= 1.0 ? 1.0 : (a > 0.0 ? a : 0.0);
}

int lfh_servo_tick(lfh_servo *sv, double t, const double *stylus,
                   double *force_device) {
  struct timespec c0, c1;
  const lfh_servo_settings *st;
  const struct state_set *sx;
  const struct rows_set *rw;
  const struct gains_set *gn;
  lfh_servo_record *rec;
  double x_vd[3] = {0, 0, 0}, p[3], xhat[D], delta[D], x_v[D], u_ref[D];
  double F[D], u_cbf[D], F3[3], Fd[3], a, nf;
  int status = 0, bad_t = 0, bad_sty = 0, have_state, j, i, n_used, st_bad;
  uint64_t head, tail;

  if (force_device) force_device[0] = force_device[1] = force_device[2] = 0.0;
  if (!OK(sv)) return LFH_BAD_ARGUMENT;
  clock_gettime(CLOCK_MONOTONIC, &c0);
  rec = (lfh_servo_record *)(void *)sv->last;

  /* inputs: take what the setters published */
  tb_take(&sv->tb_settings);
  st = &sv->settings[sv->tb_settings.front].s;
  if (tb_take(&sv->tb_state)) {
    sx = &sv->state[sv->tb_state.front];
    if (finite_all(sx->x_p, D) && finite_all(sx->x_v, D) && fabs(sx->stamp) <= 1e300) {
      struct hist_entry *e = &sv->hist[sv->hist_next];
      memcpy(e->x_p, sx->x_p, sizeof e->x_p);
      memcpy(e->x_v, sx->x_v, sizeof e->x_v);
      e->stamp = sx->stamp;
      sv->hist_next = (sv->hist_next + 1) % NHIST;
      if (sv->n_hist < NHIST) sv->n_hist++;
      if (sv->ref_state < 2) resolve_ref(sv, &sv->rows[sv->tb_rows.front], st->propagate_max_s);
    }
  }
  sx = &sv->state[sv->tb_state.front];
  if (tb_take(&sv->tb_rows))
    resolve_ref(sv, &sv->rows[sv->tb_rows.front], st->propagate_max_s);
  rw = &sv->rows[sv->tb_rows.front];
  gn = &sv->gains[sv->tb_gains.front];
  if (atomic_load_explicit(&sv->tb_gains.mid, memory_order_relaxed) & NEW) {
    /* a new set ramps from the gains used now (the last tick's, mid-ramp too) */
    if (sv->first_tick_done)
      for (i = 0; i < G; ++i)
        gains_at(sv, gn, st, i, sv->a_last, &sv->k0_1[i], &sv->k0_2[i]);
    tb_take(&sv->tb_gains);
    gn = &sv->gains[sv->tb_gains.front];
    sv->ramp_started = 0;
  }

  /* the tick time and the stale-input ramp */
  have_state = sx->id != 0;
  if (!(fabs(t) <= 1e300)) {
    bad_t = 1;
  } else {
    double state_age = have_state ? t - sx->stamp : INFINITY;
    double rows_age = rw->id != 0 ? t - rw->stamp : INFINITY;
    int stale = !(state_age <= st->stale_s) || !(rows_age <= st->stale_s);
    double dt = sv->first_tick_done ? t - sv->last_t : 0.0;
    if (!(dt >= 0.0)) dt = 0.0;
    if (stale)
      sv->scale = fmax(0.0, sv->scale - dt / st->ramp_s);
    else
      sv->scale = sv->first_tick_done ? fmin(1.0, sv->scale + dt / st->ramp_s) : 1.0;
    sv->last_t = t;
    if (!sv->first_tick_done) {
      /* the first tick: every group starts at its target (no ramp) */
      for (i = 0; i < G; ++i) {
        sv->k0_1[i] = i < gn->n ? gn->k1[i] : st->default_k1;
        sv->k0_2[i] = i < gn->n ? gn->k2[i] : st->default_k2;
      }
      sv->first_tick_done = 1;
    }
  }

  /* 1. stylus -> x_vd */
  if (!stylus || !finite_all(stylus, 3)) {
    bad_sty = 1;
    p[0] = p[1] = p[2] = NAN;
  } else {
    double e[3], r;
    memcpy(p, stylus, sizeof p);
    for (j = 0; j < 3; ++j) e[j] = p[j] - st->neutral_mm[j];
    r = norm3(e);
    if (r > st->dead_band_mm && r != 0.0) {
      double f = (r - st->dead_band_mm) / r, speed;
      for (j = 0; j < 3; ++j) e[j] *= f;
      for (i = 0; i < 3; ++i) {
        x_vd[i] = 0.0;
        for (j = 0; j < 3; ++j) x_vd[i] += st->axis[i * 3 + j] * e[j];
        x_vd[i] *= st->scale_m_s_per_mm;
      }
      if (D == 2) x_vd[2] = 0.0;
      speed = norm3(x_vd);
      if (speed > st->max_speed_m_s)
        for (j = 0; j < 3; ++j) x_vd[j] *= st->max_speed_m_s / speed;
    }
  }

  /* 2-3. state, u_ref, propagation */
  st_bad = have_state && !(finite_all(sx->x_p, D) && finite_all(sx->x_v, D) &&
                           fabs(sx->stamp) <= 1e300);
  for (j = 0; j < D; ++j) {
    x_v[j] = have_state ? sx->x_v[j] : NAN;
    delta[j] = 0.0;
    xhat[j] = NAN;
  }
  if (have_state && !st_bad && !bad_t) {
    double dt = clip(t - sx->stamp, 0.0, st->propagate_max_s);
    for (j = 0; j < D; ++j) xhat[j] = sx->x_p[j] + sx->x_v[j] * dt;
    if (st->propagate && sv->ref_state > 0)
      for (j = 0; j < D; ++j) delta[j] = xhat[j] - sv->x_p_ref[j];
  }
  for (j = 0; j < D; ++j) u_ref[j] = (x_vd[j] - x_v[j]) / st->dt_ref;
  for (i = 0; i < rw->n; ++i) {
    double v = rw->h[i];
    for (j = 0; j < D; ++j) v += rw->g[i * D + j] * delta[j];
    sv->hp[i] = v;
  }

  /* 4. the m_max rows of smallest h (stable; NaN as +inf), in given order */
  if (rw->n <= st->m_max) {
    n_used = rw->n;
    for (i = 0; i < n_used; ++i) sv->sel[i] = i;
  } else {
    double key[M];
    int k;
    n_used = 0;
    for (i = 0; i < rw->n; ++i) {
      double v = isnan(sv->hp[i]) ? INFINITY : sv->hp[i];
      if (n_used == st->m_max && !(v < key[n_used - 1])) continue;
      k = n_used < st->m_max ? n_used++ : n_used - 1;
      while (k > 0 && v < key[k - 1]) {
        key[k] = key[k - 1];
        sv->sel[k] = sv->sel[k - 1];
        --k;
      }
      key[k] = v;
      sv->sel[k] = i;
    }
    for (i = 1; i < n_used; ++i) { /* back to the given order */
      int v = sv->sel[i];
      k = i;
      while (k > 0 && sv->sel[k - 1] > v) {
        sv->sel[k] = sv->sel[k - 1];
        --k;
      }
      sv->sel[k] = v;
    }
  }

  /* 5. per-row gains from the groups' (ramped) gains */
  a = ramp_fraction(sv, gn, fabs(t) <= 1e300 ? t : sv->last_t);
  sv->a_last = a;
  for (i = 0; i < n_used; ++i) {
    int r = sv->sel[i], grp = rw->group[r];
    sv->qh[i] = sv->hp[r];
    memcpy(sv->qg + i * D, rw->g + r * D, sizeof(double) * D);
    if (rw->has_H) memcpy(sv->qH + i * D * D, rw->H + r * D * D, sizeof(double) * D * D);
    if (grp < G) {
      gains_at(sv, gn, st, grp, a, &sv->qk1[i], &sv->qk2[i]);
    } else {
      sv->qk1[i] = st->default_k1;
      sv->qk2[i] = st->default_k2;
    }
  }

  /* 6. the CBF-QP, F = k_f (u_cbf - u_ref), |F| <= f_max */
  status = lfh_force_eval(sv->work, x_v, u_ref, n_used, sv->qh, sv->qg,
                          rw->has_H ? sv->qH : NULL, sv->qk1, sv->qk2, NULL,
                          st->k_f, st->f_max, F, u_cbf, sv->qmu);
  if (bad_t || bad_sty || st_bad) {
    status |= LFH_BAD_INPUT;
    for (j = 0; j < D; ++j) F[j] = 0.0;
  }
  nf = 0.0;
  for (j = 0; j < D; ++j) nf += F[j] * F[j];
  if (!(sqrt(nf) <= st->f_max * (1.0 + 1e-12))) { /* lfh_force_eval ensures it */
    status |= LFH_SOLVER_FAILED;
    for (j = 0; j < D; ++j) F[j] = 0.0;
  }

  /* 7. the stale-input ramp */
  if (sv->scale < 1.0) {
    status |= LFH_WATCHDOG;
    for (j = 0; j < D; ++j) F[j] *= sv->scale;
  }

  /* 8. the device frame */
  F3[0] = F[0];
  F3[1] = F[1];
  F3[2] = D == 3 ? F[D - 1] : 0.0;
  for (i = 0; i < 3; ++i) {
    Fd[i] = 0.0;
    for (j = 0; j < 3; ++j) Fd[i] += st->axis[j * 3 + i] * F3[j];
    Fd[i] *= st->force_scale;
  }
  nf = norm3(Fd);
  if (nf > st->device_max_force_n) {
    double f = (st->device_max_force_n / nf) * (1.0 - 8.0 * 2.220446049250313e-16);
    for (j = 0; j < 3; ++j) Fd[j] *= f;
    status |= LFH_SATURATED;
  }
  if (force_device) memcpy(force_device, Fd, sizeof Fd);

  /* 9. the record */
  rec->tick = sv->n_ticks;
  rec->rows_id = rw->id;
  rec->gains_id = gn->id;
  rec->state_id = sx->id;
  rec->settings_id = sv->settings[sv->tb_settings.front].id;
  rec->t = t;
  memcpy(rec->stylus_mm, p, sizeof p);
  memcpy(rec->x_vd, x_vd, sizeof x_vd);
  for (j = 0; j < 3; ++j) {
    int in = j < D;
    rec->x_p[j] = in ? xhat[j] : 0.0;
    rec->x_v[j] = in ? x_v[j] : 0.0;
    rec->delta_p[j] = in ? delta[j] : 0.0;
    rec->u_ref[j] = in ? u_ref[j] : 0.0;
    rec->u_cbf[j] = in ? u_cbf[j] : 0.0;
    rec->force[j] = in ? F[j] : 0.0;
  }
  memcpy(rec->force_device, Fd, sizeof Fd);
  rec->scale = sv->scale;
  rec->state_stamp = have_state ? sx->stamp : NAN;
  rec->rows_stamp = rw->id != 0 ? rw->stamp : NAN;
  rec->status = status;
  rec->n_rows = n_used;
  for (i = 0; i < n_used; ++i) {
    lfh_servo_row *row = &rec->rows[i];
    row->index = sv->sel[i];
    row->group = rw->group[sv->sel[i]];
    row->h = sv->qh[i];
    row->k1 = sv->qk1[i];
    row->k2 = sv->qk2[i];
    row->mu = sv->qmu[i];
  }
  clock_gettime(CLOCK_MONOTONIC, &c1);
  rec->tick_ns = (double)(c1.tv_sec - c0.tv_sec) * 1e9 + (double)(c1.tv_nsec - c0.tv_nsec);

  head = atomic_load_explicit(&sv->head, memory_order_relaxed);
  tail = atomic_load_explicit(&sv->tail, memory_order_acquire);
  if (head - tail >= (uint64_t)sv->cap) {
    atomic_fetch_add_explicit(&sv->overflows, 1, memory_order_relaxed);
  } else {
    memcpy(sv->slots + (size_t)(head & (uint64_t)(sv->cap - 1)) * sv->rec_size, rec,
           sv->rec_size);
    atomic_store_explicit(&sv->head, head + 1, memory_order_release);
  }
  sv->n_ticks++;
  atomic_store_explicit(&sv->ticks, sv->n_ticks, memory_order_relaxed);
  return status;
}

int lfh_servo_last_record(const lfh_servo *sv, void *out) {
  if (!OK(sv) || !out || sv->n_ticks == 0) return -1;
  memcpy(out, sv->last, sv->rec_size);
  return 0;
}

/* ----------------------------------------------------------------- ring */

long lfh_servo_drain(lfh_servo *sv, void *out, long max) {
  uint64_t head, tail, n, k;
  if (!OK(sv) || !out || max <= 0) return 0;
  while (atomic_flag_test_and_set_explicit(&sv->drain_lock, memory_order_acquire)) {
  }
  tail = atomic_load_explicit(&sv->tail, memory_order_relaxed);
  head = atomic_load_explicit(&sv->head, memory_order_acquire);
  n = head - tail;
  if (n > (uint64_t)max) n = (uint64_t)max;
  for (k = 0; k < n; ++k)
    memcpy((unsigned char *)out + k * sv->rec_size,
           sv->slots + (size_t)((tail + k) & (uint64_t)(sv->cap - 1)) * sv->rec_size,
           sv->rec_size);
  atomic_store_explicit(&sv->tail, tail + n, memory_order_release);
  atomic_flag_clear_explicit(&sv->drain_lock, memory_order_release);
  return (long)n;
}

uint64_t lfh_servo_overflows(const lfh_servo *sv) {
  return OK(sv) ? atomic_load_explicit(&((lfh_servo *)sv)->overflows, memory_order_relaxed) : 0;
}

long lfh_servo_pending(const lfh_servo *sv) {
  lfh_servo *s = (lfh_servo *)sv;
  if (!OK(sv)) return 0;
  return (long)(atomic_load_explicit(&s->head, memory_order_acquire) -
                atomic_load_explicit(&s->tail, memory_order_acquire));
}

long lfh_servo_ring_capacity(const lfh_servo *sv) { return OK(sv) ? sv->cap : 0; }

uint64_t lfh_servo_ticks(const lfh_servo *sv) {
  return OK(sv) ? atomic_load_explicit(&((lfh_servo *)sv)->ticks, memory_order_relaxed) : 0;
}

const lfh_force_work *lfh_servo_work(const lfh_servo *sv) { return OK(sv) ? sv->work : NULL; }

/* ----------------------------------------------------------- inspection */

int lfh_servo_current_rows(const lfh_servo *sv, double *h, double *g,
                           int32_t *group, int max, uint64_t *id, double *stamp) {
  const struct rows_set *r;
  int n;
  if (!OK(sv)) return 0;
  r = &sv->rows[sv->tb_rows.front];
  n = r->n < max ? r->n : max;
  if (n < 0) n = 0;
  if (h) memcpy(h, r->h, sizeof(double) * (size_t)n);
  if (g) memcpy(g, r->g, sizeof(double) * (size_t)n * D);
  if (group) memcpy(group, r->group, sizeof(int32_t) * (size_t)n);
  if (id) *id = r->id;
  if (stamp) *stamp = r->stamp;
  return r->n;
}

int lfh_servo_current_gains(const lfh_servo *sv, double *k1, double *k2,
                            double *k1_now, double *k2_now, int max,
                            uint64_t *id, double *ramp_s) {
  const struct gains_set *gs;
  int n, i;
  if (!OK(sv)) return 0;
  gs = &sv->gains[sv->tb_gains.front];
  n = gs->n < max ? gs->n : max;
  if (n < 0) n = 0;
  if (k1) memcpy(k1, gs->k1, sizeof(double) * (size_t)n);
  if (k2) memcpy(k2, gs->k2, sizeof(double) * (size_t)n);
  if (max > G) max = G;
  for (i = 0; i < max; ++i) {
    double a1, a2;
    gains_at(sv, gs, &sv->settings[sv->tb_settings.front].s, i, sv->a_last, &a1, &a2);
    if (k1_now) k1_now[i] = a1;
    if (k2_now) k2_now[i] = a2;
  }
  if (id) *id = gs->id;
  if (ramp_s) *ramp_s = gs->ramp_s;
  return gs->n;
}
