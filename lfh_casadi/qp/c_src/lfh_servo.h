/*
 * lfh_servo.h -- the haptic servo: one control law from stylus to force, in C.
 *
 * This header is handwritten and size-independent, like lfh_force.h; it is
 * built into the same library (liblfh_force.so) as the generated CBF-QP and
 * uses its size (d = lfh_force_dim(), m = lfh_force_m_max()).
 *
 * One tick (lfh_servo_tick, called by the device's servo thread)
 * -------------------------------------------------------------
 *   1. stylus p [mm, device frame] -> x_vd [m/s, world]:
 *          e = p - p0;  e' = e max(0, |e| - r_db) / |e|;
 *          x_vd = sat_vmax(s M e')          (world z = 0 when d = 2)
 *      (neutral point p0, radial dead band r_db, axis matrix M with
 *      v_world = M v_device, scale s, speed limit vmax: the rule of
 *      lfh_casadi.loop.stylus.stylus_to_velocity);
 *   2. u_ref = (x_vd - x_v) / dt_ref;
 *   3. the rows, propagated to the tick time t (see "Propagation");
 *   4. the m_max rows of smallest propagated h, in their given order (ties
 *      keep the earlier row; a NaN h counts as +inf);
 *   5. each row's gains (k1, k2) from its group's gains (ramped, see
 *      "Gains"); a group without gains takes the default gains;
 *   6. lfh_force_eval(): the CBF-QP, F = k_f (u_cbf - u_ref), |F| <= f_max;
 *   7. the stale-input ramp: while the state or the rows are older than
 *      stale_s (t - their stamp; never received counts as stale) the force
 *      scale falls to 0 at rate 1/ramp_s, and rises back to 1 at the same
 *      rate once both are fresh; the very first tick, if fresh, starts at 1.
 *      F *= scale; a tick with scale < 1 carries LFH_WATCHDOG;
 *   8. the force in the device frame: F_dev = force_scale M' F (F padded
 *      with z = 0 when d = 2), and |F_dev| <= device_max_force_n;
 *   9. a record of the tick into the ring (see "Records").
 *
 * Propagation (what is propagated, what is held)
 * ----------------------------------------------
 * Rows come at the constraint rate (e.g. 30 Hz) and hold for their stamp
 * t_r; the state (x_p, x_v at stamp t_s) comes at its own rate.  Between
 * updates each tick moves every row's barrier value to the tick:
 *
 *     x^_p(t) = x_p + x_v * clip(t - t_s, 0, propagate_max_s)
 *     h_i(t)  = h_i + g_i' (x^_p(t) - x_p(t_r))
 *
 * x_p(t_r), the position the rows hold for, is the x_p passed with the rows
 * if given, else it is taken from the last 32 states the servo has seen:
 * interpolated linearly between the two states around t_r, or extrapolated
 * with a state's velocity (again at most propagate_max_s) when t_r is
 * outside them; it is re-estimated while t_r is newer than every state seen.
 * Propagated: h (first order, along g).  Held: g, H and the groups (as the
 * rows gave them), x_v (the last state's; no acceleration is estimated).
 * Propagation stops (h as given) when settings.propagate is 0 or no state
 * has been seen.  The record of each tick carries x^_p(t) and the offset
 * x^_p(t) - x_p(t_r) it applied.
 *
 * Gains
 * -----
 * A gains set gives (k1, k2) for groups 0..n_groups-1 and a ramp time T.
 * The first tick that sees it starts a linear ramp from the gains the ticks
 * used at that moment (mid-ramp values too) to the new ones:
 *     k(t) = k0 + a (k_new - k0),  a = min(1, (t - t0) / T)
 * (T = 0: at once; a = 1 sets the new gains exactly).  The rule of
 * lfh_casadi.loop.gains.GainsTable.  A set taken by the very first tick
 * applies at once.  Groups >= n_groups take settings.default_k1/k2 (as
 * their target, ramped like the others); groups >= LFH_SERVO_MAX_GROUPS
 * take them always.
 *
 * Status (bits of lfh_force.h, plus LFH_WATCHDOG)
 * -----------------------------------------------
 * The bits of lfh_force_eval(), and:
 *   LFH_BAD_INPUT   also when the stylus, the state or t is non-finite or
 *                   absurd (|x| > 1e8), or before the first state: F = 0
 *                   (and x_vd = 0 for a bad stylus)
 *   LFH_SATURATED   also when |F_dev| was clipped to device_max_force_n
 *   LFH_WATCHDOG    the stale-input ramp scaled this tick's force (< 1)
 * A non-finite row entry makes that row degenerate (LFH_DEGENERATE, the row
 * is ignored), as in lfh_force_eval().  Whatever the inputs, F and F_dev are
 * finite, |F| <= f_max and |F_dev| <= device_max_force_n.
 *
 * Threads, hand-off and allocation
 * --------------------------------
 * One thread ticks (the servo thread); any other threads may call the
 * setters (lfh_servo_set_state / _rows / _gains / _settings) and one thread
 * at a time drains the ring.  Each input is handed over through its own
 * triple buffer (C11 atomics): a setter fills a buffer no one else uses and
 * publishes it with one atomic exchange; the tick takes the newest
 * published buffer with one atomic exchange.  The servo thread never waits:
 * no lock, no retry loop, no allocation, no system call (the clock read of
 * the record's tick_ns is the vDSO's).  Calls of the same setter from
 * several threads are serialised among themselves by a spin flag the servo
 * never touches.  A tick sees each set whole (never a torn one): the set
 * published last before the tick's exchange, or the one before.
 * Memory is allocated once, by lfh_servo_create().
 *
 * Records
 * -------
 * Every tick writes one lfh_servo_record (lfh_servo_record_size() bytes:
 * the struct below followed by lfh_force_m_max() lfh_servo_row slots, the
 * first n_rows used) into a single-producer / single-consumer lock-free
 * ring.  When the ring is full the tick's record is dropped and counted
 * (lfh_servo_overflows); the tick never blocks.  lfh_servo_drain() copies
 * out what is queued, oldest first.
 *
 * Times are seconds on the caller's clock; every time given to the servo
 * (t of the ticks, the stamps of state and rows) must be on the same clock,
 * e.g. lfh_servo_clock() (CLOCK_MONOTONIC; Python's time.monotonic()).
 * Units (SI) and frames: stylus [mm, device frame], x_vd, x_v [m/s, world],
 * x_p [m, world], forces [N], gains k1 [1/s^2], k2 [1/s].
 */
#ifndef LFH_SERVO_H
#define LFH_SERVO_H

#include <stddef.h>
#include <stdint.h>

#include "lfh_force.h"

#ifdef __cplusplus
extern "C" {
#endif

/** Version of this C API; bumped on any incompatible change. */
#define LFH_SERVO_API_VERSION 1
/** Largest number of gain groups a gains set holds. */
#define LFH_SERVO_MAX_GROUPS 64
/** States the servo keeps to find the position the rows hold for. */
#define LFH_SERVO_STATE_HISTORY 32

/** The status bit the servo adds to those of enum lfh_force_status. */
enum lfh_servo_status {
  LFH_WATCHDOG = 64
};

/** Settings of the servo (lfh_servo_settings_default() gives the defaults). */
typedef struct lfh_servo_settings {
  double dt_ref;             /**< u_ref = (x_vd - x_v)/dt_ref [s], > 0 (0.5) */
  double k_f;                /**< force gain [N/(m/s^2)], >= 0 (1) */
  double f_max;              /**< |F| <= f_max [N], > 0 (10) */
  double stale_s;            /**< inputs older than this are stale [s], > 0 (0.1) */
  double ramp_s;             /**< stale ramp full <-> zero [s], > 0 (0.1) */
  double default_k1;         /**< gains of groups without gains, > 0 (1) */
  double default_k2;         /**< (2) */
  double propagate_max_s;    /**< longest extrapolation of a state [s], >= 0 (0.1) */
  double neutral_mm[3];      /**< stylus position of zero command [mm] (0) */
  double scale_m_s_per_mm;   /**< speed per mm past the dead band, > 0 (0.02) */
  double dead_band_mm;       /**< radius of the dead band [mm], >= 0 (5) */
  double max_speed_m_s;      /**< |x_vd| limit [m/s], > 0 (2) */
  double axis[9];            /**< v_world = axis v_device, row-major, orthonormal
                                  (the OpenHaptics default map -z, -x, y) */
  double force_scale;        /**< F_dev = force_scale axis' F, >= 0 (1) */
  double device_max_force_n; /**< |F_dev| limit [N], > 0, may be +inf (inf) */
  int32_t m_max;             /**< rows the QP takes, 1..lfh_force_m_max() (all) */
  int32_t propagate;         /**< 1: propagate rows to the tick, 0: hold them (1) */
} lfh_servo_settings;

/** What the QP took of one row (one slot of a record). */
typedef struct lfh_servo_row {
  int32_t index;             /**< row of its set */
  int32_t group;             /**< its group */
  double h;                  /**< propagated barrier value [m] */
  double k1, k2;             /**< gains of the tick */
  double mu;                 /**< its multiplier */
} lfh_servo_row;

/** One tick, as recorded in the ring (vectors have 3 entries; z = 0 if d = 2). */
typedef struct lfh_servo_record {
  uint64_t tick;             /**< tick counter, from 0 */
  uint64_t rows_id;          /**< id of the rows set used (0: none yet) */
  uint64_t gains_id;         /**< id of the gains set ramped to (0: defaults) */
  uint64_t state_id;         /**< id of the state used (0: none yet) */
  uint64_t settings_id;      /**< id of the settings used (1: those of create) */
  double t;                  /**< tick time [s] */
  double stylus_mm[3];       /**< stylus, device frame [mm] */
  double x_vd[3];            /**< commanded velocity, world [m/s] */
  double x_p[3];             /**< x^_p(t), the extrapolated position [m] */
  double x_v[3];             /**< velocity used [m/s] */
  double delta_p[3];         /**< x^_p(t) - x_p(t_r) applied to the rows [m] */
  double u_ref[3];           /**< reference acceleration [m/s^2] */
  double u_cbf[3];           /**< the QP's answer [m/s^2] */
  double force[3];           /**< F, world, after f_max and the ramp [N] */
  double force_device[3];    /**< F_dev, device frame [N] */
  double scale;              /**< stale-ramp scale in [0, 1] */
  double state_stamp;        /**< stamp of the state used [s] (NaN: none) */
  double rows_stamp;         /**< stamp of the rows used [s] (NaN: none) */
  double tick_ns;            /**< compute time of the tick [ns] */
  int32_t status;            /**< status bits */
  int32_t n_rows;            /**< rows the QP took (slots of rows[] used) */
  lfh_servo_row rows[];      /**< lfh_force_m_max() slots */
} lfh_servo_record;

/** Opaque servo (inputs, tick state, force work memory, ring). */
typedef struct lfh_servo lfh_servo;

/** LFH_SERVO_API_VERSION the library was built with. */
LFH_API int lfh_servo_api_version(void);
/** Largest number of rows one rows set holds (>= lfh_force_m_max()). */
LFH_API int lfh_servo_max_rows(void);
/** Bytes of one record (the struct plus lfh_force_m_max() row slots). */
LFH_API size_t lfh_servo_record_size(void);
/** Byte offset of a named field of lfh_servo_record ("tick", "x_vd", ...,
 *  "rows") or of lfh_servo_row ("row.index", ..., "row.mu"); -1 if unknown.
 *  *size (may be NULL) receives the field's size in bytes. */
LFH_API long lfh_servo_record_field(const char *name, long *size);
/** sizeof(lfh_servo_settings), for bindings to check their layout. */
LFH_API size_t lfh_servo_settings_size(void);
/** Seconds of CLOCK_MONOTONIC (the clock a C servo thread would use). */
LFH_API double lfh_servo_clock(void);

/** Fill *s with the defaults (see lfh_servo_settings). */
LFH_API void lfh_servo_settings_default(lfh_servo_settings *s);
/** NULL if *s is usable, else a message naming the first bad field
 *  ("k_f: expected a finite number >= 0"). */
LFH_API const char *lfh_servo_settings_error(const lfh_servo_settings *s);

/**
 * Allocate a servo with these settings and a ring of ring_capacity records
 * (rounded up to a power of two, >= 2), and warm its force work memory up.
 * NULL if the settings are invalid, ring_capacity < 1 or memory is short.
 * Call outside the servo loop.
 */
LFH_API lfh_servo *lfh_servo_create(const lfh_servo_settings *s,
                                    long ring_capacity);
/** Free a servo (NULL is ignored); no other call may be running on it. */
LFH_API void lfh_servo_destroy(lfh_servo *servo);

/*
 * Setters (any thread).  Each copies its arguments into a free buffer and
 * publishes it; the next tick uses it.  Each returns the id of the new set
 * (1, 2, ... per input, as recorded), or -LFH_BAD_ARGUMENT (nothing
 * published) for an unusable argument.
 */

/** The latest state: x_p[d] [m], x_v[d] [m/s] at stamp [s].  Non-finite
 *  values are accepted; ticks with them give F = 0 and LFH_BAD_INPUT. */
LFH_API long long lfh_servo_set_state(lfh_servo *servo, const double *x_p,
                                      const double *x_v, double stamp);
/**
 * A new rows set: n_rows (0..lfh_servo_max_rows()) rows, row-major as in
 * lfh_force.h: h[n], g[n*d], H[n*d*d] (NULL: all 0), group[n] (>= 0), the
 * stamp they hold for, and x_p[d], the position they hold for (NULL: from
 * the states, see "Propagation").  Refused: a bad count, a NULL array
 * with n_rows > 0, a negative group, a non-finite stamp or x_p.
 */
LFH_API long long lfh_servo_set_rows(lfh_servo *servo, int n_rows,
                                     const double *h, const double *g,
                                     const double *H, const int32_t *group,
                                     double stamp, const double *x_p);
/**
 * A new gains set: k1[s], k2[s] of groups s = 0..n_groups-1
 * (n_groups <= LFH_SERVO_MAX_GROUPS; finite, >= 0), ramped in over
 * ramp_s >= 0 seconds (see "Gains").
 */
LFH_API long long lfh_servo_set_gains(lfh_servo *servo, int n_groups,
                                      const double *k1, const double *k2,
                                      double ramp_s);
/** New settings (refused unless lfh_servo_settings_error(s) is NULL). */
LFH_API long long lfh_servo_set_settings(lfh_servo *servo,
                                         const lfh_servo_settings *s);

/**
 * One tick at time t [s] with the stylus position stylus_mm[3] [mm, device
 * frame] (NULL: non-finite).  Writes the force in the device frame to
 * force_device[3] (may be NULL) and a record to the ring; returns the
 * status bits.  Only one thread may tick (the servo thread).
 */
LFH_API int lfh_servo_tick(lfh_servo *servo, double t, const double *stylus_mm,
                           double *force_device);
/** Copy the last tick's record to out (lfh_servo_record_size() bytes); 0, or
 *  -1 before the first tick.  Call from the ticking thread. */
LFH_API int lfh_servo_last_record(const lfh_servo *servo, void *out);

/** Move up to max_records queued records, oldest first, to out
 *  (max_records * lfh_servo_record_size() bytes); returns how many.  One
 *  draining thread at a time (others wait for it, never the servo). */
LFH_API long lfh_servo_drain(lfh_servo *servo, void *out, long max_records);
/** Records dropped because the ring was full. */
LFH_API uint64_t lfh_servo_overflows(const lfh_servo *servo);
/** Records queued now. */
LFH_API long lfh_servo_pending(const lfh_servo *servo);
/** Capacity of the ring (records). */
LFH_API long lfh_servo_ring_capacity(const lfh_servo *servo);
/** Ticks run so far. */
LFH_API uint64_t lfh_servo_ticks(const lfh_servo *servo);
/** The force work block the ticks use, for lfh_force_arena_stats() (which
 *  tells whether any tick's QP reached the system allocator). */
LFH_API const lfh_force_work *lfh_servo_work(const lfh_servo *servo);

/*
 * Inspection, for tests and diagnostics: the sets the last tick used.
 * Call from the ticking thread only (between ticks).
 */
/** The rows set: copies its rows (up to max) to h, g (n*d), group (each may
 *  be NULL) and its id / stamp; returns its row count (0 before any). */
LFH_API int lfh_servo_current_rows(const lfh_servo *servo, double *h,
                                   double *g, int32_t *group, int max,
                                   uint64_t *id, double *stamp);
/** The gains set ramped to: copies k1, k2 of up to max groups, its id and
 *  ramp time; returns its group count (0 before any).  k1_now, k2_now (may be
 *  NULL) receive the gains the last tick used for groups 0..max-1. */
LFH_API int lfh_servo_current_gains(const lfh_servo *servo, double *k1,
                                    double *k2, double *k1_now, double *k2_now,
                                    int max, uint64_t *id, double *ramp_s);

#ifdef __cplusplus
}
#endif

#endif /* LFH_SERVO_H */
