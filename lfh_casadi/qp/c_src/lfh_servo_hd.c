/*
 * lfh_servo_hd.c -- the runners of lfh_servo_hd.h: the servo inside the
 * OpenHaptics scheduler (libHD resolved with dlopen/dlsym) and on a timer
 * thread.
 *
 * Hand-offs between the tick thread and the others are triple buffers (as
 * in lfh_servo.c): the stylus into the timer thread, the last tick's output
 * out of either runner.  The tick thread never waits on a lock; readers of
 * the output (and writers of the stylus) serialise among themselves on a
 * spin flag the tick thread never touches.
 */
#define _GNU_SOURCE
#include "lfh_servo_hd.h"

#include <dlfcn.h>
#include <errno.h>
#include <math.h>
#include <pthread.h>
#include <sched.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

/* ------------------------------------------------ HD ABI (OpenHaptics 3.x hdDefines.h) */

typedef unsigned int HHD;
typedef unsigned int HDenum;
typedef unsigned int HDCallbackCode;
typedef unsigned long HDSchedulerHandle;
typedef unsigned short HDushort;
typedef struct {
  unsigned int errorCode;
  int internalErrorCode;
  HHD hHD;
} HDErrorInfo;
typedef HDCallbackCode (*HDSchedulerCallback)(void *);

#define HD_SUCCESS 0x0000u
#define HD_CURRENT_BUTTONS 0x2000u
#define HD_CURRENT_POSITION 0x2050u
#define HD_CURRENT_FORCE 0x2700u
#define HD_FORCE_OUTPUT 0x4000u
#define HD_INVALID_HANDLE 0xFFFFFFFFu
#define HD_CALLBACK_DONE 0u
#define HD_CALLBACK_CONTINUE 1u
#define HD_DEFAULT_SCHEDULER_PRIORITY (0xFFFF / 2)

/* ------------------------------------------------ small helpers */

static void put_err(char *err, size_t n, const char *fmt, const char *a, const char *b) {
  if (err && n) snprintf(err, n, fmt, a, b);
}

static double now_s(void) { return lfh_servo_clock(); }

static void sleep_s(double s) {
  struct timespec ts = {(time_t)s, (long)((s - (double)(time_t)s) * 1e9)};
  nanosleep(&ts, NULL);
}

/* A triple buffer of one fixed-size value (see the file comment). */
#define TB_NEW 4u
typedef struct {
  atomic_uint mid;
  unsigned back, front;      /* owned by the writer / the reader */
  atomic_flag writer_busy;   /* serialises writers that are not the tick thread */
  atomic_flag reader_busy;   /* serialises readers */
} tbuf;

static void tb_init(tbuf *b) {
  atomic_init(&b->mid, 1u);
  b->back = 0;
  b->front = 2;
  atomic_flag_clear(&b->writer_busy);
  atomic_flag_clear(&b->reader_busy);
}

/* writer: the slot to fill, then tb_publish */
static unsigned tb_publish(tbuf *b) {
  unsigned old = atomic_exchange_explicit(&b->mid, b->back | TB_NEW, memory_order_acq_rel);
  b->back = old & 3u;
  return b->back;
}

/* reader: the slot holding the newest published value (or the last one taken) */
static unsigned tb_take(tbuf *b) {
  if (atomic_load_explicit(&b->mid, memory_order_acquire) & TB_NEW)
    b->front = atomic_exchange_explicit(&b->mid, b->front, memory_order_acq_rel) & 3u;
  return b->front;
}

static void spin_lock(atomic_flag *f) {
  while (atomic_flag_test_and_set_explicit(f, memory_order_acquire)) sched_yield();
}
static void spin_unlock(atomic_flag *f) { atomic_flag_clear_explicit(f, memory_order_release); }

/* Counters shared by both runners (written by the tick thread only). */
typedef struct {
  _Atomic uint64_t ticks, missed, force_errors;
  _Atomic unsigned fault;
  _Atomic int realtime;
  _Atomic double max_period_s, last_t;
  _Atomic int buttons;
  double period_s;           /* nominal */
  double prev_t;             /* tick thread only */
  tbuf out_tb;
  lfh_servo_io_output out[3];
} io_common;

static void io_init(io_common *c, double rate_hz) {
  atomic_init(&c->ticks, 0);
  atomic_init(&c->missed, 0);
  atomic_init(&c->force_errors, 0);
  atomic_init(&c->fault, 0);
  atomic_init(&c->realtime, -1);
  atomic_init(&c->max_period_s, 0.0);
  atomic_init(&c->last_t, NAN);
  atomic_init(&c->buttons, 0);
  c->period_s = 1.0 / rate_hz;
  c->prev_t = NAN;
  tb_init(&c->out_tb);
  memset(c->out, 0, sizeof c->out);
}

/* the tick thread, after each tick */
static void io_record(io_common *c, double t, const double *stylus, const double *force,
                      int status) {
  uint64_t n = atomic_load_explicit(&c->ticks, memory_order_relaxed) + 1;
  if (isfinite(c->prev_t)) {
    double period = t - c->prev_t;
    if (period > atomic_load_explicit(&c->max_period_s, memory_order_relaxed))
      atomic_store_explicit(&c->max_period_s, period, memory_order_relaxed);
    if (period > 1.5 * c->period_s) {
      double k = floor(period / c->period_s + 0.5) - 1.0;
      atomic_fetch_add_explicit(&c->missed, (uint64_t)(k > 0 ? k : 0), memory_order_relaxed);
    }
  }
  c->prev_t = t;
  lfh_servo_io_output *o = &c->out[c->out_tb.back];
  o->tick = (double)n;
  o->t = t;
  memcpy(o->stylus_mm, stylus, sizeof o->stylus_mm);
  memcpy(o->force_n, force, sizeof o->force_n);
  o->status = (double)status;
  tb_publish(&c->out_tb);
  atomic_store_explicit(&c->last_t, t, memory_order_relaxed);
  atomic_store_explicit(&c->ticks, n, memory_order_release);
}

static void io_stats(const io_common *c, lfh_servo_io_stats *s) {
  io_common *m = (io_common *)c; /* atomic loads of a const object */
  s->ticks = (double)atomic_load(&m->ticks);
  s->missed = (double)atomic_load(&m->missed);
  s->max_period_s = atomic_load(&m->max_period_s);
  s->force_errors = (double)atomic_load(&m->force_errors);
  s->fault = (double)atomic_load(&m->fault);
  s->realtime = (double)atomic_load(&m->realtime);
  s->last_t = atomic_load(&m->last_t);
  s->buttons = (double)atomic_load(&m->buttons);
}

static void io_output(io_common *c, lfh_servo_io_output *out) {
  spin_lock(&c->out_tb.reader_busy);
  *out = c->out[tb_take(&c->out_tb)];
  spin_unlock(&c->out_tb.reader_busy);
}

static int running_realtime(void) {
  int policy;
  struct sched_param p;
  if (pthread_getschedparam(pthread_self(), &policy, &p) != 0) return -1;
  return policy == SCHED_FIFO || policy == SCHED_RR;
}

/* ------------------------------------------------ OpenHaptics runner */

struct lfh_servo_hd {
  void *dl;
  HHD (*hdInitDevice)(const char *);
  void (*hdDisableDevice)(HHD);
  void (*hdEnable)(HDenum);
  void (*hdStartScheduler)(void);
  void (*hdStopScheduler)(void);
  HDSchedulerHandle (*hdScheduleAsynchronous)(HDSchedulerCallback, void *, HDushort);
  void (*hdUnschedule)(HDSchedulerHandle);
  void (*hdBeginFrame)(HHD);
  void (*hdEndFrame)(HHD);
  void (*hdGetDoublev)(HDenum, double *);
  void (*hdGetIntegerv)(HDenum, int *); /* optional */
  void (*hdSetDoublev)(HDenum, const double *);
  HDErrorInfo (*hdGetError)(void);
  const char *(*hdGetErrorString)(unsigned int); /* optional */
  lfh_servo *servo;
  HHD hhd;
  HDSchedulerHandle sched;
  int started;
  _Atomic int zero_force; /* stop(): render zero, do not tick */
  io_common io;
};

static HDCallbackCode hd_servo_callback(void *user) {
  lfh_servo_hd *d = user;
  double p[3] = {NAN, NAN, NAN}, f[3] = {0.0, 0.0, 0.0};
  int status = 0, buttons = 0;
  d->hdBeginFrame(d->hhd);
  d->hdGetDoublev(HD_CURRENT_POSITION, p);
  if (d->hdGetIntegerv) d->hdGetIntegerv(HD_CURRENT_BUTTONS, &buttons);
  double t = now_s();
  if (!atomic_load_explicit(&d->zero_force, memory_order_acquire))
    status = lfh_servo_tick(d->servo, t, p, f);
  d->hdSetDoublev(HD_CURRENT_FORCE, f);
  d->hdEndFrame(d->hhd);
  HDErrorInfo e = d->hdGetError();
  if (atomic_load_explicit(&d->io.realtime, memory_order_relaxed) < 0)
    atomic_store_explicit(&d->io.realtime, running_realtime(), memory_order_relaxed);
  atomic_store_explicit(&d->io.buttons, buttons, memory_order_relaxed);
  if (e.errorCode != HD_SUCCESS) {
    if (e.errorCode >= 0x0200u && e.errorCode < 0x0300u) {
      atomic_fetch_add_explicit(&d->io.force_errors, 1, memory_order_relaxed);
    } else {
      atomic_store_explicit(&d->io.fault, e.errorCode, memory_order_release);
      return HD_CALLBACK_DONE;
    }
  }
  io_record(&d->io, t, p, f, status);
  return HD_CALLBACK_CONTINUE;
}

lfh_servo_hd *lfh_servo_hd_open(const char *lib_path, lfh_servo *servo, double rate_hz,
                                char *err, size_t err_len) {
  const char *name = lib_path && *lib_path ? lib_path : "libHD.so";
  if (!servo) {
    put_err(err, err_len, "%s%s", "servo: expected a servo, got NULL", "");
    return NULL;
  }
  if (!(isfinite(rate_hz) && rate_hz > 0 && rate_hz <= 10000)) {
    put_err(err, err_len, "%s%s", "rate_hz: expected a rate in (0, 10000] Hz", "");
    return NULL;
  }
  void *dl = dlopen(name, RTLD_NOW | RTLD_LOCAL);
  if (!dl) {
    put_err(err, err_len, "%s: %s", name, dlerror());
    return NULL;
  }
  lfh_servo_hd *d = calloc(1, sizeof *d);
  if (!d) {
    dlclose(dl);
    put_err(err, err_len, "%s%s", "out of memory", "");
    return NULL;
  }
  d->dl = dl;
#define SYM(fn)                                                                 \
  do {                                                                          \
    *(void **)(&d->fn) = dlsym(dl, #fn);                                        \
    if (!d->fn) {                                                               \
      put_err(err, err_len, "%s: it does not export %s", name, #fn);            \
      dlclose(dl);                                                              \
      free(d);                                                                  \
      return NULL;                                                              \
    }                                                                           \
  } while (0)
  SYM(hdInitDevice);
  SYM(hdDisableDevice);
  SYM(hdEnable);
  SYM(hdStartScheduler);
  SYM(hdStopScheduler);
  SYM(hdScheduleAsynchronous);
  SYM(hdUnschedule);
  SYM(hdBeginFrame);
  SYM(hdEndFrame);
  SYM(hdGetDoublev);
  SYM(hdSetDoublev);
  SYM(hdGetError);
#undef SYM
  *(void **)(&d->hdGetIntegerv) = dlsym(dl, "hdGetIntegerv");
  *(void **)(&d->hdGetErrorString) = dlsym(dl, "hdGetErrorString");
  d->servo = servo;
  d->hhd = HD_INVALID_HANDLE;
  atomic_init(&d->zero_force, 0);
  io_init(&d->io, rate_hz);
  return d;
}

static long hd_fail(lfh_servo_hd *d, const char *call, unsigned code, char *err,
                    size_t err_len) {
  char what[128];
  const char *s = d->hdGetErrorString ? d->hdGetErrorString(code) : NULL;
  snprintf(what, sizeof what, "HD error 0x%04x%s%s", code, s ? " " : "", s ? s : "");
  put_err(err, err_len, "%s: %s", call, what);
  return code ? (long)code : (long)HD_INVALID_HANDLE;
}

long lfh_servo_hd_start(lfh_servo_hd *d, const char *device_name, char *err, size_t err_len) {
  if (!d) return -1;
  if (d->started) {
    put_err(err, err_len, "%s%s", "already started", "");
    return -1;
  }
  (void)d->hdGetError(); /* clear an earlier error */
  d->hhd = d->hdInitDevice(device_name);
  HDErrorInfo e = d->hdGetError();
  if (e.errorCode != HD_SUCCESS || d->hhd == HD_INVALID_HANDLE) {
    d->hhd = HD_INVALID_HANDLE;
    return hd_fail(d, "hdInitDevice", e.errorCode, err, err_len);
  }
  const char *call = "hdEnable(HD_FORCE_OUTPUT)";
  d->hdEnable(HD_FORCE_OUTPUT);
  e = d->hdGetError();
  if (e.errorCode == HD_SUCCESS) {
    atomic_store(&d->zero_force, 0);
    atomic_store(&d->io.fault, 0u);
    call = "hdScheduleAsynchronous";
    d->sched = d->hdScheduleAsynchronous(hd_servo_callback, d, HD_DEFAULT_SCHEDULER_PRIORITY);
    e = d->hdGetError();
  }
  if (e.errorCode == HD_SUCCESS) {
    call = "hdStartScheduler";
    d->hdStartScheduler();
    e = d->hdGetError();
  }
  if (e.errorCode != HD_SUCCESS) {
    d->hdStopScheduler();
    if (d->sched) d->hdUnschedule(d->sched);
    d->hdDisableDevice(d->hhd);
    (void)d->hdGetError();
    d->sched = 0;
    d->hhd = HD_INVALID_HANDLE;
    return hd_fail(d, call, e.errorCode, err, err_len);
  }
  d->started = 1;
  return 0;
}

void lfh_servo_hd_stop(lfh_servo_hd *d) {
  if (!d || !d->started) return;
  atomic_store_explicit(&d->zero_force, 1, memory_order_release);
  uint64_t t0 = atomic_load(&d->io.ticks);
  double deadline = now_s() + 0.05;
  while (atomic_load(&d->io.ticks) < t0 + 3 && !atomic_load(&d->io.fault) && now_s() < deadline)
    sleep_s(0.0005);
  d->hdStopScheduler();
  if (d->sched) d->hdUnschedule(d->sched);
  d->hdDisableDevice(d->hhd);
  (void)d->hdGetError();
  d->sched = 0;
  d->hhd = HD_INVALID_HANDLE;
  d->started = 0;
}

void lfh_servo_hd_close(lfh_servo_hd *d) {
  if (!d) return;
  lfh_servo_hd_stop(d);
  dlclose(d->dl);
  free(d);
}

void lfh_servo_hd_stats(const lfh_servo_hd *d, lfh_servo_io_stats *out) {
  if (d && out) io_stats(&d->io, out);
}

void lfh_servo_hd_output(lfh_servo_hd *d, lfh_servo_io_output *out) {
  if (d && out) io_output(&d->io, out);
}

/* ------------------------------------------------ timer runner */

struct lfh_servo_timer {
  lfh_servo *servo;
  pthread_t thread;
  _Atomic int stop;
  int rt_priority;
  _Atomic long spin_ns; /* the last spin_ns of each period is busy-waited */
  tbuf in_tb;
  double stylus[3][3];
  io_common io;
};

static void add_ns(struct timespec *ts, long ns) {
  ts->tv_nsec += ns;
  while (ts->tv_nsec >= 1000000000L) {
    ts->tv_sec++;
    ts->tv_nsec -= 1000000000L;
  }
}

static void cpu_relax(void) {
#if defined(__x86_64__) || defined(__i386__)
  __builtin_ia32_pause();
#elif defined(__aarch64__) || defined(__arm__)
  __asm__ __volatile__("yield");
#endif
}

/* Sleep until the absolute CLOCK_MONOTONIC deadline; with spin_ns > 0, sleep
 * until spin_ns before it and busy-wait the rest.  A thread asleep through the
 * whole period can wake up late by the idle CPU's exit latency (up to ~1 ms
 * on a virtual machine whose idle vCPU the hypervisor halts); the busy tail
 * keeps the CPU awake for the deadline.  No system call but clock_gettime
 * (vDSO) in the tail. */
static void sleep_until(const struct timespec *deadline, long spin_ns) {
  struct timespec wake = *deadline;
  if (spin_ns > 0) {
    wake.tv_sec -= spin_ns / 1000000000L;
    wake.tv_nsec -= spin_ns % 1000000000L;
    if (wake.tv_nsec < 0) {
      wake.tv_sec--;
      wake.tv_nsec += 1000000000L;
    }
  }
  while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &wake, NULL) == EINTR) {
  }
  if (spin_ns <= 0) return;
  for (;;) {
    struct timespec now;
    clock_gettime(CLOCK_MONOTONIC, &now);
    if (now.tv_sec > deadline->tv_sec ||
        (now.tv_sec == deadline->tv_sec && now.tv_nsec >= deadline->tv_nsec))
      return;
    cpu_relax();
  }
}

static void *timer_main(void *arg) {
  lfh_servo_timer *tm = arg;
  if (tm->rt_priority > 0) {
    struct sched_param p = {.sched_priority = tm->rt_priority};
    (void)pthread_setschedparam(pthread_self(), SCHED_FIFO, &p); /* may be refused */
  }
  atomic_store(&tm->io.realtime, running_realtime());
  long period_ns = (long)(tm->io.period_s * 1e9 + 0.5);
  struct timespec next;
  clock_gettime(CLOCK_MONOTONIC, &next);
  double f[3];
  while (!atomic_load_explicit(&tm->stop, memory_order_acquire)) {
    const double *p = tm->stylus[tb_take(&tm->in_tb)];
    double t = now_s();
    int status = lfh_servo_tick(tm->servo, t, p, f);
    io_record(&tm->io, t, p, f, status);
    add_ns(&next, period_ns);
    struct timespec now;
    clock_gettime(CLOCK_MONOTONIC, &now);
    double behind = (double)(now.tv_sec - next.tv_sec) + 1e-9 * (double)(now.tv_nsec - next.tv_nsec);
    if (behind > 10 * tm->io.period_s) next = now; /* fell far behind: no burst of ticks */
    sleep_until(&next, atomic_load_explicit(&tm->spin_ns, memory_order_relaxed));
  }
  return NULL;
}

lfh_servo_timer *lfh_servo_timer_start(lfh_servo *servo, double rate_hz, int rt_priority,
                                       const double *initial_mm, char *err, size_t err_len) {
  if (!servo) {
    put_err(err, err_len, "%s%s", "servo: expected a servo, got NULL", "");
    return NULL;
  }
  if (!(isfinite(rate_hz) && rate_hz > 0 && rate_hz <= 10000)) {
    put_err(err, err_len, "%s%s", "rate_hz: expected a rate in (0, 10000] Hz", "");
    return NULL;
  }
  if (rt_priority < 0 || rt_priority > 99) {
    put_err(err, err_len, "%s%s", "rt_priority: expected 0 (none) or 1..99", "");
    return NULL;
  }
  lfh_servo_timer *tm = calloc(1, sizeof *tm);
  if (!tm) {
    put_err(err, err_len, "%s%s", "out of memory", "");
    return NULL;
  }
  tm->servo = servo;
  tm->rt_priority = rt_priority;
  atomic_init(&tm->stop, 0);
  atomic_init(&tm->spin_ns, 0L);
  tb_init(&tm->in_tb);
  for (int i = 0; i < 3; i++)
    for (int k = 0; k < 3; k++) tm->stylus[i][k] = initial_mm ? initial_mm[k] : 0.0;
  io_init(&tm->io, rate_hz);
  int rc = pthread_create(&tm->thread, NULL, timer_main, tm);
  if (rc != 0) {
    put_err(err, err_len, "pthread_create: %s%s", strerror(rc), "");
    free(tm);
    return NULL;
  }
  return tm;
}

void lfh_servo_timer_set_stylus(lfh_servo_timer *tm, const double *stylus_mm) {
  if (!tm || !stylus_mm) return;
  spin_lock(&tm->in_tb.writer_busy);
  memcpy(tm->stylus[tm->in_tb.back], stylus_mm, 3 * sizeof(double));
  tb_publish(&tm->in_tb);
  spin_unlock(&tm->in_tb.writer_busy);
}

int lfh_servo_timer_set_spin(lfh_servo_timer *tm, double spin_s) {
  if (!tm || !(isfinite(spin_s) && spin_s >= 0.0 && spin_s <= tm->io.period_s)) return -1;
  atomic_store_explicit(&tm->spin_ns, (long)(spin_s * 1e9 + 0.5), memory_order_relaxed);
  return 0;
}

void lfh_servo_timer_stop(lfh_servo_timer *tm) {
  if (!tm) return;
  atomic_store_explicit(&tm->stop, 1, memory_order_release);
  pthread_join(tm->thread, NULL);
  free(tm);
}

void lfh_servo_timer_stats(const lfh_servo_timer *tm, lfh_servo_io_stats *out) {
  if (tm && out) io_stats(&tm->io, out);
}

void lfh_servo_timer_output(lfh_servo_timer *tm, lfh_servo_io_output *out) {
  if (tm && out) io_output(&tm->io, out);
}
