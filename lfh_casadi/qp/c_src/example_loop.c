/*
 * example_loop.c -- a 1 kHz haptic servo loop around liblfh_force.
 *
 * A simulated double integrator (the drone) flies at the operator's
 * commanded velocity towards a wall at x = 2 m, above a floor at z = 0; the
 * loop computes the advisory haptic force every millisecond (absolute
 * deadlines with clock_nanosleep) and, to close the loop in simulation, the
 * simulated operator follows the advice (the drone executes u_cbf).
 *
 * Usage: ./example_loop [steps [fast]]     (default 2000 steps at 1 kHz;
 *        "fast" skips the sleeps).  Exits 0 when every step returned a
 *        documented status, |F| <= f_max held and the wall was not crossed.
 */
#define _GNU_SOURCE
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "lfh_force.h"

#define PERIOD_NS 1000000L /* 1 kHz */
#define MAX_D 3

static double elapsed_us(const struct timespec *a, const struct timespec *b) {
  return (double)(b->tv_sec - a->tv_sec) * 1e6 +
         (double)(b->tv_nsec - a->tv_nsec) * 1e-3;
}

static int cmp_double(const void *a, const void *b) {
  double x = *(const double *)a, y = *(const double *)b;
  return (x > y) - (x < y);
}

int main(int argc, char **argv) {
  const int d = lfh_force_dim();
  const int n_rows = lfh_force_m_max() < 2 ? lfh_force_m_max() : 2;
  const long steps = argc > 1 ? strtol(argv[1], NULL, 10) : 2000;
  const int fast = argc > 2 && strcmp(argv[2], "fast") == 0;
  const double dt = 1e-3, tau = 0.2, d_safe = 0.3, wall_x = 2.0;
  const double k_f = 0.5, f_max = 3.0;
  double x_p[MAX_D] = {0}, x_v[MAX_D] = {0}, x_vd[MAX_D] = {0};
  double u_ref[MAX_D], F[MAX_D], u_cbf[MAX_D], mu[2];
  double h[2], g[2 * MAX_D], H[2 * MAX_D * MAX_D], k1[2] = {4.0, 4.0},
      k2[2] = {4.0, 4.0};
  double *solve_us, f_peak = 0.0;
  long misses = 0, bad = 0, k, counts[64] = {0}, heap_fallbacks = 0;
  size_t arena_peak = 0, arena_cap = 0;
  int j, status = 0;
  struct timespec next, t0, t1;
  lfh_force_work *work;

  if (steps <= 0 || d > MAX_D || n_rows < 1) {
    fprintf(stderr, "usage: %s [steps>0 [fast]]\n", argv[0]);
    return 2;
  }
  /* Allocation happens here, once, outside the servo loop; the warm-up
   * sets up the QP solver's workspaces inside the work block. */
  work = lfh_force_work_create();
  solve_us = malloc((size_t)steps * sizeof *solve_us);
  if (!work || !solve_us || lfh_force_work_warm_up(work) != 0) {
    fprintf(stderr, "out of memory\n");
    return 1;
  }
  x_vd[0] = 1.0;              /* the operator pushes towards the wall ... */
  x_vd[d - 1] = -0.2;         /* ... and slightly down */
  x_p[d - 1] = 0.5;           /* start 0.5 m above the floor */
  memset(H, 0, sizeof H);     /* planes: zero curvature */

  clock_gettime(CLOCK_MONOTONIC, &next);
  for (k = 0; k < steps; ++k) {
    /* rows: wall h = wall_x - x - d_safe (g = -e_x), floor h = z - d_safe */
    memset(g, 0, sizeof g);
    h[0] = wall_x - x_p[0] - d_safe;
    g[0 * d + 0] = -1.0;
    h[1] = x_p[d - 1] - d_safe;
    g[1 * d + (d - 1)] = 1.0;
    for (j = 0; j < d; ++j) u_ref[j] = (x_vd[j] - x_v[j]) / tau;

    clock_gettime(CLOCK_MONOTONIC, &t0);
    status = lfh_force_eval(work, x_v, u_ref, n_rows, h, g, H, k1, k2, NULL,
                            k_f, f_max, F, u_cbf, mu);
    clock_gettime(CLOCK_MONOTONIC, &t1);
    solve_us[k] = elapsed_us(&t0, &t1);

    counts[status & 63]++;
    {
      size_t peak = 0;
      heap_fallbacks = lfh_force_arena_stats(work, &peak, &arena_cap);
      if (peak > arena_peak) arena_peak = peak;
    }
    if ((status & ~(LFH_RELAXED | LFH_DEGENERATE | LFH_SATURATED)) != 0) bad++;
    {
      double nf = 0.0;
      for (j = 0; j < d; ++j) nf += F[j] * F[j];
      nf = sqrt(nf);
      if (!(nf <= f_max * (1 + 1e-12))) bad++;
      if (nf > f_peak) f_peak = nf;
    }
    /* simulated plant: the (simulated) operator follows the advice */
    for (j = 0; j < d; ++j) {
      x_p[j] += dt * x_v[j] + 0.5 * dt * dt * u_cbf[j];
      x_v[j] += dt * u_cbf[j];
    }

    if (!fast) {
      struct timespec now;
      next.tv_nsec += PERIOD_NS;
      while (next.tv_nsec >= 1000000000L) {
        next.tv_nsec -= 1000000000L;
        next.tv_sec++;
      }
      clock_gettime(CLOCK_MONOTONIC, &now);
      if (now.tv_sec > next.tv_sec ||
          (now.tv_sec == next.tv_sec && now.tv_nsec > next.tv_nsec))
        misses++;
      else
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL);
    }
  }

  qsort(solve_us, (size_t)steps, sizeof *solve_us, cmp_double);
  printf("%s: %ld steps at %s, %d rows\n", lfh_force_name(), steps,
         fast ? "full speed" : "1 kHz", n_rows);
  printf("solve time [us]: median %.2f  p99 %.2f  max %.2f\n",
         solve_us[steps / 2], solve_us[(long)(0.99 * (double)(steps - 1))],
         solve_us[steps - 1]);
  printf("deadline misses: %ld\n", misses);
  printf("final x = %.4f m (wall at %.2f, margin %.2f), peak |F| %.3f N\n",
         x_p[0], wall_x, d_safe, f_peak);
  printf("status counts:");
  for (j = 0; j < 64; ++j)
    if (counts[j]) printf(" [%d]=%ld", j, counts[j]);
  printf("\n");
  printf("solver workspaces: %zu bytes in the work block; arena: peak %zu of "
         "%zu bytes, heap fallbacks %ld\n",
         lfh_force_persistent_bytes(work), arena_peak, arena_cap,
         heap_fallbacks);
  if (heap_fallbacks != 0) bad++;
  lfh_force_work_destroy(work);
  free(solve_us);
  if (bad || x_p[0] > wall_x) {
    printf("FAILED (%ld bad steps)\n", bad);
    return 1;
  }
  printf("OK\n");
  return 0;
}
