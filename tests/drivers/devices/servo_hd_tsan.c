/*
 * servo_hd_tsan.c -- the runners of lfh_servo_hd.h under concurrent callers,
 * for -fsanitize=thread (tests/drivers/devices/test_servo_device.py builds
 * and runs it).
 *
 * The HD runner ticks a servo inside the stand-in HD library's scheduler
 * thread (libfakehd.so, dlopen'ed by lfh_servo_hd_open); the timer runner
 * ticks a second servo on its own thread.  Meanwhile a feeder thread hands
 * both servos a state and a rows set every millisecond, a stylus thread
 * hands the timer runner a new stylus every 0.2 ms (each one (k, -k, 2k)),
 * two reader threads read both runners' outputs and stats, and a drainer
 * empties both rings.  Checked: every output is one consistent set (the
 * timer's stylus is (k, -k, 2k) for one k, and k never goes back), both
 * runners ticked at about 1 kHz, no HD fault; a data race is
 * ThreadSanitizer's to report.
 *
 * Usage: ./servo_hd_tsan LIBFAKEHD SECONDS.  Prints one line of counts and
 * exits 0 when every check passed.
 */
#define _GNU_SOURCE
#include <math.h>
#include <pthread.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "lfh_servo_hd.h"

static atomic_int g_stop;
static lfh_servo *g_sv_hd, *g_sv_tm;
static lfh_servo_hd *g_hd;
static lfh_servo_timer *g_tm;
static atomic_long g_torn, g_back, g_reads;

static void sleep_us(long us) {
  struct timespec ts = {us / 1000000, (us % 1000000) * 1000};
  nanosleep(&ts, NULL);
}

static void *feeder(void *arg) {
  (void)arg;
  double z[3] = {0, 0, 0}, h = 0.05, g[3] = {-1, 0, 0};
  int32_t grp = 0;
  while (!atomic_load(&g_stop)) {
    double now = lfh_servo_clock();
    lfh_servo *svs[2] = {g_sv_hd, g_sv_tm};
    for (int i = 0; i < 2; i++) {
      lfh_servo_set_state(svs[i], z, z, now);
      lfh_servo_set_rows(svs[i], 1, &h, g, NULL, &grp, now, z);
    }
    sleep_us(1000);
  }
  return NULL;
}

static void *styler(void *arg) {
  (void)arg;
  for (long k = 1; !atomic_load(&g_stop); k++) {
    double p[3] = {(double)k, (double)-k, (double)(2 * k)};
    lfh_servo_timer_set_stylus(g_tm, p);
    sleep_us(200);
  }
  return NULL;
}

static void *reader(void *arg) {
  (void)arg;
  double last_k = 0, last_tick = 0;
  lfh_servo_io_output o;
  lfh_servo_io_stats s;
  while (!atomic_load(&g_stop)) {
    lfh_servo_timer_output(g_tm, &o);
    double k = o.stylus_mm[0];
    if (o.tick > 0 && (o.stylus_mm[1] != -k || o.stylus_mm[2] != 2 * k))
      atomic_fetch_add(&g_torn, 1);
    if (k < last_k || o.tick < last_tick) atomic_fetch_add(&g_back, 1);
    last_k = k;
    last_tick = o.tick;
    lfh_servo_hd_output(g_hd, &o);
    if (o.tick > 0 && !(isfinite(o.force_n[0]) && isfinite(o.t))) atomic_fetch_add(&g_torn, 1);
    lfh_servo_timer_stats(g_tm, &s);
    lfh_servo_hd_stats(g_hd, &s);
    atomic_fetch_add(&g_reads, 1);
    sleep_us(50);
  }
  return NULL;
}

static void *drainer(void *arg) {
  (void)arg;
  size_t sz = lfh_servo_record_size();
  void *buf = malloc(64 * sz);
  while (!atomic_load(&g_stop)) {
    lfh_servo_drain(g_sv_hd, buf, 64);
    lfh_servo_drain(g_sv_tm, buf, 64);
    sleep_us(2000);
  }
  free(buf);
  return NULL;
}

int main(int argc, char **argv) {
  if (argc < 3) {
    fprintf(stderr, "usage: %s LIBFAKEHD SECONDS\n", argv[0]);
    return 2;
  }
  double seconds = atof(argv[2]);
  lfh_servo_settings st;
  lfh_servo_settings_default(&st);
  g_sv_hd = lfh_servo_create(&st, 1024);
  g_sv_tm = lfh_servo_create(&st, 1024);
  char err[256] = "";
  g_hd = lfh_servo_hd_open(argv[1], g_sv_hd, 1000.0, err, sizeof err);
  if (!g_hd || lfh_servo_hd_start(g_hd, NULL, err, sizeof err) != 0) {
    fprintf(stderr, "hd: %s\n", err);
    return 1;
  }
  g_tm = lfh_servo_timer_start(g_sv_tm, 1000.0, 0, NULL, err, sizeof err);
  if (!g_tm) {
    fprintf(stderr, "timer: %s\n", err);
    return 1;
  }
  pthread_t th[5];
  void *(*fns[5])(void *) = {feeder, styler, reader, reader, drainer};
  for (int i = 0; i < 5; i++) pthread_create(&th[i], NULL, fns[i], NULL);
  sleep_us((long)(seconds * 1e6));
  lfh_servo_io_stats hs, ts;
  lfh_servo_hd_stats(g_hd, &hs);
  lfh_servo_timer_stats(g_tm, &ts);
  atomic_store(&g_stop, 1);
  for (int i = 0; i < 5; i++) pthread_join(th[i], NULL);
  lfh_servo_hd_close(g_hd);
  lfh_servo_timer_stop(g_tm);
  lfh_servo_destroy(g_sv_hd);
  lfh_servo_destroy(g_sv_tm);
  printf("hd_ticks %.0f timer_ticks %.0f fault %.0f torn %ld back %ld reads %ld\n", hs.ticks,
         ts.ticks, hs.fault, atomic_load(&g_torn), atomic_load(&g_back), atomic_load(&g_reads));
  int ok = hs.ticks > 500 * seconds && ts.ticks > 500 * seconds && hs.fault == 0 &&
           atomic_load(&g_torn) == 0 && atomic_load(&g_back) == 0 && atomic_load(&g_reads) > 100;
  return ok ? 0 : 1;
}
