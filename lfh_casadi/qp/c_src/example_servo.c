/*
 * example_servo.c -- the haptic servo of lfh_servo.h at 1 kHz, fed by a
 * second thread, as a device integration runs it.
 *
 * The main thread is the device's servo thread: every millisecond
 * (absolute deadlines) it ticks the servo with a scripted stylus that
 * pushes forward, and would send the returned force to the device.  A
 * feeder thread plays the rest of the system at 100 Hz: it drains the
 * servo's records, flies a simulated drone at the last commanded velocity
 * x_vd (the drone executes the operator's command; the force only
 * advises), hands the drone's state to the servo, and every third period
 * hands over the constraint rows of a wall at x = 2 m (h = 2 - x - 0.3);
 * the drone starts at x = 1.5 m.
 *
 * Usage: ./example_servo [ticks]   (default 2000).  Prints the tick compute
 * time and exits 0 when every record was drained, the forces were finite
 * and within f_max, and the force pushed back from the wall.
 */
#define _GNU_SOURCE
#include <math.h>
#include <pthread.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "lfh_servo.h"

#define MAX_D 3

static atomic_int done;

struct feeder {
  lfh_servo *servo;
  double *tick_ns; /* one per tick, from the records */
  long n_ticks, n_drained, bad;
  double min_force_x; /* most negative world x force seen (pushing back) */
};

static void add_ms(struct timespec *t, long ms) {
  t->tv_nsec += ms * 1000000L;
  while (t->tv_nsec >= 1000000000L) {
    t->tv_nsec -= 1000000000L;
    t->tv_sec++;
  }
}

static void *feed(void *arg) {
  struct feeder *f = (struct feeder *)arg;
  const int d = lfh_force_dim();
  const size_t rs = lfh_servo_record_size();
  unsigned char *buf = malloc(rs * 64);
  double x_p[MAX_D] = {0}, x_v[MAX_D] = {0}, x_vd[MAX_D] = {0}, h[1], g[MAX_D] = {0};
  int32_t group[1] = {0};
  struct timespec next;
  long period = 0;
  if (!buf) return NULL;
  g[0] = -1.0;
  x_p[0] = 1.5;
  clock_gettime(CLOCK_MONOTONIC, &next);
  for (;;) {
    int last = atomic_load(&done);
    long n, i;
    int j;
    while ((n = lfh_servo_drain(f->servo, buf, 64)) > 0)
      for (i = 0; i < n; ++i) {
        const lfh_servo_record *r = (const lfh_servo_record *)(const void *)(buf + (size_t)i * rs);
        double nf = sqrt(r->force[0] * r->force[0] + r->force[1] * r->force[1] +
                         r->force[2] * r->force[2]);
        if (r->tick < (uint64_t)f->n_ticks) f->tick_ns[r->tick] = r->tick_ns;
        if (!(nf <= 10.0)) f->bad++; /* f_max of the defaults */
        if (r->force[0] < f->min_force_x) f->min_force_x = r->force[0];
        for (j = 0; j < d; ++j) x_vd[j] = r->x_vd[j];
        f->n_drained++;
      }
    if (last) break;
    /* the drone: first-order tracking of x_vd (time constant 0.2 s) */
    for (j = 0; j < d; ++j) {
      x_v[j] += 0.01 / 0.2 * (x_vd[j] - x_v[j]);
      x_p[j] += 0.01 * x_v[j];
    }
    lfh_servo_set_state(f->servo, x_p, x_v, lfh_servo_clock());
    if (period++ % 3 == 0) { /* the wall's row, at ~33 Hz */
      h[0] = 2.0 - x_p[0] - 0.3;
      lfh_servo_set_rows(f->servo, 1, h, g, NULL, group, lfh_servo_clock(), x_p);
    }
    add_ms(&next, 10);
    clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL);
  }
  free(buf);
  return NULL;
}

static int cmp_double(const void *a, const void *b) {
  double x = *(const double *)a, y = *(const double *)b;
  return (x > y) - (x < y);
}

int main(int argc, char **argv) {
  const long ticks = argc > 1 ? strtol(argv[1], NULL, 10) : 2000;
  lfh_servo_settings st;
  struct feeder f;
  pthread_t th;
  struct timespec next, now;
  double stylus[3] = {0.0, 0.0, -40.0}, F_dev[3], k1[1] = {4.0}, k2[1] = {4.0};
  long k, misses = 0;
  int ok;

  if (ticks <= 0) {
    fprintf(stderr, "usage: %s [ticks>0]\n", argv[0]);
    return 2;
  }
  lfh_servo_settings_default(&st); /* the OpenHaptics axis map; see lfh_servo.h */
  memset(&f, 0, sizeof f);
  f.servo = lfh_servo_create(&st, 4096);
  f.n_ticks = ticks;
  f.tick_ns = calloc((size_t)ticks, sizeof(double));
  if (!f.servo || !f.tick_ns) {
    fprintf(stderr, "out of memory\n");
    return 1;
  }
  lfh_servo_set_gains(f.servo, 1, k1, k2, 0.0);
  pthread_create(&th, NULL, feed, &f);
  clock_gettime(CLOCK_MONOTONIC, &next);
  for (k = 0; k < ticks; ++k) {
    lfh_servo_tick(f.servo, lfh_servo_clock(), stylus, F_dev);
    /* here a device driver would render F_dev */
    add_ms(&next, 1);
    clock_gettime(CLOCK_MONOTONIC, &now);
    if (now.tv_sec > next.tv_sec || (now.tv_sec == next.tv_sec && now.tv_nsec > next.tv_nsec))
      misses++;
    else
      clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL);
  }
  atomic_store(&done, 1);
  pthread_join(th, NULL);
  qsort(f.tick_ns, (size_t)ticks, sizeof(double), cmp_double);
  printf("%s servo: %ld ticks at 1 kHz, %ld deadline misses\n", lfh_force_name(), ticks,
         misses);
  printf("tick compute [us]: median %.2f  p99 %.2f  max %.2f\n", f.tick_ns[ticks / 2] * 1e-3,
         f.tick_ns[(long)(0.99 * (double)(ticks - 1))] * 1e-3, f.tick_ns[ticks - 1] * 1e-3);
  printf("records drained %ld, dropped %llu; strongest push back %.3f N\n", f.n_drained,
         (unsigned long long)lfh_servo_overflows(f.servo), -f.min_force_x);
  ok = f.bad == 0 && f.n_drained + (long)lfh_servo_overflows(f.servo) == ticks &&
       f.min_force_x < 0.0;
  lfh_servo_destroy(f.servo);
  free(f.tick_ns);
  printf(ok ? "OK\n" : "FAILED\n");
  return ok ? 0 : 1;
}
