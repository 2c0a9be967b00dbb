/*
 * servo_tsan.c -- the servo's hand-off under concurrent writers, for
 * -fsanitize=thread (tests/lfh_casadi/loop/test_servo.py builds and runs it).
 *
 * A writer thread publishes a new rows set and a new gains set every
 * millisecond (absolute deadlines), a state thread a new state every
 * millisecond, and a drainer thread empties the record ring; the main thread
 * is the servo thread and runs N ticks as fast as it can.  Each set carries
 * its own checksum (rows: the last row's h is an FNV-1a hash of the rest of
 * the set; gains: the last group's k1 is a 26-bit hash of the rest); after
 * every tick the servo thread reads the sets the tick used
 * (lfh_servo_current_rows / _gains) and checks the hash, that the ids never
 * go back, and that the tick's record names the same sets.  A torn set
 * (parts of two sets) fails the hash; a data race is ThreadSanitizer's to
 * report.
 *
 * Usage: ./servo_tsan [ticks]    (default 1000000).  Prints one line of
 * counts and exits 0 when every check passed.
 */
#define _GNU_SOURCE
#include <math.h>
#include <pthread.h>
#include <stdatomic.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "lfh_servo.h"

#define MAXN 24 /* rows per set: 2..MAXN */

/* The hashes read the servo thread's (or the writer's) own copies: no
 * shared memory, so ThreadSanitizer need not watch them (which makes the
 * 10^6-tick run some ten times faster). */
#if defined(__GNUC__)
#define LOCAL_ONLY __attribute__((no_sanitize_thread))
#else
#define LOCAL_ONLY
#endif
#define NG 8    /* gain groups per set: 2..NG */

static atomic_int stop_flag;
static atomic_long rows_sets, gains_sets, states, drained, writer_errors;

LOCAL_ONLY static uint64_t fnv(uint64_t hsh, const void *p, size_t n) {
  const unsigned char *b = (const unsigned char *)p;
  size_t i;
  for (i = 0; i < n; ++i) {
    hsh ^= b[i];
    hsh *= 1099511628211ull;
  }
  return hsh;
}

LOCAL_ONLY static uint64_t rows_hash(int n, const double *h, const double *g,
                          const int32_t *group, int d) {
  uint64_t x = fnv(14695981039346656037ull, &n, sizeof n);
  x = fnv(x, h, sizeof(double) * (size_t)(n - 1));
  x = fnv(x, g, sizeof(double) * (size_t)n * (size_t)d);
  x = fnv(x, group, sizeof(int32_t) * (size_t)n);
  return x & ((1ull << 52) - 1); /* exact as a double */
}

LOCAL_ONLY static uint64_t gains_hash(int n, const double *k1, const double *k2) {
  uint64_t x = fnv(14695981039346656037ull, &n, sizeof n);
  x = fnv(x, k1, sizeof(double) * (size_t)(n - 1));
  x = fnv(x, k2, sizeof(double) * (size_t)n);
  return x & ((1ull << 26) - 1); /* a gain <= 1e8 */
}

static double urand(uint64_t *s) {
  *s = *s * 6364136223846793005ull + 1442695040888963407ull;
  return (double)(*s >> 11) / 9007199254740992.0;
}

static void next_ms(struct timespec *t) {
  t->tv_nsec += 1000000L;
  if (t->tv_nsec >= 1000000000L) {
    t->tv_nsec -= 1000000000L;
    t->tv_sec++;
  }
}

static void *writer(void *arg) {
  lfh_servo *sv = (lfh_servo *)arg;
  const int d = lfh_force_dim();
  double h[MAXN], g[MAXN * 3], k1[NG], k2[NG];
  int32_t group[MAXN];
  uint64_t seed = 12345;
  long k = 0;
  struct timespec next;
  clock_gettime(CLOCK_MONOTONIC, &next);
  while (!atomic_load(&stop_flag)) {
    int n = 2 + (int)(urand(&seed) * (MAXN - 1)), ng = 2 + (int)(urand(&seed) * (NG - 1));
    int i;
    for (i = 0; i < n; ++i) {
      int j;
      h[i] = urand(&seed) * 2.0 - 0.5;
      for (j = 0; j < d; ++j) g[i * d + j] = urand(&seed) * 2.0 - 1.0;
      group[i] = (int32_t)(urand(&seed) * (NG + 2));
    }
    h[n - 1] = (double)rows_hash(n, h, g, group, d);
    for (i = 0; i < ng; ++i) {
      k1[i] = 0.5 + 4.0 * urand(&seed);
      k2[i] = 0.5 + 4.0 * urand(&seed);
    }
    k1[ng - 1] = (double)gains_hash(ng, k1, k2);
    ++k;
    if (lfh_servo_set_rows(sv, n, h, g, NULL, group, lfh_servo_clock(), NULL) != k)
      atomic_fetch_add(&writer_errors, 1);
    if (lfh_servo_set_gains(sv, ng, k1, k2, 0.0) != k) atomic_fetch_add(&writer_errors, 1);
    atomic_fetch_add(&rows_sets, 1);
    atomic_fetch_add(&gains_sets, 1);
    next_ms(&next);
    clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL);
  }
  return NULL;
}

static void *state_writer(void *arg) {
  lfh_servo *sv = (lfh_servo *)arg;
  double x_p[3] = {0, 0, 0}, x_v[3] = {0.3, -0.2, 0.1};
  struct timespec next;
  clock_gettime(CLOCK_MONOTONIC, &next);
  while (!atomic_load(&stop_flag)) {
    int j;
    for (j = 0; j < 3; ++j) x_p[j] += 1e-3 * x_v[j];
    lfh_servo_set_state(sv, x_p, x_v, lfh_servo_clock());
    atomic_fetch_add(&states, 1);
    next_ms(&next);
    clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL);
  }
  return NULL;
}

static void *drainer(void *arg) {
  lfh_servo *sv = (lfh_servo *)arg;
  size_t rs = lfh_servo_record_size();
  unsigned char *buf = malloc(rs * 256);
  uint64_t expect = 0;
  struct timespec pause = {0, 200000L};
  long bad = 0;
  if (!buf) return NULL;
  for (;;) {
    int done = atomic_load(&stop_flag);
    long n = lfh_servo_drain(sv, buf, 256), i;
    for (i = 0; i < n; ++i) { /* ticks in order; gaps only where records were dropped */
      lfh_servo_record *r = (lfh_servo_record *)(void *)(buf + (size_t)i * rs);
      if (r->tick < expect) bad++;
      expect = r->tick + 1;
    }
    atomic_fetch_add(&drained, n);
    if (done && n == 0) break;
    nanosleep(&pause, NULL);
  }
  if (bad) atomic_fetch_add(&writer_errors, bad);
  free(buf);
  return NULL;
}

int main(int argc, char **argv) {
  const long ticks = argc > 1 ? strtol(argv[1], NULL, 10) : 1000000L;
  const int d = lfh_force_dim();
  lfh_servo_settings st;
  lfh_servo *sv;
  pthread_t tw, ts, td;
  double h[MAXN + 8], g[(MAXN + 8) * 3], k1[64], k2[64], F[3], rs_stamp;
  int32_t group[MAXN + 8];
  unsigned char *rec;
  uint64_t last_rows = 0, last_gains = 0, rid, gid;
  long k, torn_rows = 0, torn_gains = 0, back = 0, mismatch = 0, checked_rows = 0,
           checked_gains = 0, bad_force = 0;
  double stylus[3] = {0.0, 0.0, -40.0}, ramp;

  lfh_servo_settings_default(&st);
  st.stale_s = 10.0; /* the check is about hand-off, not staleness */
  st.f_max = 3.0;
  sv = lfh_servo_create(&st, 1024);
  rec = malloc(lfh_servo_record_size());
  if (!sv || !rec) {
    fprintf(stderr, "lfh_servo_create failed\n");
    return 2;
  }
  pthread_create(&tw, NULL, writer, sv);
  pthread_create(&ts, NULL, state_writer, sv);
  pthread_create(&td, NULL, drainer, sv);
  for (k = 0; k < ticks; ++k) {
    int n, ng;
    stylus[0] = 20.0 * sin(1e-4 * (double)k);
    lfh_servo_tick(sv, lfh_servo_clock(), stylus, F);
    if (!(isfinite(F[0]) && isfinite(F[1]) && isfinite(F[2]))) bad_force++;
    n = lfh_servo_current_rows(sv, h, g, group, MAXN + 8, &rid, &rs_stamp);
    ng = lfh_servo_current_gains(sv, k1, k2, NULL, NULL, 64, &gid, &ramp);
    lfh_servo_last_record(sv, rec);
    if (((lfh_servo_record *)(void *)rec)->rows_id != rid ||
        ((lfh_servo_record *)(void *)rec)->gains_id != gid)
      mismatch++;
    if (rid < last_rows || gid < last_gains) back++;
    last_rows = rid;
    last_gains = gid;
    if (rid != 0) {
      checked_rows++;
      if (n < 2 || n > MAXN || h[n - 1] != (double)rows_hash(n, h, g, group, d)) torn_rows++;
    }
    if (gid != 0) {
      checked_gains++;
      if (ng < 2 || ng > NG || k1[ng - 1] != (double)gains_hash(ng, k1, k2)) torn_gains++;
    }
  }
  atomic_store(&stop_flag, 1);
  pthread_join(tw, NULL);
  pthread_join(ts, NULL);
  pthread_join(td, NULL);
  printf("ticks %ld rows_sets %ld gains_sets %ld states %ld checked_rows %ld "
         "checked_gains %ld distinct_rows_seen %llu torn_rows %ld torn_gains %ld "
         "ids_back %ld record_mismatch %ld writer_errors %ld drained %ld "
         "overflows %llu bad_force %ld\n",
         ticks, atomic_load(&rows_sets), atomic_load(&gains_sets), atomic_load(&states),
         checked_rows, checked_gains, (unsigned long long)last_rows, torn_rows, torn_gains,
         back, mismatch, atomic_load(&writer_errors), atomic_load(&drained),
         (unsigned long long)lfh_servo_overflows(sv), bad_force);
  k = atomic_load(&drained) + (long)lfh_servo_overflows(sv);
  lfh_servo_destroy(sv);
  free(rec);
  if (torn_rows || torn_gains || back || mismatch || atomic_load(&writer_errors) ||
      bad_force || k != ticks || checked_rows == 0) {
    printf("FAILED\n");
    return 1;
  }
  printf("OK\n");
  return 0;
}
