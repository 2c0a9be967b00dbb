/*
 * lfh_servo_hd.h -- the servo of lfh_servo.h on a device's own thread.
 *
 * Two runners tick an lfh_servo from a C thread, so the force loop never
 * waits on Python:
 *
 *   lfh_servo_hd     the OpenHaptics HD scheduler.  lfh_servo_hd_open()
 *                    loads the HD library the caller names (dlopen; libHD.so
 *                    of OpenHaptics 3.x or a stand-in with the same C ABI)
 *                    and resolves its calls with dlsym; lfh_servo_hd_start()
 *                    opens the device (hdInitDevice, hdEnable(HD_FORCE_OUTPUT))
 *                    and schedules a C callback with hdScheduleAsynchronous,
 *                    then hdStartScheduler().  Each scheduler tick:
 *                      hdBeginFrame; hdGetDoublev(HD_CURRENT_POSITION, p);
 *                      hdGetIntegerv(HD_CURRENT_BUTTONS) (if exported);
 *                      lfh_servo_tick(servo, lfh_servo_clock(), p, F_dev);
 *                      hdSetDoublev(HD_CURRENT_FORCE, F_dev); hdEndFrame;
 *                      hdGetError.
 *                    A force error (0x02xx, e.g. HD_EXCEEDED_MAX_FORCE) is
 *                    counted and the loop goes on; any other error ends the
 *                    callback (HD_CALLBACK_DONE) and is kept as the fault.
 *   lfh_servo_timer  a POSIX thread at a fixed rate (absolute-deadline
 *                    clock_nanosleep on CLOCK_MONOTONIC, optionally a busy
 *                    tail before each deadline, SCHED_FIFO when the
 *                    process may use it) for stylus sources without a
 *                    scheduler of their own (keyboard, scripted stylus,
 *                    simulators): the stylus comes from
 *                    lfh_servo_timer_set_stylus() (any thread, triple
 *                    buffer), the force of the last tick from
 *                    lfh_servo_timer_output().
 *
 * Either way the servo's failsafes hold on the device side: when the
 * thread that feeds state and rows stalls, the servo's stale ramp takes the
 * force to zero (lfh_servo.h, step 7), the ticks go on.
 *
 * Tick times are lfh_servo_clock() (CLOCK_MONOTONIC) at the start of the
 * tick; the stamps given to the servo must be on that clock.  A period
 * longer than 1.5 nominal periods counts round(period / nominal) - 1 missed
 * ticks (the nominal period is 1 / rate_hz).
 *
 * Threads: open/start/stop/close from one controlling thread; the stats,
 * the stylus setter and the output reader from any thread.  The runner
 * does not own the servo: destroy the servo after closing the runner.
 * Link with -ldl -lpthread.
 */
#ifndef LFH_SERVO_HD_H
#define LFH_SERVO_HD_H

#include <stddef.h>
#include <stdint.h>

#include "lfh_servo.h"

#ifdef __cplusplus
extern "C" {
#endif

/** Counters of a runner (all doubles, for bindings). */
typedef struct lfh_servo_io_stats {
  double ticks;          /**< servo ticks run */
  double missed;         /**< ticks missed (periods > 1.5 nominal, see above) */
  double max_period_s;   /**< longest period between two ticks [s] */
  double force_errors;   /**< recoverable HD force errors (0x02xx) */
  double fault;          /**< HD error code that ended the callback (0: none) */
  double realtime;       /**< 1: the thread runs SCHED_FIFO, 0: it does not, -1: unknown */
  double last_t;         /**< time of the last tick [s] (NaN: none) */
  double buttons;        /**< HD button mask of the last tick (0 without hdGetIntegerv) */
} lfh_servo_io_stats;

/** What the last tick of a runner did (lfh_servo_timer_output, lfh_servo_hd_output). */
typedef struct lfh_servo_io_output {
  double tick;           /**< runner tick counter, from 1 (0: none yet) */
  double t;              /**< tick time [s] */
  double stylus_mm[3];   /**< stylus of the tick, device frame [mm] */
  double force_n[3];     /**< force rendered, device frame [N] */
  double status;         /**< the servo's status bits */
} lfh_servo_io_output;

/* ------------------------------------------------ OpenHaptics scheduler */

/** A servo on the HD scheduler thread (opaque). */
typedef struct lfh_servo_hd lfh_servo_hd;

/**
 * Load the HD library lib_path (a path or a name for the loader) and
 * resolve its calls; nothing is opened yet.  rate_hz is the scheduler's
 * nominal rate (for the missed-tick count; a Touch runs 1000).  NULL on
 * failure, with a message in err (err_len bytes, may be NULL/0) naming the
 * library and the missing call.
 */
LFH_API lfh_servo_hd *lfh_servo_hd_open(const char *lib_path, lfh_servo *servo,
                                        double rate_hz, char *err, size_t err_len);
/**
 * Open the device (device_name NULL: HD_DEFAULT_DEVICE), enable forces,
 * schedule the servo callback and start the scheduler.  0 on success, else
 * the HD error code (HD_INVALID_HANDLE etc.; -1 if already started), with a
 * message in err.
 */
LFH_API long lfh_servo_hd_start(lfh_servo_hd *hd, const char *device_name, char *err,
                                size_t err_len);
/** Render zero force for up to 3 ticks (at most 50 ms), then unschedule the
 *  callback, stop the scheduler and disable the device.  Idempotent. */
LFH_API void lfh_servo_hd_stop(lfh_servo_hd *hd);
/** Stop (if started), unload the library and free (NULL is ignored). */
LFH_API void lfh_servo_hd_close(lfh_servo_hd *hd);
/** Copy the counters (any thread). */
LFH_API void lfh_servo_hd_stats(const lfh_servo_hd *hd, lfh_servo_io_stats *out);
/** Copy what the last tick did (any thread; a consistent set). */
LFH_API void lfh_servo_hd_output(lfh_servo_hd *hd, lfh_servo_io_output *out);

/* ------------------------------------------------ timer thread */

/** A servo on a timer thread (opaque). */
typedef struct lfh_servo_timer lfh_servo_timer;

/**
 * Start a thread that ticks servo at rate_hz (0 < rate_hz <= 10000) with the
 * stylus of lfh_servo_timer_set_stylus() (before the first: initial_mm, or
 * the origin if NULL).  rt_priority > 0 asks for SCHED_FIFO at that priority
 * (1..99; silently SCHED_OTHER when not permitted, see the stats); 0 keeps
 * the default policy.  NULL on failure, with a message in err.
 */
LFH_API lfh_servo_timer *lfh_servo_timer_start(lfh_servo *servo, double rate_hz,
                                               int rt_priority, const double *initial_mm,
                                               char *err, size_t err_len);
/** Hand the stylus position [mm, device frame] to the timer thread (any thread;
 *  calls from several threads are serialised among themselves). */
LFH_API void lfh_servo_timer_set_stylus(lfh_servo_timer *timer, const double *stylus_mm);
/**
 * Busy-wait the last spin_s seconds before each tick instead of sleeping
 * (0 <= spin_s <= one period; 0, the default, sleeps the whole period).  A
 * thread that sleeps through the period wakes up late by the idle CPU's exit
 * latency, on a virtual machine often enough to miss ticks (scripts/
 * bench_servo.py measures it); the tail costs spin_s * rate_hz of a CPU.
 * Any thread, takes effect from the next period.  0 on success, -1 for a
 * NULL timer or a spin outside [0, period].
 */
LFH_API int lfh_servo_timer_set_spin(lfh_servo_timer *timer, double spin_s);
/** Stop the thread (joins it) and free (NULL is ignored). */
LFH_API void lfh_servo_timer_stop(lfh_servo_timer *timer);
/** Copy the counters (any thread). */
LFH_API void lfh_servo_timer_stats(const lfh_servo_timer *timer, lfh_servo_io_stats *out);
/** Copy what the last tick did (any thread; a consistent set). */
LFH_API void lfh_servo_timer_output(lfh_servo_timer *timer, lfh_servo_io_output *out);

#ifdef __cplusplus
}
#endif

#endif /* LFH_SERVO_HD_H */
